"""The seed paper's model-based controller (Fig. 5).

target BIS -> inverse Hill (Eq. 5, Table 2 average PD, measured E0) -> target Ce; measured BIS ->
F1 -> inverse Hill -> apparent Ce; innovation i = F2(apparent Ce - model Ce) corrects the model's
target (target - i), so a persistent PD mismatch is removed (zero steady-state error); the
deviation d = (target - i) - model Ce becomes an infusion by effect-site targeting
(`controller.targeting`, Shafer & Gregg 1992), saturated at the pump limit.

**Time unit of Tf1 and Tf2: seconds.** The paper prints Tf1 = 0.1 and Tf2 = 9.7871 without a
unit. `mcps.app.tuning.degradation_curve` repeats its Fig. 6 procedure (Eq. 8 worst case over the 13
Table 1 patients; IAE of Eq. 7 over the whole 40 min case with a +10 BIS step from minute 10 to
20; IAE_n without F1/F2 and without noise; IAE_n,filter with F1 = 0.1 and F2 = Tf2; the induction
refinement below switched off). Noise-free IAE_n,filter: the worst-case degradation rises with Tf2
and crosses 30 % at Tf2 = 11.1 s (about 27 % at 9.7871 s); read in minutes the same
curve is already 84 % at 0.5 min and ~1200 % at 9.7871 min.
With BIS noise (std 3, seed 1) in IAE_n,filter the curve is U-shaped, ~95 % at 0.5 s (noise
passed to the innovation) and 72 % at its minimum, Tf2 = 12.7 s, the noise/regulation balance the
paper describes; it never reaches 30 % (in minutes it is > 100 % everywhere). Both readings put
the paper's 9.7871 in seconds. Tf1 = 0.1 s is then far below the 1 s sample time, i.e. F1 is
nearly a pass-through, as the paper says ("eliminating the potential disturbance with no free of
affecting the system").

**Induction refinement (gain-scheduled F2).** The paper tunes F2 "by gain scheduling" and only
for the maintenance stage (Fig. 6). During induction the innovation is not an estimate of the
steady-state PD mismatch: for a patient whose Hill curve is much steeper than the average one
(patient 9, gamma 6.89), apparent Ce - model Ce first falls (the BIS has not moved yet) and then
recovers, so an innovation that follows it instantly raises the corrected target above its final
value, and effect-site targeting loads the effect site to that transient peak: nadir 44.3. We
therefore use a slower F2 (`tf2_induction_s`, 20 s) until the F1-filtered BIS first reaches
target + `induction_band_bis`, then switch each patient to the maintenance Tf2 (the filter states
carry over, so the switch is bumpless). With this every Table 1 patient keeps its nadir >= 45 (see
tests/test_controllers.py): worst nadir 47.4 (patient 9, was 44.3), worst TT 2.9 min (patient
6, was 2.2), steady-state error 0.0 by minute 20.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from controller.base import (
    AVERAGE_PD,
    BaseController,
    Command,
    ControllerError,
    ControllerSetup,
    Handover,
    Mode,
    Modes,
    Observation,
    State,
    register,
)
from controller.filters import SecondOrderLowPass, _lowpass2_step, lowpass2_coefficients
from controller.targeting import _largest_rate
from mcps.core.jit import kernel
from mcps.core.pkpd import inverse_hill, inverse_hill_1, zoh_apply

_CE50, _GAMMA, _EMAX = (float(AVERAGE_PD[k]) for k in ("ce50_ug_per_ml", "gamma", "emax_bis"))


class ModelBasedState(State, frozen=True, tag="model-based/1"):
    """One patient's state of the model-based controller after a sample: the internal Schnider model
    (ug/mL, Ce last), the second-order filters F1 (BIS) and F2 (ug/mL), the innovation, E0 and whether
    the induction F2 schedule is still on. `e0_bis` is None before the first valid BIS."""

    model_x_ug_per_ml: tuple[float, float, float, float]
    f1_x1: float
    f1_x2: float
    f2_x1: float
    f2_x2: float
    innovation_ug_per_ml: float
    e0_bis: float | None
    inducing: bool


@register("model-based")
class ModelBasedController(BaseController):
    """Model-based propofol controller; filter time constants in seconds (see module docstring)."""

    state_type = ModelBasedState
    target_bis: float

    def __init__(self, setup: ControllerSetup, target_bis: float = 50.0, tf1_s: float = 0.1,
                 tf2_s: float = 9.7871, tf2_induction_s: float | None = 20.0,
                 induction_band_bis: float = 5.0, ce_max_ug_per_ml: float = 10.0) -> None:
        if not (0 < target_bis < 100):
            raise ControllerError(f"target BIS must be in (0, 100), got {target_bis!r}")
        if tf1_s < 0 or tf2_s < 0 or (tf2_induction_s is not None and tf2_induction_s <= 0):
            raise ControllerError("filter time constants must be >= 0 (tf2_induction_s > 0 or None)")
        if tf2_induction_s is not None and tf2_s == 0:
            raise ControllerError("tf2_induction_s needs a filtered F2 (tf2_s > 0); pass tf2_induction_s=None")
        if not (ce_max_ug_per_ml > 0):
            raise ControllerError(f"ce_max_ug_per_ml must be positive, got {ce_max_ug_per_ml!r}")
        super().__init__(setup)
        n = len(setup.patients)
        self.target_bis = float(target_bis)
        self.tf1_s, self.tf2_s, self.ce_max = float(tf1_s), float(tf2_s), float(ce_max_ug_per_ml)
        self.tf2_induction_s = None if tf2_induction_s is None else float(tf2_induction_s)
        self.induction_band = float(induction_band_bis)
        self.f1 = SecondOrderLowPass(self.tf1_s, setup.dt_s, n)
        self.f2 = SecondOrderLowPass(self.tf2_s, setup.dt_s, n)
        self.inducing = np.full(n, self.tf2_induction_s is not None)
        self._inducing_any = self.tf2_induction_s is not None
        if self.tf2_induction_s is not None:
            self.f2.schedule(self.inducing, self.tf2_induction_s)
        self._prime = False  # after a warm start or takeover: start F1/F2 at the current signals
        self.innovation = np.zeros(n)
        self._ce_target = np.zeros(n)
        self._last_target = np.zeros(n)
        # the usual sample (every BIS valid, E0 known, F1 and F2 filtering) runs as one compiled call
        self._fused = not self.f1.passthrough and not self.f2.passthrough
        self._f2_maintenance = np.array(lowpass2_coefficients(self.tf2_s, setup.dt_s)) if self.tf2_s > 0 else None
        self._ended = np.zeros(n, dtype=bool)  # the fused sample marks here the channels whose induction ended

    def parameters(self) -> dict[str, Any]:
        return {"target_bis": self.target_bis, "tf1_s": self.tf1_s, "tf2_s": self.tf2_s,
                "tf2_induction_s": self.tf2_induction_s, "induction_band_bis": self.induction_band,
                "ce_max_ug_per_ml": self.ce_max}

    def set_target_bis(self, bis: float) -> None:
        if not (0 < bis < 100):
            raise ControllerError(f"target BIS must be in (0, 100), got {bis!r}")
        self.target_bis = float(bis)
        if self.e0 is not None:
            self._ce_target = self._inv(np.full(len(self.e0), self.target_bis))

    def _inv(self, bis: np.ndarray) -> np.ndarray:
        assert self.e0 is not None
        pd: Any = AVERAGE_PD  # scalars: inverse_hill broadcasts them over the patients
        return inverse_hill(bis, pd["ce50_ug_per_ml"], pd["gamma"], self.e0, pd["emax_bis"], self.ce_max)

    def step(self, obs: Observation) -> Command:
        valid = np.asarray(obs.bis_valid, dtype=bool)
        all_valid = np.count_nonzero(valid) == valid.size
        if all_valid and self._fused and self.e0 is not None and not self._prime:
            return self._steady_step(obs)
        self.law.advance(obs.delivered_mg_per_s)
        if self.e0 is None:
            if not all_valid:
                return self._hold(obs, Modes.WAITING_FOR_BIS)
            self.e0 = np.array(obs.bis, dtype=float)
            self.f1.reset(self.e0)
            self._ce_target = self._inv(np.full(len(self.e0), self.target_bis))
        bis = np.asarray(obs.bis, dtype=float)
        if self._prime and all_valid:
            self.f1.reset(bis)
        y = self.f1.step(bis if all_valid else np.where(valid, bis, self.f1.x2))
        if self._inducing_any:
            ended = self.inducing & valid & (y <= self.target_bis + self.induction_band)
            if ended.any():
                self.f2.schedule(ended, self.tf2_s)
                self.inducing = self.inducing & ~ended
                self._inducing_any = bool(self.inducing.any())
        raw = self._inv(y) - self.law.ce_ug_per_ml
        if self._prime and all_valid:
            self.f2.reset(raw)  # bumpless: the current mismatch is already known
            self._prime = False
        if all_valid:
            self.innovation = self.f2.step(raw)
        else:  # BIS invalid: freeze the innovation and keep targeting on the model (open loop)
            i_now = self.f2.step(np.where(valid, raw, self.innovation))
            self.innovation = np.where(valid, i_now, self.innovation)
        target = np.minimum(np.maximum(self._ce_target - self.innovation, 0.0), self.ce_max)
        self._last_target = target
        rate = self.law.rate_for(target)
        self.last_rate = rate
        mode: Mode = Modes.CLOSED_LOOP if all_valid else Modes.FALLBACK
        # law.x is replaced, never written in place, so its Ce column can be handed out as is
        return Command(rate, target, self.law.ce_ug_per_ml, self.innovation, mode)

    def _steady_step(self, obs: Observation) -> Command:
        """`step` for a sample with every BIS valid, E0 known and no priming: the same operations in the
        same order as the general path, in one compiled call (a sample's work then costs one dispatch,
        which matters most right after the process wakes up; tested equal bit for bit). The call takes the
        filters' coefficients as one array each and gives its per-patient results as one fresh array (rows:
        F1 and F2 states, target Ce, rate): each array crossing into or out of compiled code costs about as
        much as the arithmetic of a few patients."""
        f1, f2, law = self.f1, self.f2, self.law
        assert self._f2_maintenance is not None  # fused only with a filtering F2
        x, out, n_ended = _closed_loop_step(
            law._c, law.x, np.asarray(obs.delivered_mg_per_s, dtype=float), np.asarray(obs.bis, dtype=float),
            f1.coef, f1.x1, f1.x2, f2.coef, f2.x1, f2.x2, self._f2_maintenance, self.inducing, self._ended,
            self.target_bis + self.induction_band, self.e0, _CE50, _GAMMA, _EMAX, self.ce_max, self._ce_target,
            law._s, law._w, law.max_rate_mg_per_s)
        self.innovation = f2.x2  # F2's output at this sample: its state before the update
        law.x = x
        f1.x1, f1.x2, f2.x1, f2.x2, target, rate = out
        if n_ended:  # the kernel switched these channels to the maintenance F2 (and out of `inducing`)
            ended = self._ended.copy()
            f2.tc_s = np.where(ended, self.tf2_s, f2.tc_s)
            self.inducing = self.inducing & ~ended
            self._inducing_any = bool(self.inducing.any())
        self._last_target = target
        self.last_rate = rate
        return Command(rate, target, x[:, 3], self.innovation, Modes.CLOSED_LOOP)

    def warm_start(self, delivered_mg_per_s: np.ndarray, e0_bis: float | None = None) -> None:
        """Join a case already under way: run the internal model through the pump's delivered history
        (one average rate per sample period) and take the monitor's awake baseline as E0."""
        self.law.replay(delivered_mg_per_s)
        if e0_bis is not None:
            self._set_e0(np.full(len(self.setup.patients), float(e0_bis)))
        self._end_induction()
        self._prime = True

    def take_over(self, h: Handover) -> None:
        """Bumpless switch from another controller: its internal model, baseline and last rate; from a
        model-based one (N = 1), its whole state (filters, innovation, induction schedule)."""
        if isinstance(h.state, ModelBasedState):
            self.import_state(h.state)
            self.last_rate = h.last_rate_mg_per_s.copy()
            return
        self.law.x = h.model_x_ug_per_ml.copy()
        if h.e0_bis is not None:
            self._set_e0(np.array(h.e0_bis, dtype=float))
        self.last_rate = h.last_rate_mg_per_s.copy()
        self._end_induction()
        self._prime = True

    def export_state(self) -> ModelBasedState | None:
        """Single-patient state for a standby; None before the first valid BIS (nothing to track yet)."""
        if self.e0 is None or len(self.setup.patients) != 1:
            return None
        x = self.law.x[0]
        return ModelBasedState((float(x[0]), float(x[1]), float(x[2]), float(x[3])), float(self.f1.x1[0]),
                               float(self.f1.x2[0]), float(self.f2.x1[0]), float(self.f2.x2[0]),
                               float(self.innovation[0]), float(self.e0[0]), bool(self.inducing[0]))

    def import_state(self, state: State) -> None:
        st = self._own(state, ModelBasedState)
        self.law.x = np.array([st.model_x_ug_per_ml])
        self.f1.x1, self.f1.x2 = np.array([st.f1_x1]), np.array([st.f1_x2])
        self.f2.x1, self.f2.x2 = np.array([st.f2_x1]), np.array([st.f2_x2])
        self.innovation = np.array([st.innovation_ug_per_ml])
        if st.e0_bis is not None and (self.e0 is None or self.e0[0] != st.e0_bis):
            self._set_e0(np.array([st.e0_bis]))
            self.f1.x1, self.f1.x2 = np.array([st.f1_x1]), np.array([st.f1_x2])
        if not st.inducing and self._inducing_any:
            self._end_induction()
        self._prime = False

    def _set_e0(self, e0: np.ndarray) -> None:
        self.e0 = e0
        self.f1.reset(e0)
        self._ce_target = self._inv(np.full(len(e0), self.target_bis))

    def _end_induction(self) -> None:
        if self._inducing_any:
            self.f2.schedule(self.inducing, self.tf2_s)
            self.inducing[:] = False
            self._inducing_any = False

    def _hold(self, obs: Observation, mode: Mode) -> Command:
        z = np.zeros(len(obs.bis))
        return Command(z, self._last_target, self.law.ce_ug_per_ml.copy(), self.innovation.copy(), mode)


@kernel
def _closed_loop_step(c, x, delivered, bis, f1c, f1x1, f1x2, f2c, f2x1, f2x2, m, inducing, ended,
                      induction_end_bis, e0, ce50, gamma, emax, ce_max, ce_target, s, w, max_rate):
    """One sample of `ModelBasedController.step` with every BIS valid (seed Fig. 5): model advance, F1,
    end of induction (F2 to its maintenance coefficients m, in place, the channel marked in `ended` and
    cleared in `inducing`), inverse Hill (Eq. 5), innovation (F2), corrected target, effect-site targeting.
    Built from the same kernels as the general path. Returns the new model state, one fresh (6, N) array
    (F1 x1, x2, F2 x1, x2, target Ce, rate) and how many channels ended their induction."""
    n = x.shape[0]
    xn = zoh_apply(c, x, delivered)
    out = np.empty((6, n))
    y = f1x2
    n1, n2 = _lowpass2_step(f1c[0], f1c[1], f1c[2], f1c[3], f1c[4], f1x1, y, bis)
    n_ended = 0
    raw = np.empty(n)
    for i in range(n):
        ended[i] = False
        if inducing[i] and y[i] <= induction_end_bis:
            ended[i] = True
            n_ended += 1
            inducing[i] = False
            f2c[0, i], f2c[1, i], f2c[2, i], f2c[3, i], f2c[4, i] = m[0], m[1], m[2], m[3], m[4]
        raw[i] = inverse_hill_1(y[i], ce50, gamma, e0[i], emax, ce_max) - xn[i, 3]
    m1, m2 = _lowpass2_step(f2c[0], f2c[1], f2c[2], f2c[3], f2c[4], f2x1, f2x2, raw)
    target = np.empty(n)
    for i in range(n):
        target[i] = np.minimum(np.maximum(ce_target[i] - f2x2[i], 0.0), ce_max)
    rate = _largest_rate(s, w, xn, target, max_rate)
    for i in range(n):
        out[0, i], out[1, i], out[2, i], out[3, i], out[4, i], out[5, i] = n1[i], n2[i], m1[i], m2[i], target[i], rate[i]
    return xn, out, n_ended
