"""Closed-loop anaesthesia performance metrics: the one implementation behind `mcps simulate`, `mcps up`,
`mcps info` and the view.

Induction (Ionescu et al. 2008, IEEE TBME 55:2161, defined there for target BIS 50; here relative to the
initial target T0): TT (first BIS < T0 + 5), TT50 (first BIS <= T0 + tolerance), nadir over the induction
window, undershoot US = max(0, T0 - 5 - nadir), settling times ST10 (stays within T0 +- 5) and ST20
(T0 +- 10). IAE = integral |target - BIS| dt (seed Eq. 7) against the target in force at each sample.
Maintenance: Varvel et al. 1992 (J Pharmacokinet Biopharm 20:63) MDPE, MDAPE, wobble and divergence of
PE = (BIS - target) / target, again with the target in force at each sample.

Invalid samples (electrode off, artefact, signal lost: `valid` false, or a non-finite BIS) are excluded from
every BIS metric and counted: `signal_lost_s` = their number x dt. The total dose counts every sample.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike

from mcps.core.errors import McpsError


class MetricsError(McpsError, ValueError):
    """Series that cannot be scored together (different lengths, no samples, a bad step)."""

    def __init__(self, why: str) -> None:
        super().__init__(f"case metrics: {why}")


@dataclass(frozen=True)
class CaseMetrics:
    tt_min: float          # first valid BIS < T0 + 5 (NaN: never)
    tt50_min: float        # first valid BIS <= T0 + tolerance
    nadir_bis: float       # lowest valid BIS of the induction window (NaN: no valid sample there)
    undershoot_bis: float  # max(0, T0 - 5 - nadir)
    st10_min: float        # NaN: never settled within the induction window
    st20_min: float
    iae_bis_min: float     # over the valid samples, against the target in force
    total_dose_mg: float   # every sample, valid BIS or not
    mdpe_pct: float
    mdape_pct: float
    wobble_pct: float
    divergence_pct_per_h: float
    ss_error_bis: float    # |mean BIS - target| over the valid samples of the last minute
    signal_lost_s: float = 0.0  # invalid samples x dt

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


Heading = tuple[str, str, int]  # (heading, CaseMetrics field, decimals)


def metric_headings(target0_bis: float | None = None) -> tuple[Heading, ...]:
    """Every metric's heading, field and decimals, in the order every table shows them (the terminal tables,
    the HTML record, the Rerun view). The induction metrics are relative to the initial target T0: with T0
    known their headings carry its numbers ("TT<55 min" at T0 = 50, "TT<50 min" at T0 = 45), else they name
    T0 ("TT<T0+5 min"). Only headings follow T0; a CSV keeps the field names (tt_min, st10_min, ...)."""
    if target0_bis is None:
        tt, tt50, us, st10, st20 = "TT<T0+5 min", "TT→T0 min", "US (<T0-5)", "ST10 (T0±5) min", "ST20 (T0±10) min"
    else:
        t = target0_bis
        tt, tt50, us = f"TT<{t + 5:g} min", f"TT{t:g} min", f"US (<{t - 5:g})"
        st10, st20 = f"ST10 ({t - 5:g}-{t + 5:g}) min", f"ST20 ({t - 10:g}-{t + 10:g}) min"
    return ((tt, "tt_min", 2), (tt50, "tt50_min", 2), ("nadir", "nadir_bis", 2),
            (us, "undershoot_bis", 2), (st10, "st10_min", 2), (st20, "st20_min", 2),
            ("IAE BIS·min", "iae_bis_min", 1), ("propofol dose mg", "total_dose_mg", 1), ("MDPE %", "mdpe_pct", 2),
            ("MDAPE %", "mdape_pct", 2), ("wobble %", "wobble_pct", 2), ("div %/h", "divergence_pct_per_h", 2),
            ("ss err", "ss_error_bis", 3), ("signal lost s", "signal_lost_s", 0))


def _first(t: np.ndarray, mask: np.ndarray) -> float:
    idx = np.flatnonzero(mask)
    return float(t[idx[0]]) if idx.size else float("nan")


def _settling(t: np.ndarray, bis: np.ndarray, lo: float, hi: float) -> float:
    if t.size == 0:
        return float("nan")
    outside = np.flatnonzero((bis < lo) | (bis > hi))
    if outside.size == 0:
        return float(t[0])
    if outside[-1] == len(t) - 1:
        return float("nan")
    return float(t[outside[-1] + 1])


def _series(name: str, value: ArrayLike, n: int, dtype: type) -> np.ndarray:
    a: np.ndarray = np.asarray(value, dtype=dtype)
    if a.ndim == 0:
        return np.full(n, a.item(), dtype=dtype)
    if a.shape != (n,):
        raise MetricsError(f"{name} has shape {a.shape}, the BIS series has {n} samples")
    return a


def case_metrics(t_s: ArrayLike, bis: ArrayLike, valid: ArrayLike, target_bis: ArrayLike,
                 rate_mg_per_s: ArrayLike, dt_s: float, *, induction_end_s: float = 600.0,
                 tolerance_bis: float = 1.0) -> CaseMetrics:
    """Metrics of one case (module docstring) from series on one time base `t_s` (seconds, one sample per
    `dt_s`): the BIS, its validity (bool per sample, or one bool), the BIS target in force at each sample
    (an array, or one number), the delivered rate in mg/s."""
    t_s = np.asarray(t_s, dtype=float)
    bis = np.asarray(bis, dtype=float)
    n = t_s.size
    if t_s.ndim != 1 or n == 0:
        raise MetricsError(f"expected a non-empty 1-D time series, got shape {t_s.shape}")
    if bis.shape != (n,):
        raise MetricsError(f"BIS has shape {bis.shape}, the time series {n} samples")
    if not dt_s > 0:
        raise MetricsError(f"the sample period must be positive, got {dt_s!r} s")
    ok = _series("valid", valid, n, bool) & np.isfinite(bis)
    target = _series("target_bis", target_bis, n, float)
    rate = _series("rate_mg_per_s", rate_mg_per_s, n, float)
    t0 = float(target[0])  # induction metrics: the initial target
    t_min = t_s / 60.0
    ind = t_s <= induction_end_s
    ind_ok = ind & ok
    nadir = float(bis[ind_ok].min()) if ind_ok.any() else float("nan")
    maint = ~ind & ok & (target > 0)  # PE needs a positive target
    pe = (bis[maint] - target[maint]) / target[maint] * 100.0  # Varvel 1992: performance error, %
    if pe.size >= 2 and np.all(np.isfinite(pe)):
        mdpe = float(np.median(pe))
        mdape = float(np.median(np.abs(pe)))
        wobble = float(np.median(np.abs(pe - mdpe)))
        th = t_s[maint] / 3600.0
        divergence = float(np.polyfit(th, np.abs(pe), 1)[0])
    else:
        mdpe = mdape = wobble = divergence = float("nan")
    last = (t_s >= t_s[-1] - 60.0) & ok
    if last.any():
        tl = target[last]
        err = np.mean(bis[last]) - tl[0] if np.all(tl == tl[0]) else np.mean(bis[last] - tl)
        ss_error = float(abs(err))
    else:
        ss_error = float("nan")
    return CaseMetrics(
        tt_min=_first(t_min, ok & (bis < t0 + 5.0)),  # Ionescu 2008: time to target (BIS 55 at target 50)
        tt50_min=_first(t_min, ok & (bis <= t0 + tolerance_bis)),
        nadir_bis=nadir,
        undershoot_bis=max(0.0, t0 - 5.0 - nadir) if np.isfinite(nadir) else float("nan"),
        st10_min=_settling(t_min[ind_ok], bis[ind_ok], t0 - 5.0, t0 + 5.0),  # Ionescu 2008: settling times
        st20_min=_settling(t_min[ind_ok], bis[ind_ok], t0 - 10.0, t0 + 10.0),
        iae_bis_min=float(np.sum(np.abs(target[ok] - bis[ok])) * dt_s / 60.0),  # seed Eq. 7, rectangle rule
        total_dose_mg=float(np.sum(rate) * dt_s),
        mdpe_pct=mdpe, mdape_pct=mdape, wobble_pct=wobble, divergence_pct_per_h=divergence,
        ss_error_bis=ss_error,
        signal_lost_s=float(np.count_nonzero(~ok)) * dt_s,
    )
