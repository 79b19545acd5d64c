"""Pure infusion-pump core: what the pump delivers over each step, exactly as it reports it.

Rates in mL/h at the pump's interface (the drug library's unit), delivered drug in mg. Arrays carry
a leading pump axis of length N so the in-process runner drives many pumps at once; the pump device
uses N = 1. Command checking (sequence, lease, staleness) lives in `devices.pump.safety`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mcps.core.errors import McpsError
from mcps.core.jit import kernel
from mcps.core.pkpd import (  # noqa: F401
    DEFAULT_CONCENTRATION_MG_PER_ML,
    DEFAULT_DRUG,
    DEFAULT_MAX_RATE_ML_PER_H,
    mg_per_s_to_ml_per_h,
    ml_per_h_to_mg_per_s,
)


class PumpError(McpsError, ValueError):
    """A pump configuration that cannot be used."""


@dataclass(frozen=True, kw_only=True)
class DrugLibraryEntry:
    """Hard limits of one drug (propofol 10 mg/mL by default).

    1200 mL/h is a common syringe-pump maximum; closed-loop propofol studies use 6.67 mg/s
    (2400 mL/h of 10 mg/mL, ERRATA). Max dose per hour bounds the running one-hour total.
    """

    drug: str = DEFAULT_DRUG
    concentration_mg_per_ml: float = DEFAULT_CONCENTRATION_MG_PER_ML
    max_rate_ml_per_h: float = DEFAULT_MAX_RATE_ML_PER_H
    max_bolus_ml: float = 30.0
    max_dose_mg_per_h: float = 3000.0

    def __post_init__(self) -> None:
        for name in ("concentration_mg_per_ml", "max_rate_ml_per_h", "max_bolus_ml", "max_dose_mg_per_h"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise PumpError(f"drug library {name} must be positive, got {v!r}")

    @property
    def max_rate_mg_per_s(self) -> float:
        return ml_per_h_to_mg_per_s(self.max_rate_ml_per_h, self.concentration_mg_per_ml)


@dataclass
class PumpCore:
    """N syringe pumps. `set_rate`/`bolus` take checked values; `step(dt)` delivers and reports.

    A bolus runs at the maximum rate until its volume is in, then the set rate resumes. Delivery is
    limited by the syringe contents; an occluded pump delivers nothing.
    """

    drug: DrugLibraryEntry
    n: int = 1
    syringe_ml: float = 500.0

    def __post_init__(self) -> None:
        if not (self.syringe_ml > 0):
            raise PumpError(f"syringe volume must be positive, got {self.syringe_ml!r}")
        self.rate_ml_per_h = np.zeros(self.n)
        self.bolus_remaining_ml = np.zeros(self.n)
        self.remaining_ml = np.full(self.n, float(self.syringe_ml))
        self.infused_ml = np.zeros(self.n)
        self.occluded = np.zeros(self.n, dtype=bool)

    def set_rate(self, rate_ml_per_h: np.ndarray) -> None:
        self.rate_ml_per_h = np.array(rate_ml_per_h, dtype=float)  # a copy: callers may reuse theirs

    def bolus(self, volume_ml: np.ndarray) -> None:
        self.bolus_remaining_ml = self.bolus_remaining_ml + np.asarray(volume_ml, dtype=float)

    @property
    def syringe_empty(self) -> np.ndarray:
        return self.remaining_ml <= 0.0

    def step(self, dt_s: float) -> np.ndarray:
        """Deliver over dt seconds; returns the drug delivered in mg per pump (N,)."""
        # Fast path, same numbers as the general one: with no bolus, bolus_ml = bolus_time = 0 and x + 0.0,
        # x - 0.0 are exact, so want = rate * dt / 3600: one compiled call (fresh arrays) when every array holds
        # one value per pump (it also checks for a bolus or an occlusion), else numpy expressions (broadcasting).
        rate, left, infused = self.rate_ml_per_h, self.remaining_ml, self.infused_ml
        bolus, occluded = self.bolus_remaining_ml, self.occluded
        if rate.ndim == 1 and rate.shape == left.shape == infused.shape == bolus.shape == occluded.shape:
            out = _deliver(rate, left, infused, bolus, occluded, float(dt_s),
                           float(self.drug.concentration_mg_per_ml))
            if out.shape[1]:  # (none: a bolus or an occlusion, the general path below)
                self.remaining_ml, self.infused_ml = out[1], out[2]
                return out[0]
        elif not self._bolus_or_occlusion():
            got_ml = np.minimum(rate * dt_s / 3600.0, left)
            self.remaining_ml = left - got_ml
            self.infused_ml = infused + got_ml
            return got_ml * self.drug.concentration_mg_per_ml
        max_step_ml = self.drug.max_rate_ml_per_h * dt_s / 3600.0
        bolus_ml = np.minimum(self.bolus_remaining_ml, max_step_ml)
        bolus_time_s = bolus_ml / self.drug.max_rate_ml_per_h * 3600.0
        basal_ml = self.rate_ml_per_h * (dt_s - bolus_time_s) / 3600.0
        want_ml = np.where(self.occluded, 0.0, bolus_ml + basal_ml)
        got_ml = np.minimum(want_ml, self.remaining_ml)
        # the bolus is served first from what the syringe holds
        self.bolus_remaining_ml = np.where(self.occluded, self.bolus_remaining_ml,
                                           self.bolus_remaining_ml - np.minimum(bolus_ml, got_ml))
        self.remaining_ml = self.remaining_ml - got_ml
        self.infused_ml = self.infused_ml + got_ml
        return got_ml * self.drug.concentration_mg_per_ml

    def _bolus_or_occlusion(self) -> bool:
        # count_nonzero: any() without the reduction machinery (a few times faster on small arrays)
        return bool(np.count_nonzero(self.bolus_remaining_ml) or np.count_nonzero(self.occluded))

    @property
    def infused_mg(self) -> np.ndarray:
        return self.infused_ml * self.drug.concentration_mg_per_ml


@kernel
def _deliver(rate_ml_per_h, remaining_ml, infused_ml, bolus_remaining_ml, occluded, dt_s, concentration_mg_per_ml):
    """`PumpCore.step` without bolus or occlusion, per pump, operation for operation as numpy does it:
    got = minimum(rate * dt / 3600, remaining) (numpy's minimum: the first unless it is not below the
    second and is a number, so ties and signed zeros come out as numpy's), then remaining - got,
    infused + got, got * concentration. One fresh (3, N) array: mg delivered, mL remaining, mL infused;
    (3, 0) when a pump has a bolus pending (any value but 0, NaN included) or is occluded."""
    n = rate_ml_per_h.shape[0]
    for i in range(n):
        if bolus_remaining_ml[i] != 0.0 or occluded[i]:
            return np.empty((3, 0))
    out = np.empty((3, n))
    for i in range(n):
        want = rate_ml_per_h[i] * dt_s / 3600.0
        left = remaining_ml[i]
        got = want if (want < left or want != want) else left
        out[0, i] = got * concentration_mg_per_ml
        out[1, i] = left - got
        out[2, i] = infused_ml[i] + got
    return out
