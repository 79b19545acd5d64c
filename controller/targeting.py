"""Effect-site targeting on an internal PK model (Shafer & Gregg 1992, J Pharmacokinet Biopharm 20:147).

The largest infusion that, held over a short planning window and followed by no infusion, keeps the
model's predicted effect-site concentration at or below the target over a look-ahead horizon;
saturated at the pump limit and re-planned every sample. Predictions are exact (ZOH matrices), precomputed once per patient.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mcps.core.jit import kernel
from mcps.core.pkpd import PatientTraits, schnider_parameters, state_space, zoh, zoh_apply, zoh_stack


@dataclass
class EffectSiteTargeting:
    patients: tuple[PatientTraits, ...]
    dt_s: float
    max_rate_mg_per_s: float
    horizon_s: float = 240.0  # 2.6x the latest binding point seen (92 s) in 13 x 1 h, noise + Struys
    grid_s: float = 4.0
    # The rate is planned as held for window_s, then stopped, and re-planned every sample (receding
    # horizon). With one sample (Shafer & Gregg's original) the rate chatters by ~10 % sample to sample
    # while Ce approaches the target; 10 s removes that and keeps every Table 1 induction under 3.2 min.
    window_s: float = 10.0

    def __post_init__(self) -> None:
        n = len(self.patients)
        m = max(1, int(round(self.grid_s / self.dt_s)))
        h = max(1, int(np.ceil(self.horizon_s / (m * self.dt_s))))
        self.ad = np.empty((n, 4, 4))
        self.bd = np.empty((n, 4))
        self.g_free = np.empty((n, h + 1, 4))  # ce at dt + j*grid from the state now, zero input
        self.g_unit = np.empty((n, h + 1))      # ce at dt + j*grid per mg/s over the first dt
        for i, tr in enumerate(self.patients):
            a, b = state_space(schnider_parameters(tr))
            ad, bd = zoh(a, b, self.dt_s)
            phi = np.linalg.matrix_power(ad, m)
            self.ad[i], self.bd[i] = ad, bd
            w = max(1, int(round(self.window_s / self.dt_s)))
            p = np.eye(4)
            xu = np.zeros(4)  # unit-rate response on the fine grid: rate 1 for w steps, then 0
            k = 0
            for j in range(h + 1):
                self.g_free[i, j] = (p @ ad)[3]
                while k < 1 + j * m:
                    xu = ad @ xu + (bd if k < w else 0.0)
                    k += 1
                self.g_unit[i, j] = xu[3]
                p = phi @ p
        self.x = np.zeros((n, 4))
        self._c = zoh_stack(self.ad, self.bd)
        # rate_for evaluates min_j (target / u_j - (G_j / u_j) x): multiplications instead of divisions
        self._w = 1.0 / self.g_unit
        self._s = np.ascontiguousarray((self.g_free / self.g_unit[:, :, None]).transpose(2, 0, 1))  # (4, N, h+1)

    def advance(self, delivered_mg_per_s: np.ndarray) -> None:
        """Drive the internal model with what the pump delivered over the last period."""
        self.x = zoh_apply(self._c, self.x, np.asarray(delivered_mg_per_s, dtype=float))

    def replay(self, delivered_mg_per_s: np.ndarray) -> None:
        """Advance the internal model through a delivered-rate history (same rate for every patient)."""
        n = self.x.shape[0]
        for r in np.asarray(delivered_mg_per_s, dtype=float):
            self.advance(np.full(n, r))

    @property
    def ce_ug_per_ml(self) -> np.ndarray:
        return self.x[:, 3]

    def rate_for(self, target_ce_ug_per_ml: np.ndarray) -> np.ndarray:
        """Largest rate (mg/s) whose predicted Ce peak does not exceed the target.

        Element-wise per patient (a compiled loop, see `mcps.core.jit`); the minimum over the horizon is exact.
        """
        return _largest_rate(self._s, self._w, self.x, np.asarray(target_ce_ug_per_ml, dtype=float),
                             self.max_rate_mg_per_s)


@kernel
def _largest_rate(s, w, x, target, max_rate):
    """min over the horizon j of (target / u_j - (G_j / u_j) x), clamped to [0, max_rate], per patient;
    the free response summed as (((s0 x0 + s1 x1) + s2 x2) + s3 x3)."""
    n, h = w.shape
    out = np.empty(n)
    for i in range(n):
        t, x0, x1, x2, x3 = target[i], x[i, 0], x[i, 1], x[i, 2], x[i, 3]
        best = np.inf
        for j in range(h):
            free = s[0, i, j] * x0 + s[1, i, j] * x1 + s[2, i, j] * x2 + s[3, i, j] * x3
            best = np.minimum(best, t * w[i, j] - free)
        out[i] = np.minimum(np.maximum(best, 0.0), max_rate)
    return out
