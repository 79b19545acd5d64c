"""Second-order low-pass filters 1/(T s + 1)^2 (seed Eq. 6), discretised exactly (ZOH)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from devices.patient.model import zoh


@dataclass
class SecondOrderLowPass:
    """F(s) = 1/(T s + 1)^2 for N channels, states [x1, x2], output x2, unit DC gain."""

    time_constant_s: float
    dt_s: float
    n: int

    def __post_init__(self) -> None:
        if self.time_constant_s < 0:
            raise ValueError(f"filter time constant must be >= 0, got {self.time_constant_s!r}")
        self.passthrough = self.time_constant_s == 0
        if not self.passthrough:
            p = 1.0 / self.time_constant_s
            a = np.array([[-p, 0.0], [p, -p]])
            b = np.array([p, 0.0])
            ad, bd = zoh(a, b, self.dt_s)
            self.a11, self.a21, self.a22 = ad[0, 0], ad[1, 0], ad[1, 1]
            self.b1, self.b2 = bd[0], bd[1]
        self.x1 = np.zeros(self.n)
        self.x2 = np.zeros(self.n)

    def reset(self, value: np.ndarray) -> None:
        """Start in steady state at `value`."""
        self.x1 = np.array(value, dtype=float)
        self.x2 = np.array(value, dtype=float)

    def step(self, u: np.ndarray) -> np.ndarray:
        """Output at this sample, then advance the state with input u held over dt."""
        if self.passthrough:
            return np.asarray(u, dtype=float)
        y = self.x2
        self.x1, self.x2 = self.a11 * self.x1 + self.b1 * u, self.a21 * self.x1 + self.a22 * self.x2 + self.b2 * u
        return y
