"""EKF + MPC: an extended Kalman filter estimates the patient's effect-site dynamics and Hill curve from the
BIS, and a model predictive controller with an input-rate penalty chooses the infusion.

Design (after Aubouin-Pairault, Fiacchini & Dumon 2024, "Online identification of pharmacodynamic
parameters for closed-loop anesthesia with model predictive control", Comput Chem Eng 191:108837, which
estimates the PD online by an EKF or a moving-horizon estimator and feeds an MPC with an input-rate
penalty; and the MPC of the Python Anesthesia Simulator, Aubouin-Pairault et al. 2023, JOSS 8:5480): the
plasma compartments come from the controller's own Schnider model (`self.law`, driven by what the pump
delivered); what the population varies most and the loop needs most, the effect-site rate ke0
(Eleveld 2018: log-variance 0.70, and a typical value a third of Schnider's), the potency Ce50 (0.24) and
the Hill slope, are estimated per patient by an EKF on the state

    z = [Ce (ug/mL), a = ln(ke0 / ke0_Schnider), b = ln(Ce50 / Ce50_prior), c = ln(gamma / gamma_prior)],

Ce' = ke0 e^a (Cp - Ce) (Cp from the Schnider model, trapezoidal over the sample), a, b, c random walks,
measured through the Hill curve BIS = E0 - Emax r / (1 + r), r = (Ce / (Ce50_prior e^b))^(gamma_prior e^c),
with the population averages of the seed paper (`AVERAGE_PD`: Ce50 4.92 ug/mL, gamma 2.69, Emax 87.5) as
priors and the first valid BIS as E0. The random walk on b is the loop's integral action: a sustained
stimulation or any PD mismatch moves the potency estimate, as the seed law's innovation does, but through
the EKF's gain instead of a fixed low-pass. The controller never sees the patient's own PK or PD.

Controller: the future infusion is two blocks, u0 held for `block_s` and u1 for the rest of the horizon
(move blocking); predicted Ce is affine in (u0, u1) (exact ZOH responses of the Schnider plasma model,
the estimated ke0 for the effect site), BIS follows the estimated Hill curve, and

    J = sum_j w_j (BIS_j - r)^2 + lambda0 (u0 - u_prev)^2 + lambda1 (u1 - u0)^2,   0 <= u <= u_max,

w_j = `low_weight` where the predicted BIS is below r (an undershoot costs more than an overshoot: a deep
patient cannot be brought back, only left to wake), is minimised by a few projected Gauss-Newton steps
started from the best of the previous plan and the least-squares plan on Ce itself (scaled by 1, 1/2,
1/4, 1/8: on the flat foot of the Hill curve the BIS gradient alone would never leave a zero infusion).
The rate penalty (lambda0 = `rate_weight`, `induction_rate_weight` until the estimated BIS first reaches
target + `induction_band_bis`) and a decision every `decision_every_s` (the rate held in between) keep the
infusion smooth: the seed law's effect-site targeting alternates between the pump's limit and zero.
During the induction the potency random walk is faster (`induction_q_log_ce50`).

Cost and decision rate: the estimator runs every sample and the MPC every `decision_every_s` (30 s), one
compiled loop per patient (`mcps.core.jit`) vectorised over the batch: about 4 us per patient-step for a
whole 500-patient trial (patients, pump and metrics included) and a step p99 below 0.1 ms at N = 1, far
inside the 0.5 ms budget; the MPC needs no slower rate for its cost, the 30 s is for the infusion's
smoothness. Deterministic: no random numbers, no clock.

Defaults tuned on the trial of seed 1 (100 patients, Eleveld truth, noise std 3, Struys, 60 min) and
checked on the held seed 2 (500 patients): see the README's trial table. On the 13 Table 1 patients
(Schnider truth, the controller's own PK) it induces every patient (worst nadir 45.0, worst TT 2.6 min,
steady-state error <= 0.07 BIS noise-free), but rejects the Struys stimulation more slowly than the seed
law, whose exact model lets it switch the pump between its limit and zero (mean IAE 521 vs 311 BIS min
with noise seed 1, at about an eighteenth of its infusion total variation).

Safety: the rate is clamped to [0, pump maximum] (`rate_at_limit` in the state says when the law asked
for that much); the effect-site target implied by the BIS target is capped at `ce_max_ug_per_ml` and then
reported equal to the cap, which the controller node turns into a `target-ce-at-cap` alarm as for the
seed law (it learns the cap from `parameters()`); the estimated ke0 and Ce50 stay within a factor e^2 of
their priors and gamma within e. With the BIS invalid the filter only predicts and the MPC plans on the
model (mode fallback). The estimates, their covariance, the plan and the induction schedule are the
controller's state (`EkfMpcState`), which ControllerState and so the recording carry.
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
    StateMismatch,
    register,
    state_schema,
)
from mcps.core.jit import inline_kernel, kernel
from mcps.core.pkpd import schnider_parameters

_N_Z = _NZ = 4  # estimated state: Ce, ln ke0 factor, ln Ce50 factor, ln gamma factor
# |a|, |b|, |c| at most: ke0 and Ce50 within a factor e^2 of their priors, gamma within e^1
_BOUND = np.array([0.0, 2.0, 2.0, 1.0])


class EkfMpcState(State, frozen=True, tag="ekf-mpc/1"):
    """One patient's EKF-MPC state after a sample: the internal Schnider model (ug/mL, Ce last), the
    estimate (Ce ug/mL, ln ke0 factor, ln Ce50 factor, ln gamma factor) and its covariance (row-major 4 x 4),
    the estimated ke0 (1/min), Ce50 (ug/mL) and gamma those factors mean, E0 (None before the first valid BIS), the last rate
    and the planned maintenance rate (mg/s), whether the law asked beyond the pump's limit, whether the
    induction is still on, and the samples since the baseline (the decision clock)."""

    model_x_ug_per_ml: tuple[float, float, float, float]
    ce_ug_per_ml: float
    log_ke0_factor: float
    log_ce50_factor: float
    log_gamma_factor: float
    covariance: tuple[float, ...]
    ke0_per_min: float
    ce50_ug_per_ml: float
    gamma: float
    e0_bis: float | None
    last_rate_mg_per_s: float
    plan_rate_mg_per_s: float
    rate_at_limit: bool
    inducing: bool
    samples_since_baseline: int


@register("ekf-mpc")
class EkfMpcController(BaseController):
    """EKF estimation of ke0, Ce50 and gamma from the BIS, feeding a move-blocked MPC with an input-rate penalty
    (see the module docstring). Time constants and horizons in seconds, rates in mg/s."""

    state_type = EkfMpcState
    target_bis: float

    def __init__(self, setup: ControllerSetup, target_bis: float = 50.0, horizon_s: float = 300.0,
                 block_s: float = 30.0, eval_every_s: float = 5.0, rate_weight: float = 1e5,
                 plan_weight: float = 50.0, low_weight: float = 32.0, iterations: int = 4,
                 measurement_var_bis2: float = 36.0, q_log_ke0: float = 1e-6, q_log_ce50: float = 1e-5,
                 prior_var_log_ke0: float = 0.2, prior_var_log_ce50: float = 0.25,
                 ce_max_ug_per_ml: float = 10.0, decision_every_s: float = 30.0,
                 induction_rate_weight: float = 3000.0, induction_band_bis: float = 5.0,
                 induction_q_log_ce50: float | None = 3e-4, prior_var_log_gamma: float = 0.16,
                 q_log_gamma: float = 0.0) -> None:
        if not (0 < target_bis < 100):
            raise ControllerError(f"target BIS must be in (0, 100), got {target_bis!r}")
        dt = setup.dt_s
        if not (horizon_s >= 2 * dt and 0 < block_s < horizon_s and dt <= eval_every_s <= horizon_s):
            raise ControllerError("ekf-mpc needs dt <= eval_every_s <= horizon_s and 0 < block_s < horizon_s")
        if not (rate_weight >= 0 and plan_weight >= 0 and low_weight > 0 and iterations >= 1):
            raise ControllerError("ekf-mpc needs rate and plan weights >= 0, low_weight > 0, iterations >= 1")
        if not (measurement_var_bis2 > 0 and q_log_ke0 >= 0 and q_log_ce50 >= 0
                and prior_var_log_ke0 >= 0 and prior_var_log_ce50 >= 0):
            raise ControllerError("ekf-mpc needs a positive measurement variance and non-negative (co)variances")
        if not (prior_var_log_gamma >= 0 and q_log_gamma >= 0):
            raise ControllerError("ekf-mpc needs prior_var_log_gamma >= 0 and q_log_gamma >= 0")
        if not (decision_every_s >= dt and induction_rate_weight >= 0):
            raise ControllerError("ekf-mpc needs decision_every_s >= the sample time and induction_rate_weight >= 0")
        if not (ce_max_ug_per_ml > 0):
            raise ControllerError(f"ce_max_ug_per_ml must be positive, got {ce_max_ug_per_ml!r}")
        super().__init__(setup)
        n = len(setup.patients)
        self.target_bis = float(target_bis)
        self.horizon_s, self.block_s, self.eval_every_s = float(horizon_s), float(block_s), float(eval_every_s)
        self.rate_weight, self.plan_weight, self.low_weight = float(rate_weight), float(plan_weight), float(low_weight)
        self.iterations = int(iterations)
        self.measurement_var, self.q_ke0, self.q_ce50 = float(measurement_var_bis2), float(q_log_ke0), float(q_log_ce50)
        self.prior_ke0, self.prior_ce50 = float(prior_var_log_ke0), float(prior_var_log_ce50)
        self.ce_max = float(ce_max_ug_per_ml)
        self.prior_gamma, self.q_gamma = float(prior_var_log_gamma), float(q_log_gamma)
        self.decision_every_s, self.induction_rate_weight = float(decision_every_s), float(induction_rate_weight)
        self.induction_band = float(induction_band_bis)
        self.induction_q_ce50 = None if induction_q_log_ce50 is None else float(induction_q_log_ce50)
        if self.induction_q_ce50 is not None and not (self.induction_q_ce50 >= 0):
            raise ControllerError("ekf-mpc needs induction_q_log_ce50 >= 0 (or None: q_log_ce50 throughout)")
        self._decide_every = max(1, int(round(decision_every_s / dt)))
        self._k = 0  # samples since the first valid BIS: the decision clock
        self.inducing = np.ones(n, dtype=bool)
        self.ke0_nominal_per_s = np.array([schnider_parameters(p).ke0_per_min / 60.0 for p in setup.patients])
        h = int(round(horizon_s / dt))
        b = max(1, int(round(block_s / dt)))
        # plasma responses over the horizon from the internal model's exact ZOH (N, h+1): the free response's
        # row of Ad^j (c1 from x), and c1 per mg/s held over the first block, and over the rest
        self._free, self._u0, self._u1 = horizon_responses(self.law.ad, self.law.bd, h, b, 0)
        self._eval = max(1, int(round(eval_every_s / dt)))
        self.z = np.zeros((n, _N_Z))
        self.p = np.zeros((n, _N_Z, _N_Z))
        self._reset_covariance(np.ones(n, dtype=bool))
        self.plan = np.zeros(n)
        self.at_limit = np.zeros(n, dtype=bool)
        self._target_ce = np.zeros(n)
        self._c1_prev = np.zeros(n)

    def parameters(self) -> dict[str, Any]:
        return {"target_bis": self.target_bis, "horizon_s": self.horizon_s, "block_s": self.block_s,
                "eval_every_s": self.eval_every_s, "rate_weight": self.rate_weight, "plan_weight": self.plan_weight,
                "low_weight": self.low_weight, "iterations": self.iterations,
                "measurement_var_bis2": self.measurement_var, "q_log_ke0": self.q_ke0, "q_log_ce50": self.q_ce50,
                "prior_var_log_ke0": self.prior_ke0, "prior_var_log_ce50": self.prior_ce50,
                "ce_max_ug_per_ml": self.ce_max, "decision_every_s": self.decision_every_s,
                "induction_rate_weight": self.induction_rate_weight, "induction_band_bis": self.induction_band,
                "induction_q_log_ce50": self.induction_q_ce50,
                "prior_var_log_gamma": self.prior_gamma, "q_log_gamma": self.q_gamma}

    def set_target_bis(self, bis: float) -> None:
        if not (0 < bis < 100):
            raise ControllerError(f"target BIS must be in (0, 100), got {bis!r}")
        self.target_bis = float(bis)

    def _reset_covariance(self, mask: np.ndarray) -> None:
        self.p[mask] = np.diag([1e-4, self.prior_ke0, self.prior_ce50, self.prior_gamma])

    @property
    def ke0_per_min(self) -> np.ndarray:
        """The estimated effect-site rate constant of each patient (1/min)."""
        return self.ke0_nominal_per_s * 60.0 * np.exp(self.z[:, 1])

    @property
    def ce50_ug_per_ml(self) -> np.ndarray:
        """The estimated Ce50 of each patient (ug/mL)."""
        return AVERAGE_PD["ce50_ug_per_ml"] * np.exp(self.z[:, 2])

    @property
    def gamma(self) -> np.ndarray:
        """The estimated Hill slope of each patient."""
        return AVERAGE_PD["gamma"] * np.exp(self.z[:, 3])

    def step(self, obs: Observation) -> Command:
        self._c1_prev = self.law.x[:, 0].copy()
        self.law.advance(obs.delivered_mg_per_s)
        valid = np.asarray(obs.bis_valid, dtype=bool)
        bis = np.asarray(obs.bis, dtype=float)
        if self.e0 is None:
            if not valid.all():
                self.z[:, 0] = self.law.ce_ug_per_ml
                return self._hold(Modes.WAITING_FOR_BIS)
            self.e0 = bis.copy()
        pd: Any = AVERAGE_PD
        decide = self._k % self._decide_every == 0
        self._k += 1
        rate, plan, target_ce, at_limit = _ekf_mpc_step(
            self.law.x, self._c1_prev, self.z, self.p, bis, valid, self.e0, self.ke0_nominal_per_s,
            pd["ce50_ug_per_ml"], pd["gamma"], pd["emax_bis"], self.setup.dt_s, self.q_ke0, self.q_ce50,
            self.measurement_var, self._free, self._u0, self._u1, self._eval, self.target_bis, self.ce_max,
            self.last_rate, self.plan, self.setup.max_rate_mg_per_s, self.rate_weight, self.plan_weight,
            self.low_weight, self.iterations, _BOUND, self.inducing, self.induction_rate_weight,
            self.target_bis + self.induction_band, decide,
            self.q_ce50 if self.induction_q_ce50 is None else self.induction_q_ce50, self.q_gamma)
        self.last_rate, self.plan, self._target_ce, self.at_limit = rate, plan, target_ce, at_limit
        mode: Mode = Modes.CLOSED_LOOP if valid.all() else Modes.FALLBACK
        return Command(rate, target_ce, self.z[:, 0].copy(), self._potency_correction(), mode)

    def _potency_correction(self) -> np.ndarray:
        """Estimated Ce50 minus the prior's (ug/mL): what the Command calls its innovation (the seed law's
        innovation is its correction of the model's target Ce; this is the estimator's)."""
        return self.ce50_ug_per_ml - AVERAGE_PD["ce50_ug_per_ml"]

    def _hold(self, mode: Mode) -> Command:
        n = len(self.setup.patients)
        self.last_rate = np.zeros(n)
        return Command(np.zeros(n), self._target_ce.copy(), self.z[:, 0].copy(), self._potency_correction(), mode)

    def warm_start(self, delivered_mg_per_s: np.ndarray, e0_bis: float | None = None) -> None:
        """Join a case under way: the Schnider model through the pump's history, the estimate restarted from
        the priors at the model's Ce, the plan at the last delivered rate."""
        self.law.replay(delivered_mg_per_s)
        n = len(self.setup.patients)
        self._restart(None if e0_bis is None else np.full(n, float(e0_bis)),
                      np.full(n, float(delivered_mg_per_s[-1]) if len(delivered_mg_per_s) else 0.0))

    def take_over(self, h: Handover) -> None:
        """Bumpless switch: from an ekf-mpc controller (N = 1) its whole state; from another algorithm its
        Schnider model, baseline and last rate, the estimate restarted from the priors."""
        if isinstance(h.state, EkfMpcState):
            self.import_state(h.state)
            return
        self.law.x = h.model_x_ug_per_ml.copy()
        self._restart(None if h.e0_bis is None else np.array(h.e0_bis, dtype=float),
                      np.array(h.last_rate_mg_per_s, dtype=float))

    def _restart(self, e0: np.ndarray | None, rate: np.ndarray) -> None:
        self.e0 = e0
        self.z[:] = 0.0
        self.z[:, 0] = self.law.ce_ug_per_ml
        self._reset_covariance(np.ones(len(self.z), dtype=bool))
        self.last_rate = rate.copy()
        self.plan = rate.copy()
        # the induction schedule (fast potency learning, light rate penalty) stays on until the estimated BIS
        # first reaches target + band, which a takeover in maintenance meets at its first sample
        self.inducing[:] = True

    def export_state(self) -> EkfMpcState | None:
        """Single-patient state for a standby; None before the first valid BIS (nothing estimated yet)."""
        if self.e0 is None or len(self.setup.patients) != 1:
            return None
        x, z = self.law.x[0], self.z[0]
        cov = tuple(float(v) for v in self.p[0].ravel())
        return EkfMpcState((float(x[0]), float(x[1]), float(x[2]), float(x[3])), float(z[0]), float(z[1]),
                           float(z[2]), float(z[3]), cov, float(self.ke0_per_min[0]), float(self.ce50_ug_per_ml[0]),
                           float(self.gamma[0]), float(self.e0[0]),
                           float(self.last_rate[0]), float(self.plan[0]), bool(self.at_limit[0]),
                           bool(self.inducing[0]), int(self._k))

    def import_state(self, state: State) -> None:
        st = self._own(state, EkfMpcState)
        self.law.x = np.array([st.model_x_ug_per_ml])
        if len(st.covariance) != _N_Z * _N_Z:
            raise StateMismatch(state_schema(EkfMpcState), state_schema(st), f"covariance of {len(st.covariance)} values")
        self.z = np.array([[st.ce_ug_per_ml, st.log_ke0_factor, st.log_ce50_factor, st.log_gamma_factor]])
        self.p = np.array(st.covariance, dtype=float).reshape(1, _N_Z, _N_Z)
        self.e0 = None if st.e0_bis is None else np.array([st.e0_bis])
        self.last_rate = np.array([st.last_rate_mg_per_s])
        self.plan = np.array([st.plan_rate_mg_per_s])
        self.at_limit = np.array([st.rate_at_limit])
        self.inducing = np.array([st.inducing])
        self._k = int(st.samples_since_baseline)


def horizon_responses(ad: np.ndarray, bd: np.ndarray, h: int, b: int,
                      row: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Over j = 0..h of N discrete models (x' = Ad x + Bd u, exact ZOH): row `row` of Ad^j (N, h+1, 4), and
    state `row` per unit input held over the first b samples (N, h+1) and over the samples after them (N, h+1).
    Both MPCs' predictions are affine in their two-block plan through these."""
    n = ad.shape[0]
    free = np.empty((n, h + 1, 4))
    g0 = np.zeros((n, h + 1))
    g1 = np.zeros((n, h + 1))
    p = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    x0 = np.zeros((n, 4))
    x1 = np.zeros((n, 4))
    for j in range(h + 1):
        free[:, j] = p[:, row, :]
        g0[:, j], g1[:, j] = x0[:, row], x1[:, row]
        x0 = np.einsum("nij,nj->ni", ad, x0) + (bd if j < b else 0.0)
        x1 = np.einsum("nij,nj->ni", ad, x1) + (bd if j >= b else 0.0)
        p = np.einsum("nij,njk->nik", p, ad)
    return np.ascontiguousarray(free), g0, g1


# ---- compiled pieces shared by this module's kernel and controller/miso_mpc.py's, inlined into each (numba's
# IR). numba's cache tracks only the calling kernel's own file: after a change here, controller/miso_mpc.py's
# cached kernel must be recompiled (touch that file or clear its __pycache__).

@inline_kernel
def effect_site_decay(ke0_nom, a, dt):
    """The estimated effect-site rate ke0 = ke0_nominal e^a (1/s) and its decay over one sample e^(-ke0 dt)."""
    k = ke0_nom * np.exp(a)
    return k, np.exp(-k * dt)


@inline_kernel
def ekf_predict(z, p, i, pn, fp, ke0_nom, dt, cp_prev, cp_now, q_a, q_b, q_g):
    """EKF predict of patient i (z updated in place, the predicted covariance into pn): Ce' = ke0 e^a (Cp - Ce),
    trapezoidal Cp over the sample, a, b, c random walks of variances q_a, q_b, q_g per sample."""
    ce, a = z[i, 0], z[i, 1]
    k, al = effect_site_decay(ke0_nom, a, dt)
    cp_mid = 0.5 * (cp_prev + cp_now)
    f01 = -k * dt * al * (ce - cp_mid)  # d ce_new / d a
    z[i, 0] = al * ce + (1.0 - al) * cp_mid
    # P = F P F' + Q, F the identity but for row 0: [al, f01, 0, 0]
    for c in range(_NZ):
        fp[c] = al * p[i, 0, c] + f01 * p[i, 1, c]  # row 0 of F P
    for r in range(_NZ):
        for c in range(_NZ):
            pn[r, c] = p[i, r, c]
    pn[0, 0] = al * fp[0] + f01 * fp[1] + 1e-8
    for c in range(1, _NZ):
        pn[0, c] = fp[c]
        pn[c, 0] = fp[c]
    pn[1, 1] += q_a
    pn[2, 2] += q_b
    pn[3, 3] += q_g


@inline_kernel
def ekf_update(z, i, pn, hz, ph, r_var, innov):
    """EKF update of patient i with one BIS (measurement row hz, variance r_var, innovation BIS - predicted):
    S = H P H' + R; K = P H' / S; z += K innov; P -= K H P (z and pn in place)."""
    sv = r_var
    for r in range(_NZ):
        ph[r] = 0.0
        for c in range(_NZ):
            ph[r] += pn[r, c] * hz[c]
        sv += hz[r] * ph[r]
    for r in range(_NZ):
        z[i, r] += ph[r] / sv * innov
    for r in range(_NZ):
        for c in range(_NZ):
            pn[r, c] -= ph[r] * ph[c] / sv


@inline_kernel
def ekf_store(z, p, i, pn, bound):
    """Patient i's estimate clamped (Ce >= 0, |z_r| <= bound_r) and its covariance pn stored into p."""
    z[i, 0] = max(z[i, 0], 0.0)
    for r in range(1, _NZ):
        z[i, r] = min(max(z[i, r], -bound[r]), bound[r])
    for r in range(_NZ):
        for c in range(_NZ):
            p[i, r, c] = pn[r, c]


@inline_kernel
def target_ratio(e0, target, emax):
    """(E0 - target, Emax - E0 + target): the Hill curve reaches the target where r = first / second."""
    return e0 - target, emax - e0 + target


@inline_kernel
def effect_site_horizon(free, g0, g1, i, x, ce, al, ce_f, ce_a, ce_b):
    """Patient i's effect site over the horizon, affine in the plan: ce_f free (from the plasma model's state
    x[i] and today's ce), ce_a and ce_b per mg/s of the first block and of the rest (trapezoidal Cp, decay al)."""
    h = ce_f.shape[0] - 1
    x0, x1, x2, x3 = x[i, 0], x[i, 1], x[i, 2], x[i, 3]
    cf_prev = free[i, 0, 0] * x0 + free[i, 0, 1] * x1 + free[i, 0, 2] * x2 + free[i, 0, 3] * x3
    ce_f[0], ce_a[0], ce_b[0] = ce, 0.0, 0.0
    for j in range(h):
        cf = free[i, j + 1, 0] * x0 + free[i, j + 1, 1] * x1 + free[i, j + 1, 2] * x2 + free[i, j + 1, 3] * x3
        ce_f[j + 1] = al * ce_f[j] + (1.0 - al) * 0.5 * (cf_prev + cf)
        ce_a[j + 1] = al * ce_a[j] + (1.0 - al) * 0.5 * (g0[i, j] + g0[i, j + 1])
        ce_b[j + 1] = al * ce_b[j] + (1.0 - al) * 0.5 * (g1[i, j] + g1[i, j + 1])
        cf_prev = cf


@inline_kernel
def solve_2x2(a00, a01, a11, r0, r1):
    """(det, d0, d1) with (d0, d1) = A^-1 r for the symmetric A = [[a00, a01], [a01, a11]]; (0, 0, 0) where
    det is 0 (a Gauss-Newton step then stops; the regularised least-squares plan never meets it)."""
    det = a00 * a11 - a01 * a01
    if det == 0.0:
        return det, 0.0, 0.0
    return det, (a11 * r0 - a01 * r1) / det, (a00 * r1 - a01 * r0) / det


@inline_kernel
def clip(u, u_max):
    """u within [0, u_max]."""
    return min(max(u, 0.0), u_max)


@inline_kernel
def gauss_newton_step(h00, h01, h11, g0, g1, u0, u1, u_max):
    """One projected Gauss-Newton step of the plan (u0, u1) on the normal equations (h, g), within [0, u_max]:
    (True, new u0, new u1), or (False, u0, u1) unchanged where the Hessian is not positive (the search stops)."""
    det, d0, d1 = solve_2x2(h00, h01, h11, g0, g1)
    if not det > 0.0:
        return False, u0, u1
    return True, clip(u0 - d0, u_max), clip(u1 - d1, u_max)


@inline_kernel
def step_outputs(n):
    """A kernel's results for n patients, zero until set: rate, planned rate, a third rate or target, at limit."""
    return np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, dtype=np.bool_)


@inline_kernel
def scratch(h):
    """A kernel's work arrays: the effect site over the horizon (free, per first-block and per later mg/s; h+1
    each) and the EKF's row of F P, P H', measurement row H and predicted covariance."""
    return (np.empty(h + 1), np.empty(h + 1), np.empty(h + 1), np.empty(_NZ), np.empty(_NZ), np.empty(_NZ),
            np.empty((_NZ, _NZ)))


@inline_kernel
def tracking_weight(e, low_w):
    """The weight of a predicted BIS error e: low_w below the target (e < 0), 1 above."""
    return low_w if e < 0.0 else 1.0


@inline_kernel
def rate_cost(u0, u1, u_prev, lam0, lam1):
    """The plan's rate penalty lambda0 (u0 - u_prev)^2 + lambda1 (u1 - u0)^2."""
    return lam0 * (u0 - u_prev) ** 2 + lam1 * (u1 - u0) ** 2


@inline_kernel
def rate_gauss_newton(u0, u1, u_prev, lam0, lam1):
    """The rate penalty's Gauss-Newton terms (h00, h01, h11, g0, g1): its Hessian and gradient in (u0, u1)."""
    return lam0 + lam1, -lam1, lam1, lam0 * (u0 - u_prev) + lam1 * (u0 - u1), lam1 * (u1 - u0)


@inline_kernel
def gauss_newton_add(h00, h01, h11, g0, g1, w, j0, j1, e):
    """One residual e of weight w and Jacobian row (j0, j1) added to the normal equations (h, g)."""
    return h00 + w * j0 * j0, h01 + w * j0 * j1, h11 + w * j1 * j1, g0 + w * j0 * e, g1 + w * j1 * e


@kernel
def _hill(ce, ce50, gamma, e0, emax):
    """BIS and dBIS/dce and dBIS/d(ln ce50) of the controller's Hill model at one ce."""
    if ce <= 0.0:
        return e0, 0.0, 0.0
    r = (ce / ce50) ** gamma
    q = 1.0 + r
    s = emax * gamma * r / (q * q)  # -dBIS/d ln ce
    return e0 - emax * r / q, -s / ce, s


@kernel
def _cost(u0, u1, ce_f, ce_a, ce_b, every, ce50, gamma, e0, emax, ref, low_w, u_prev, lam0, lam1):
    """The MPC's cost J of the plan (u0, u1)."""
    h = ce_f.shape[0] - 1
    cost = rate_cost(u0, u1, u_prev, lam0, lam1)
    for j in range(every, h + 1, every):
        y, _, _ = _hill(ce_f[j] + u0 * ce_a[j] + u1 * ce_b[j], ce50, gamma, e0, emax)
        e = y - ref
        cost += tracking_weight(e, low_w) * e * e
    return cost


@kernel
def _ekf_mpc_step(x, c1_prev, z, p, bis, valid, e0, ke0_nom, ce50_prior, gamma, emax, dt, q_a, q_b, r_var,
                  free, g0, g1, every, target, ce_max, u_prev, plan, u_max, lam_m, lam1, low_w, iters, bound,
                  inducing, lam_i, induction_end_bis, decide, q_b_i, q_g):
    """One sample for N patients: EKF predict (trapezoidal effect site on the Schnider Cp) and update with
    the BIS where valid (z, p in place), then the two-block MPC's projected Gauss-Newton steps. Returns
    (rate, planned rate, target Ce, rate at the pump limit)."""
    n = x.shape[0]
    h = free.shape[1] - 1
    rate, plan_out, target_ce, at_limit = step_outputs(n)
    ce_f, ce_a, ce_b, fp, ph, hz, pn = scratch(h)
    for i in range(n):
        ekf_predict(z, p, i, pn, fp, ke0_nom[i], dt, c1_prev[i], x[i, 0], q_a, q_b_i if inducing[i] else q_b, q_g)
        if valid[i]:
            ce50 = ce50_prior * np.exp(z[i, 2])
            gam = gamma * np.exp(z[i, 3])
            y, hc, hb = _hill(z[i, 0], ce50, gam, e0[i], emax)
            hz[0], hz[1], hz[2] = hc, 0.0, hb
            hz[3] = -hb * np.log(z[i, 0] / ce50) if z[i, 0] > 0.0 else 0.0  # dBIS / d ln gamma
            ekf_update(z, i, pn, hz, ph, r_var, bis[i] - y)
        ekf_store(z, p, i, pn, bound)
        ce, a, b = z[i, 0], z[i, 1], z[i, 2]
        gam = gamma * np.exp(z[i, 3])
        # --- the target: the Ce that gives the target BIS on the estimated curve, capped
        ce50 = ce50_prior * np.exp(b)
        num, den = target_ratio(e0[i], target, emax)
        if num > 0.0 and den > 0.0:
            tce = min(ce50 * (num / den) ** (1.0 / gam), ce_max)
        elif num > 0.0:
            tce = ce_max
        else:
            tce = 0.0
        target_ce[i] = tce
        ref, _, _ = _hill(tce, ce50, gam, e0[i], emax)
        if inducing[i] and valid[i]:
            y_est, _, _ = _hill(ce, ce50, gam, e0[i], emax)
            if y_est <= induction_end_bis:
                inducing[i] = False
        lam0 = lam_i if inducing[i] else lam_m
        if not decide:  # between decisions: hold the rate, keep the plan
            rate[i] = clip(u_prev[i], u_max)
            plan_out[i] = plan[i]
            at_limit[i] = False
            continue
        # --- prediction: Ce over the horizon, affine in (u0, u1), with the estimated ke0
        _, al = effect_site_decay(ke0_nom[i], a, dt)
        effect_site_horizon(free, g0, g1, i, x, ce, al, ce_f, ce_a, ce_b)
        # --- projected Gauss-Newton on J(u0, u1), started at the better of the previous plan (last rate, last
        # plan) and the least-squares plan on Ce itself (the Hill curve is flat at Ce = 0, where the BIS
        # gradient alone would never leave a zero infusion)
        u0 = clip(u_prev[i], u_max)
        u1 = clip(plan[i], u_max)
        a00, a01, a11, r0, r1 = 1e-9, 0.0, 1e-9, 0.0, 0.0
        for j in range(every, h + 1, every):
            a00, a01, a11, r0, r1 = gauss_newton_add(a00, a01, a11, r0, r1, 1.0, ce_a[j], ce_b[j], tce - ce_f[j])
        _, d0, d1 = solve_2x2(a00, a01, a11, r0, r1)
        v0 = clip(d0, u_max)
        v1 = clip(d1, u_max)
        # candidates: the previous plan and the Ce plan scaled by 1, 1/2, 1/4, 1/8 (a plan whose Ce overshoot costs
        # more than it gains must not leave the previous plan, a zero infusion, the only start)
        best = _cost(u0, u1, ce_f, ce_a, ce_b, every, ce50, gam, e0[i], emax, ref, low_w, u_prev[i], lam0, lam1)
        f = 1.0
        for _ in range(4):
            cv = _cost(f * v0, f * v1, ce_f, ce_a, ce_b, every, ce50, gam, e0[i], emax, ref, low_w, u_prev[i], lam0,
                       lam1)
            if cv < best:
                best, u0, u1 = cv, f * v0, f * v1
            f *= 0.5
        for _ in range(iters):
            h00, h01, h11, g_0, g_1 = rate_gauss_newton(u0, u1, u_prev[i], lam0, lam1)
            for j in range(every, h + 1, every):
                c = ce_f[j] + u0 * ce_a[j] + u1 * ce_b[j]
                y, dy, _ = _hill(c, ce50, gam, e0[i], emax)
                e = y - ref
                h00, h01, h11, g_0, g_1 = gauss_newton_add(h00, h01, h11, g_0, g_1, tracking_weight(e, low_w),
                                                           dy * ce_a[j], dy * ce_b[j], e)
            stepped, u0, u1 = gauss_newton_step(h00, h01, h11, g_0, g_1, u0, u1, u_max)
            if not stepped:
                break
        at_limit[i] = u0 >= u_max
        rate[i] = u0
        plan_out[i] = u1
    return rate, plan_out, target_ce, at_limit
