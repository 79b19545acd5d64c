"""PID baseline on BIS with a filtered derivative and back-calculation anti-windup
(Astrom & Hagglund 2006, Advanced PID Control, ch. 3).

Gains were tuned on the 13 Table 1 patients by a grid search (tools/tune_pid.py) minimising the
mean IAE (Eq. 7) of a noise-free 20 min induction + maintenance with the nadir kept >= 45.
"""
from __future__ import annotations

import numpy as np

from controller.base import Command, ControllerSetup, Observation, register


@register("pid")
class PIDController:
    def __init__(self, setup: ControllerSetup, target_bis: float = 50.0, kp_mg_per_s_per_bis: float = 0.04,
                 ti_s: float = 300.0, td_s: float = 10.0, derivative_filter_n: float = 8.0,
                 tt_s: float | None = None) -> None:
        self.setup = setup
        n = len(setup.patients)
        self.target_bis = float(target_bis)
        self.kp, self.ti, self.td, self.nf = float(kp_mg_per_s_per_bis), float(ti_s), float(td_s), float(derivative_filter_n)
        self.tt = float(tt_s) if tt_s is not None else float(np.sqrt(ti_s * max(td_s, 1e-9)))
        self.i = np.zeros(n)
        self.d = np.zeros(n)
        self.y_prev: np.ndarray | None = None
        self.model_ce = np.zeros(n)

    def parameters(self) -> dict[str, float | str]:
        return {"algorithm": self.name, "target_bis": self.target_bis, "kp_mg_per_s_per_bis": self.kp,
                "ti_s": self.ti, "td_s": self.td, "derivative_filter_n": self.nf, "tt_s": self.tt}

    def set_target_bis(self, bis: float) -> None:
        if not (0 < bis < 100):
            raise ValueError(f"target BIS must be in (0, 100), got {bis!r}")
        self.target_bis = float(bis)

    def step(self, obs: Observation) -> Command:
        dt = self.setup.dt_s
        valid = np.asarray(obs.bis_valid, dtype=bool)
        y = np.asarray(obs.bis, dtype=float)
        if self.y_prev is None:
            self.y_prev = y.copy()
        e = y - self.target_bis  # BIS above target asks for more drug
        # derivative on measurement, first-order filtered: Td/(1 + Td s / N)
        a = self.td / (self.td + self.nf * dt)
        self.d = np.where(valid, a * self.d + self.kp * self.td * self.nf / (self.td + self.nf * dt) * (y - self.y_prev), self.d)
        self.y_prev = np.where(valid, y, self.y_prev)
        v = self.kp * e + self.i + self.d
        u = np.clip(v, 0.0, self.setup.max_rate_mg_per_s)
        # integrate with back-calculation; freeze while BIS is invalid
        self.i = np.where(valid, self.i + self.kp * dt / self.ti * e + dt / self.tt * (u - v), self.i)
        u = np.where(valid, u, obs.delivered_mg_per_s)
        n = len(y)
        return Command(u, np.full(n, np.nan), np.full(n, np.nan), np.zeros(n),
                       "closed-loop" if valid.all() else "hold-last-rate")
