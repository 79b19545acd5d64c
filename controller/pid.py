"""PID baseline on BIS with a filtered derivative, back-calculation anti-windup
(Astrom & Hagglund 2006, Advanced PID Control, ch. 3) and a first-order reference prefilter.

u = Kp e + I + D, e = BIS - r (BIS above the reference asks for more drug), D on the measurement
only, filtered Td/(1 + Td s/N); the integral is frozen while the BIS is invalid. The reference r
starts at the first valid BIS (the patient's E0) and relaxes to the target with time constant
`ref_tau_s` (a setpoint prefilter, Astrom & Hagglund 2006 sec. 3.4): a PID fed the full 50-BIS
step at once overdoses and undershoots at induction, whatever its gains.

Defaults tuned by a grid search (tools/tune_pid.py, `mcps.app.tuning.pid_grid_search`) on the 13
Table 1 patients. Objective (`mcps.app.tuning.PidScore.objective`): the mean over the patients of the
IAE (seed Eq. 7, BIS min) of a noise-free 20 min induction + maintenance at the default pump limit
(1200 mL/h of 10 mg/mL) + the mean IAE of a 30 min case with BIS noise (std 3, seed 1) and the +10
BIS step, + 100 per BIS of nadir below 45, per minute of TT (first BIS < 55) beyond 4 min and per
BIS of steady-state error (last minute, nominal) beyond 0.5. Grid: Kp {0.01, 0.02, 0.03, 0.045,
0.07, 0.1} mg/s per BIS x Ti {60, 120, 240, 480} s x Td {0, 3, 10, 30} s x ref_tau {30, 60, 90} s.
Best: Kp 0.03, Ti 480 s, Td 0 (a PI: with noise of std 3 any derivative action, clipped at zero
rate, rectifies the noise into an overdose), ref_tau 60 s; mean IAE 134 nominal / 166 noisy,
worst nadir 45.2, worst TT 3.9 min, worst steady-state error 0.31. A noise-free-only objective
picked Kp 0.07, Ti 120 s, Td 30 s, which drove every patient to BIS ~30 under noise + Struys.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from controller.base import (
    BaseController,
    Command,
    ControllerError,
    ControllerSetup,
    Handover,
    Modes,
    Observation,
    State,
    register,
)


class PidState(State, frozen=True, tag="pid/1"):
    """One patient's PID state after a sample: the internal Schnider model (ug/mL, Ce last, tracked for
    display and a bumpless switch), integral and filtered derivative terms (mg/s), the previous valid BIS,
    the prefiltered reference (BIS) and the last rate (mg/s)."""

    model_x_ug_per_ml: tuple[float, float, float, float]
    integral_mg_per_s: float
    derivative_mg_per_s: float
    previous_bis: float
    reference_bis: float
    last_rate_mg_per_s: float


@register("pid")
class PIDController(BaseController):
    state_type = PidState
    target_bis: float

    def __init__(self, setup: ControllerSetup, target_bis: float = 50.0, kp_mg_per_s_per_bis: float = 0.03,
                 ti_s: float = 480.0, td_s: float = 0.0, derivative_filter_n: float = 8.0,
                 tt_s: float | None = None, ref_tau_s: float = 60.0) -> None:
        if not (0 < target_bis < 100):
            raise ControllerError(f"target BIS must be in (0, 100), got {target_bis!r}")
        if not (kp_mg_per_s_per_bis >= 0 and ti_s > 0 and td_s >= 0 and derivative_filter_n > 0 and ref_tau_s >= 0):
            raise ControllerError("PID needs kp >= 0, ti > 0, td >= 0, N > 0 and ref_tau >= 0")
        super().__init__(setup)
        n = len(setup.patients)
        self.target_bis = float(target_bis)
        self.kp, self.ti, self.td, self.nf = float(kp_mg_per_s_per_bis), float(ti_s), float(td_s), float(derivative_filter_n)
        # tracking time constant: sqrt(Ti Td) for a PID, Ti for a PI (Astrom & Hagglund), at least dt
        self._tt_s = None if tt_s is None else float(tt_s)
        tt = float(tt_s) if tt_s is not None else (float(np.sqrt(ti_s * td_s)) if td_s > 0 else float(ti_s))
        self.tt = max(tt, float(setup.dt_s))
        self.ref_tau = float(ref_tau_s)
        self._ref_a = float(np.exp(-setup.dt_s / self.ref_tau)) if self.ref_tau > 0 else 0.0
        self.i = np.zeros(n)
        self.d = np.zeros(n)
        self.y_prev: np.ndarray | None = None
        self.ref: np.ndarray | None = None
        # self.law (BaseController): the internal Schnider model, tracked only for display and for a bumpless
        # switch to a model-based law

    def parameters(self) -> dict[str, Any]:
        return {"target_bis": self.target_bis, "kp_mg_per_s_per_bis": self.kp, "ti_s": self.ti, "td_s": self.td,
                "derivative_filter_n": self.nf, "tt_s": self._tt_s, "ref_tau_s": self.ref_tau}

    def set_target_bis(self, bis: float) -> None:
        if not (0 < bis < 100):
            raise ControllerError(f"target BIS must be in (0, 100), got {bis!r}")
        self.target_bis = float(bis)

    def step(self, obs: Observation) -> Command:
        dt = self.setup.dt_s
        self.law.advance(obs.delivered_mg_per_s)
        valid = np.asarray(obs.bis_valid, dtype=bool)
        y = np.asarray(obs.bis, dtype=float)
        if self.e0 is None and valid.all():
            self.e0 = y.copy()
        if self.y_prev is None:
            self.y_prev = y.copy()
            self.ref = np.where(valid, np.maximum(y, self.target_bis), self.target_bis)
        else:
            assert self.ref is not None  # set with y_prev
            self.ref = self.target_bis + (self.ref - self.target_bis) * self._ref_a
        e = y - self.ref
        # derivative on measurement, first-order filtered: Td/(1 + Td s / N)
        a = self.td / (self.td + self.nf * dt)
        self.d = np.where(valid, a * self.d + self.kp * self.td * self.nf / (self.td + self.nf * dt) * (y - self.y_prev), self.d)
        self.y_prev = np.where(valid, y, self.y_prev)
        v = self.kp * e + self.i + self.d
        u = np.minimum(np.maximum(v, 0.0), self.setup.max_rate_mg_per_s)
        # integrate with back-calculation; freeze while BIS is invalid
        self.i = np.where(valid, self.i + self.kp * dt / self.ti * e + dt / self.tt * (u - v), self.i)
        u = np.where(valid, u, obs.delivered_mg_per_s)
        self.last_rate = u
        n = len(y)
        return Command(u, np.full(n, np.nan), self.law.ce_ug_per_ml, np.zeros(n),
                       Modes.CLOSED_LOOP if valid.all() else Modes.HOLD_LAST_RATE)

    def warm_start(self, delivered_mg_per_s: np.ndarray, e0_bis: float | None = None) -> None:
        """Join a case under way: track the model from the pump's history; integrate from its last rate."""
        self.law.replay(delivered_mg_per_s)
        if len(delivered_mg_per_s):
            self.i = np.full(len(self.setup.patients), float(delivered_mg_per_s[-1]))
        if e0_bis is not None:
            self.e0 = np.full(len(self.setup.patients), float(e0_bis))

    def export_state(self) -> PidState | None:
        if self.y_prev is None or self.ref is None or len(self.setup.patients) != 1:
            return None
        x = self.law.x[0]
        return PidState((float(x[0]), float(x[1]), float(x[2]), float(x[3])), float(self.i[0]), float(self.d[0]),
                        float(self.y_prev[0]), float(self.ref[0]), float(self.last_rate[0]))

    def import_state(self, state: State) -> None:
        st = self._own(state, PidState)
        self.law.x = np.array([st.model_x_ug_per_ml])
        self.i, self.d = np.array([st.integral_mg_per_s]), np.array([st.derivative_mg_per_s])
        self.y_prev, self.ref = np.array([st.previous_bis]), np.array([st.reference_bis])
        self.last_rate = np.array([st.last_rate_mg_per_s])

    def take_over(self, h: Handover) -> None:
        """Bumpless: start the integrator at the old controller's last rate, the setpoint filter at target."""
        self.law.x = h.model_x_ug_per_ml.copy()
        self.e0 = None if h.e0_bis is None else np.array(h.e0_bis, dtype=float)
        self.i = np.array(h.last_rate_mg_per_s, dtype=float)
        self.ref = np.full(len(self.setup.patients), self.target_bis)
        self.y_prev = None
