"""Parameter sweeps: the seed paper's Fig. 6 filter tuning (Eq. 8) and the PID grid search.

**Fig. 6 / Eq. 8, as computed here** (`degradation_curve`):

- the 13 Table 1 patients, nominal PK (the controller's internal model is exact, only the PD
  differs), 1 s samples, 40 min case, default pump (1200 mL/h of 10 mg/mL), target BIS 50;
- disturbance: +10 BIS step from minute 10 to 20 (`disturbance_by_name("step")`);
- IAE (Eq. 7) of the noise-free displayed BIS (true BIS + disturbance, clamped; the noise is not
  integrated, only its effect on the loop), over the whole case, in BIS min;
- IAE_n: the model-based controller without filters (Tf1 = Tf2 = 0) and without noise;
- IAE_n,filter: with F1 (Tf1 = 0.1 in the unit under test) and F2 = Tf2, and either with BIS
  noise (`noise_seed` given: band-limited noise, std 3 BIS, `devices.monitor.model.noise_rng(seed, patient)`)
  or without (`noise_seed=None`);
- d(Tf2) = max_n (IAE_n,filter - IAE_n) / IAE_n (Eq. 8).

The controller's induction refinement (slower F2 during induction, `controller.model_based`) is
switched off here (`tf2_induction_s=None`) so the sweep is the paper's architecture. `unit` says
how Tf1 and Tf2 are read: "s" or "min" (times 60 s).
"""
from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from mcps.app.sim import CaseConfig, CaseResult, run_case

TABLE1_IDS = tuple(range(1, 14))
UNIT_S = {"s": 1.0, "min": 60.0}

Progress = Callable[[int, int], None]


def iae_bis_min(result: CaseResult, target_bis: float = 50.0, from_s: float = 0.0) -> np.ndarray:
    """Eq. 7 per patient, rectangle rule on the noise-free displayed BIS, in BIS min."""
    m = result.t_s >= from_s
    return np.sum(np.abs(target_bis - result.bis_observed[m]), axis=0) * result.config.dt_s / 60.0


@dataclass(frozen=True)
class DegradationCurve:
    """d(Tf2) of Eq. 8 and where it first crosses `level` (linear interpolation; NaN: never)."""

    unit: str
    tf2: np.ndarray                 # in `unit`
    worst: np.ndarray               # max over patients of the relative degradation
    worst_patient: np.ndarray       # Table 1 id of the worst patient at each Tf2
    per_patient: np.ndarray         # (len(tf2), 13)
    iae_reference: np.ndarray       # IAE_n, (13,)
    noise_seed: int | None
    level: float = 0.30

    @property
    def crossing(self) -> float:
        return first_crossing(self.tf2, self.worst, self.level)

    @property
    def minimum(self) -> tuple[float, float]:
        i = int(np.argmin(self.worst))
        return float(self.tf2[i]), float(self.worst[i])


def first_crossing(x: np.ndarray, y: np.ndarray, level: float) -> float:
    """First x where y rises through `level` (linear interpolation between samples), else NaN."""
    for i in range(1, len(x)):
        if y[i - 1] < level <= y[i]:
            return float(x[i - 1] + (level - y[i - 1]) * (x[i] - x[i - 1]) / (y[i] - y[i - 1]))
    return float("nan")


def _case(tf1_s: float, tf2_s: float, noise_seed: int | None, duration_s: float) -> CaseConfig:
    return CaseConfig(patient_ids=TABLE1_IDS, controller="model-based", duration_s=duration_s,
                      disturbance="step", noise_seed=noise_seed,
                      controller_params={"tf1_s": tf1_s, "tf2_s": tf2_s, "tf2_induction_s": None})


def degradation_curve(tf2_values: Sequence[float], unit: str = "s", noise_seed: int | None = 1,
                      tf1: float = 0.1, duration_s: float = 2400.0, level: float = 0.30,
                      progress: Progress | None = None) -> DegradationCurve:
    """The Fig. 6 sweep (module docstring): d(Tf2) for Tf1, Tf2 read in `unit` ("s" or "min")."""
    if unit not in UNIT_S:
        raise ValueError(f"unit must be one of {sorted(UNIT_S)}, got {unit!r}")
    scale = UNIT_S[unit]
    ref = iae_bis_min(run_case(_case(0.0, 0.0, None, duration_s)))
    rows = []
    total = len(tf2_values)
    for i, tf2 in enumerate(tf2_values):
        if not tf2 > 0:
            raise ValueError(f"Tf2 values must be positive, got {tf2!r}")
        r = run_case(_case(tf1 * scale, tf2 * scale, noise_seed, duration_s))
        rows.append((iae_bis_min(r) - ref) / ref)
        if progress is not None:
            progress(i + 1, total)
    per = np.array(rows)
    return DegradationCurve(unit, np.asarray(tf2_values, dtype=float), per.max(axis=1),
                            np.array(TABLE1_IDS)[per.argmax(axis=1)], per, ref, noise_seed, level)


def default_tf2_grid(unit: str = "s") -> np.ndarray:
    """Tf2 values for Fig. 6: log-spaced 0.5 .. 128 in the unit under test, plus 9.7871."""
    return np.unique(np.concatenate([np.geomspace(0.5, 128.0, 25), [9.7871]]))


# ----------------------------------------------------------------------------------------- PID


@dataclass(frozen=True)
class PidScore:
    """Objective of one PID gain set on the 13 patients (see `controller.pid`)."""

    kp_mg_per_s_per_bis: float
    ti_s: float
    td_s: float
    ref_tau_s: float
    mean_iae_bis_min: float
    mean_iae_noisy_bis_min: float   # 30 min, BIS noise (seed 1) + step disturbance
    min_nadir_bis: float
    max_tt_min: float
    max_ss_error_bis: float

    @property
    def feasible(self) -> bool:
        return self.min_nadir_bis >= 45.0 and self.max_tt_min <= 4.0 and self.max_ss_error_bis < 0.5

    @property
    def objective(self) -> float:
        """Mean IAE nominal + mean IAE noisy, plus 100 per BIS of nadir below 45, per minute of TT
        beyond 4 min and per BIS of steady-state error beyond 0.5 (nominal case)."""
        tt = self.max_tt_min if np.isfinite(self.max_tt_min) else 20.0  # never below 55
        pen = 100.0 * (max(0.0, 45.0 - self.min_nadir_bis) + max(0.0, tt - 4.0)
                       + max(0.0, self.max_ss_error_bis - 0.5))
        return self.mean_iae_bis_min + self.mean_iae_noisy_bis_min + pen


def score_pid(kp: float, ti_s: float, td_s: float, ref_tau_s: float, duration_s: float = 1200.0) -> PidScore:
    """The 13 patients with these gains: noise-free 20 min induction + maintenance (IAE, nadir,
    TT, steady-state error) and 30 min with BIS noise (std 3, seed 1) + the +10 BIS step (IAE)."""
    r = run_case(CaseConfig(patient_ids=TABLE1_IDS, controller="pid", duration_s=duration_s,
                            controller_params={"kp_mg_per_s_per_bis": kp, "ti_s": ti_s, "td_s": td_s,
                                               "ref_tau_s": ref_tau_s}))
    m = r.metrics()
    noisy = run_case(CaseConfig(patient_ids=TABLE1_IDS, controller="pid", duration_s=1800.0, noise_seed=1,
                                disturbance="step", controller_params=r.config.controller_params))
    return PidScore(kp, ti_s, td_s, ref_tau_s, float(np.mean(iae_bis_min(r))), float(np.mean(iae_bis_min(noisy))),
                    min(x.nadir_bis for x in m),
                    max(x.tt_min if np.isfinite(x.tt_min) else np.inf for x in m),
                    max(x.ss_error_bis for x in m))


def pid_grid_search(kps: Iterable[float], tis: Iterable[float], tds: Iterable[float],
                    ref_taus: Iterable[float] = (60.0,), progress: Progress | None = None) -> list[PidScore]:
    """Every combination, best (lowest `PidScore.objective`) first."""
    grid = list(itertools.product(kps, tis, tds, ref_taus))
    out = []
    for i, (kp, ti, td, tau) in enumerate(grid):
        out.append(score_pid(kp, ti, td, tau))
        if progress is not None:
            progress(i + 1, len(grid))
    return sorted(out, key=lambda s: s.objective)
