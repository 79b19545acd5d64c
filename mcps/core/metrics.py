"""Closed-loop anaesthesia performance metrics.

Induction: TT (first BIS < 55), TT50 (first BIS <= 50 + tolerance), nadir, undershoot
US = max(0, 45 - nadir), settling times ST10 (stays in 45-55) and ST20 (40-60) (Ionescu et al.
2008, IEEE TBME 55:2161). IAE = integral |target - BIS| dt (seed Eq. 7). Maintenance: Varvel et al.
1992 (J Pharmacokinet Biopharm 20:63) MDPE, MDAPE, wobble and divergence of PE = (BIS - target)/target.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class CaseMetrics:
    tt_min: float          # first BIS < 55 (NaN: never)
    tt50_min: float        # first BIS <= target + tolerance
    nadir_bis: float
    undershoot_bis: float
    st10_min: float        # NaN: never settled within the induction window
    st20_min: float
    iae_bis_min: float
    total_dose_mg: float
    mdpe_pct: float
    mdape_pct: float
    wobble_pct: float
    divergence_pct_per_h: float
    ss_error_bis: float    # |mean BIS - target| over the last minute

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


def _first(t: np.ndarray, mask: np.ndarray) -> float:
    idx = np.flatnonzero(mask)
    return float(t[idx[0]]) if idx.size else float("nan")


def _settling(t: np.ndarray, bis: np.ndarray, lo: float, hi: float) -> float:
    outside = np.flatnonzero((bis < lo) | (bis > hi))
    if outside.size == 0:
        return float(t[0])
    if outside[-1] == len(t) - 1:
        return float("nan")
    return float(t[outside[-1] + 1])


def case_metrics(t_s: np.ndarray, bis: np.ndarray, rate_mg_per_s: np.ndarray, dt_s: float,
                 target_bis: float = 50.0, induction_end_s: float = 600.0, tolerance_bis: float = 1.0) -> CaseMetrics:
    """Metrics of one case from its BIS and delivered-rate time series (same time base t_s)."""
    t_min = t_s / 60.0
    ind = t_s <= induction_end_s
    nadir = float(bis[ind].min())
    pe = (bis[~ind] - target_bis) / target_bis * 100.0
    if pe.size >= 2:
        mdpe = float(np.median(pe))
        mdape = float(np.median(np.abs(pe)))
        wobble = float(np.median(np.abs(pe - mdpe)))
        th = t_s[~ind] / 3600.0
        divergence = float(np.polyfit(th, np.abs(pe), 1)[0])
    else:
        mdpe = mdape = wobble = divergence = float("nan")
    last = t_s >= t_s[-1] - 60.0
    return CaseMetrics(
        tt_min=_first(t_min, bis < 55.0),
        tt50_min=_first(t_min, bis <= target_bis + tolerance_bis),
        nadir_bis=nadir,
        undershoot_bis=max(0.0, 45.0 - nadir),
        st10_min=_settling(t_min[ind], bis[ind], 45.0, 55.0),
        st20_min=_settling(t_min[ind], bis[ind], 40.0, 60.0),
        iae_bis_min=float(np.sum(np.abs(target_bis - bis)) * dt_s / 60.0),
        total_dose_mg=float(np.sum(rate_mg_per_s) * dt_s),
        mdpe_pct=mdpe, mdape_pct=mdape, wobble_pct=wobble, divergence_pct_per_h=divergence,
        ss_error_bis=float(abs(np.mean(bis[last]) - target_bis)),
    )
