"""Second-order low-pass filters 1/(T s + 1)^2 (seed Eq. 6), discretised exactly (ZOH).

Time constants are in seconds (see `controller.model_based` for the unit decision). Every
operation is element-wise over the channel axis, so one channel's output never depends on how
many channels the filter carries.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mcps.core.jit import kernel
from mcps.core.pkpd import zoh


def lowpass2_coefficients(time_constant_s: float, dt_s: float) -> tuple[float, float, float, float, float]:
    """(a11, a21, a22, b1, b2) of the ZOH-discretised 1/(T s + 1)^2, states [x1, x2], output x2.

    Needs T > 0; T = 0 (pass-through) is handled by `SecondOrderLowPass`.
    """
    if not (time_constant_s > 0):
        raise ValueError(f"filter time constant must be > 0 here, got {time_constant_s!r}")
    p = 1.0 / time_constant_s
    a = np.array([[-p, 0.0], [p, -p]])
    b = np.array([p, 0.0])
    ad, bd = zoh(a, b, dt_s)
    return float(ad[0, 0]), float(ad[1, 0]), float(ad[1, 1]), float(bd[0]), float(bd[1])


@dataclass
class SecondOrderLowPass:
    """F(s) = 1/(T s + 1)^2 for N channels, states [x1, x2], output x2, unit DC gain.

    `time_constant_s` = 0 makes the filter a pass-through. `schedule(mask, T)` changes the time
    constant of the channels in `mask` (gain scheduling); the states carry over, so the output is
    continuous at the switch.
    """

    time_constant_s: float
    dt_s: float
    n: int

    def __post_init__(self) -> None:
        if not (self.time_constant_s >= 0):
            raise ValueError(f"filter time constant must be >= 0, got {self.time_constant_s!r}")
        self.passthrough = self.time_constant_s == 0
        self.tc_s = np.full(self.n, float(self.time_constant_s))
        # (5, N): the rows a11, a21, a22, b1, b2 per channel, one array so a compiled step takes it as one argument
        self.coef = np.zeros((5, self.n))
        if not self.passthrough:
            for j, v in enumerate(lowpass2_coefficients(self.time_constant_s, self.dt_s)):
                self.coef[j] = v
        self.x1 = np.zeros(self.n)
        self.x2 = np.zeros(self.n)

    # the coefficient rows by name (views of `coef`)
    @property
    def a11(self) -> np.ndarray:
        return self.coef[0]

    @property
    def a21(self) -> np.ndarray:
        return self.coef[1]

    @property
    def a22(self) -> np.ndarray:
        return self.coef[2]

    @property
    def b1(self) -> np.ndarray:
        return self.coef[3]

    @property
    def b2(self) -> np.ndarray:
        return self.coef[4]

    def schedule(self, mask: np.ndarray, time_constant_s: float) -> None:
        """Give the channels in `mask` the time constant `time_constant_s` (> 0)."""
        if self.passthrough:
            raise ValueError("a pass-through filter (T = 0) cannot be scheduled")
        mask = np.asarray(mask, dtype=bool)
        coef = self.coef.copy()  # a new array: the old one may be held elsewhere
        for j, v in enumerate(lowpass2_coefficients(time_constant_s, self.dt_s)):
            coef[j, mask] = v
        self.coef = coef
        self.tc_s = np.where(mask, float(time_constant_s), self.tc_s)

    def reset(self, value: np.ndarray) -> None:
        """Start in steady state at `value`."""
        self.x1 = np.array(value, dtype=float)
        self.x2 = np.array(value, dtype=float)

    def step(self, u: np.ndarray) -> np.ndarray:
        """Output at this sample, then advance the state with input u (N,) held over dt."""
        if self.passthrough:
            return np.asarray(u, dtype=float)
        y = self.x2
        c = self.coef
        self.x1, self.x2 = _lowpass2_step(c[0], c[1], c[2], c[3], c[4], self.x1, y, np.asarray(u, dtype=float))
        return y


@kernel
def _lowpass2_step(a11, a21, a22, b1, b2, x1, x2, u):
    """x1' = a11 x1 + b1 u, x2' = (a21 x1 + a22 x2) + b2 u per channel (new arrays)."""
    n = x1.shape[0]
    n1 = np.empty(n)
    n2 = np.empty(n)
    for i in range(n):
        n1[i] = a11[i] * x1[i] + b1[i] * u[i]
        n2[i] = a21[i] * x1[i] + a22[i] * x2[i] + b2[i] * u[i]
    return n1, n2
