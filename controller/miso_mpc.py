"""MISO EKF-MPC: controller/ekf_mpc.py's estimator and predictive law extended to propofol and remifentanil.

Design after Aubouin-Pairault B, Fiacchini M, Dang T, "Automated multi-drugs administration during total
intravenous anesthesia using multi-model predictive control" (the paper of BobAubouin/TIVA_Drug_Control:
extended Kalman filters of the response surface's PD parameters feeding a nonlinear MPC of propofol and
remifentanil from the BIS), and the single-drug EKF + MPC of Aubouin-Pairault, Fiacchini & Dumon 2024 that
controller/ekf_mpc.py follows; python-anesthesia-simulator itself carries the surface and a PID, no MPC.
Their NMPC weights the two rates in its cost (R = diag(2, 1)) and solves an NLP (IPOPT) every second; here, to stay a few microseconds per patient-step, the two rates keep a
FIXED remifentanil:propofol ratio (`ratio_ug_per_mg`, MisoPID's 2 ug/mg by default), so the plan is
controller/ekf_mpc.py's two-block propofol plan (u0 for `block_s`, u1 for the rest of the horizon) and
remifentanil follows it, u_r = min(ratio u_p, u_r max): the ratio breaks only at the remifentanil pump's
limit, which the prediction knows. The decision variable stays one propofol rate per block.

Internal model (from the patients' demographics, `demographics`, never their PD): Schnider propofol PK
(plasma, driven by what the propofol pump delivered, `obs.delivered_mg_per_s`), Minto 1997 remifentanil PK
with its effect site (driven by `remifentanil_delivered_ug_per_s` when given, else by the rate this
controller last asked for: 0 while its pump is lost), and the Bouillon 2004 surface with beta 0 (additive,
Bouillon's BIS fit): I = Ce_p / C50p + Ce_r / C50r, BIS = E0 - Emax I^g / (1 + I^g). An EKF on

    z = [Ce_p (ug/mL), a = ln(ke0 / ke0_Schnider), b = ln(C50p / C50p_prior), c = ln(g / g_prior)]

(ekf_mpc.py's, with the measurement through the surface at the Minto model's Ce_r) estimates the propofol
effect site, ke0, potency and slope from the BIS; priors `controller.base.AVERAGE_PD` (C50p 4.92 ug/mL,
gamma 2.69, Emax 87.5), C50r 19.3 ng/mL (Bouillon) and E0 the first valid BIS. C50r is not estimated: with
one BIS and a fixed ratio the two potencies are not separately identifiable (Aubouin-Pairault et al. meet
the same and grid them in a multi-model bank); b absorbs a remifentanil potency mismatch, and the random
walk on b is the loop's integral action.

MPC: J = sum_j w_j (BIS_j - r)^2 + lambda0 (u0 - u_prev)^2 + lambda1 (u1 - u0)^2 over the horizon, w_j =
`low_weight` below the target, 0 <= u <= the propofol pump's limit (both drugs' pump limits from mL/h at
their concentrations); projected Gauss-Newton from the best of the previous plan and the least-squares plan
on I itself (affine in the plan under the additive surface), scaled by 1, 1/2, 1/4, 1/8. As in ekf_mpc.py:
a decision every `decision_every_s` (the rates held in between), a light rate penalty and a faster potency
walk during induction (until the estimated BIS first reaches target + `induction_band_bis`). Anti-windup and
feasibility: the plan is clipped to the pumps (no integrator outside the estimator to wind up; b is bounded,
ke0 and C50p within e^2 of their priors, gamma within e); `at_limit` says when the plan sits at the limit.

Rules of the loop (per patient, `step`'s pump arguments; MisoPID's rules, controller/miso_pid.py):
- both pumps: the MISO plan above (loop "miso");
- remifentanil pump lost: propofol alone (loop "propofol-alone"): the ratio is 0 in the prediction, whose
  remifentanil effect site decays from the model's state, so the plan raises propofol as remifentanil's
  effect ebbs; replanned at once, from the last propofol rate (the rate penalty keeps it bumpless);
- propofol pump lost: both rates 0 (remifentanil is no hypnotic; an opioid run on without the hypnotic it was
  dosed beside is not a safe state), mode "waiting-for-devices" (loop "stopped"); the estimator runs on (its
  model knows nothing is delivered); when the pump returns the plan restarts at once from the propofol rate
  last asked for;
- invalid BIS: the filter only predicts and the MPC plans on the model (mode "fallback", as ekf_mpc.py);
- no valid BIS yet: both 0, "waiting-for-bis".

Cost: one compiled loop per patient (`mcps.core.jit`) vectorised over the batch, ekf_mpc.py's work plus one
more linear response (the filter, the effect-site horizon and the normal equations and steps are ekf_mpc.py's
compiled pieces, called from this kernel): measured here (2 shared cores) about 2 us per patient-step for 100 patients (a 20 min case
at 1 s: 0.24 s for all 100, plus 0.2 s to build the horizon responses), and at N = 1 a step of 33 us at p50, 85 us
at p99 (a decision every 15 s). Deterministic: no random numbers, no clock.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Final

import numpy as np

from controller.base import AVERAGE_PD, ControllerError, Observation, State
from controller.ekf_mpc import (
    clip,
    effect_site_decay,
    effect_site_horizon,
    ekf_predict,
    ekf_store,
    ekf_update,
    gauss_newton_add,
    gauss_newton_step,
    horizon_responses,
    rate_cost,
    rate_gauss_newton,
    scratch,
    solve_2x2,
    step_outputs,
    target_ratio,
    tracking_weight,
)
from controller.miso_pid import (
    DEFAULT_PROPOFOL_MAX_ML_PER_H,
    DEFAULT_RATIO_UG_PER_MG,
    DEFAULT_REMIFENTANIL_MAX_ML_PER_H,
    LOOPS,
    REMIFENTANIL_CONCENTRATION_UG_PER_ML,
    Loop,
    MisoCommand,
)
from mcps.core.jit import kernel
from mcps.core.messages import Mode, Modes
from mcps.core.minto import (
    DEFAULT_REMIFENTANIL_MODEL,
    DiscreteRemifentanil,
    RemifentanilDemographics,
    ml_per_h_to_ug_per_s,
    remifentanil_pk,
)
from mcps.core.pkpd import (
    DEFAULT_CONCENTRATION_MG_PER_ML,
    DiscretePK,
    ml_per_h_to_mg_per_s,
    schnider_parameters,
)
from mcps.core.surface import BOUILLON_C50R_NG_PER_ML

_NZ = 4  # estimated state: Ce_p, ln ke0 factor, ln C50p factor, ln gamma factor
_BOUND = np.array([0.0, 2.0, 2.0, 1.0])  # |a|, |b| at most 2, |c| at most 1
_MISO, _ALONE, _STOPPED = 0, 1, 2

Demographic = tuple[float, float, float, str]  # age_yr, weight_kg, height_cm, sex


class MisoMpcError(ControllerError):
    """MISO MPC parameters that do not make a controller."""

    def __init__(self, what: str, value: object) -> None:
        super().__init__(f"MISO MPC: {what}, got {value!r}")


class MisoMpcState(State, frozen=True, tag="miso-mpc/1"):
    """One patient's MISO MPC state after a sample: the internal Schnider propofol model (ug/mL) and Minto
    remifentanil model (ng/mL, Ce last in both), the estimate (Ce_p ug/mL, ln ke0, ln C50p and ln gamma
    factors) and its covariance (row-major 4 x 4), E0 (None before the first valid BIS), the propofol rate last
    asked for while running and the planned one (mg/s), the last remifentanil rate (ug/s), whether the plan sat
    at the propofol pump's limit, whether the induction is still on, the samples since the baseline (the
    decision clock) and the loop in force."""

    model_x_ug_per_ml: tuple[float, float, float, float]
    model_xr_ng_per_ml: tuple[float, float, float, float]
    ce_ug_per_ml: float
    log_ke0_factor: float
    log_ce50_factor: float
    log_gamma_factor: float
    covariance: tuple[float, ...]
    e0_bis: float | None
    last_rate_mg_per_s: float
    plan_rate_mg_per_s: float
    last_remifentanil_ug_per_s: float
    rate_at_limit: bool
    inducing: bool
    samples_since_baseline: int
    loop: Loop


def demographics_of(records: Sequence[Any]) -> tuple[Demographic, ...]:
    """The `demographics` parameter from records with age_yr, weight_kg, height_cm and sex (e.g. PatientTraits)."""
    return tuple((float(r.age_yr), float(r.weight_kg), float(r.height_cm), str(r.sex)) for r in records)


def _demographics(value: object, n: int) -> tuple[RemifentanilDemographics, ...]:
    if value is None:
        raise MisoMpcError("the patients' demographics are needed (one (age_yr, weight_kg, height_cm, sex) per "
                           "patient, `demographics_of(traits)`) for the Schnider and Minto models", value)
    try:
        rows = [tuple(v) for v in value]  # type: ignore[attr-defined]
        out = tuple(RemifentanilDemographics(float(a), float(w), float(h), s) for a, w, h, s in rows)
    except ControllerError:
        raise
    except Exception:  # noqa: BLE001 - any malformed row is the same user error, said once
        raise MisoMpcError("demographics must be (age_yr, weight_kg, height_cm, sex) rows", value) from None
    if len(out) != n:
        raise MisoMpcError(f"one demographics row per patient ({n})", len(out))
    return out


def _positive(name: str, v: float) -> float:
    if isinstance(v, bool) or not (np.isfinite(v) and v > 0):
        raise MisoMpcError(f"{name} must be positive", v)
    return float(v)


def _non_negative(name: str, v: float) -> float:
    if isinstance(v, bool) or not (np.isfinite(v) and v >= 0):
        raise MisoMpcError(f"{name} must be >= 0", v)
    return float(v)


# Defaults: ekf_mpc.py's but for four, chosen on the 13 Table 1 patients in the two-drug case (Minto, Bouillon
# C50r 19.3 ng/mL, beta 0) by `mcps.app.twodrug_sim.score`'s objective (30 min noise-free, and with noise std 3 seed 1
# and the +10 BIS step) over rate_weight {1e4, 3e4, 1e5, 3e5} x low_weight {16, 32, 64, 128} x q_log_ce50
# {1e-5, 3e-5, 1e-4} x decision_every_s {15, 30}: rate_weight 3e4 (ekf_mpc's 1e5), low_weight 128 (32),
# q_log_ce50 1e-4 (1e-5), decision_every_s 15 (30). Noise-free: mean IAE 58 BIS min, worst nadir 49.8, worst TT
# 2.3 min, worst final error 0.05 (miso-pid: 126, 45.9, 2.8, 0.28); noisy step case: mean IAE 145 (miso-pid 182).
# Beside miso-pid on cases not tuned on: the 13 patients for 60 min with the Struys stimulation and noise seed 2,
# mean IAE 376 vs 398, worst TT 3.7 vs 2.8 min, lowest BIS after minute 5 34.3 vs 33.7; `mcps trial` of 40 drawn
# patients (seed 1, schnider-bouillon, Struys, 60 min, noise), medians: time below 40 97 vs 291 s, IAE 407 vs 427,
# infusion TV 762 vs 6473 mg/min, in 40-60 75.7 vs 73.9 %, all induced within 5 min (miso-pid 37 of 40).
DEFAULTS: Final[dict[str, float]] = {
    "horizon_s": 300.0, "block_s": 30.0, "eval_every_s": 5.0, "rate_weight": 3e4, "plan_weight": 50.0,
    "low_weight": 128.0, "measurement_var_bis2": 36.0, "q_log_ke0": 1e-6, "q_log_ce50": 1e-4,
    "prior_var_log_ke0": 0.2, "prior_var_log_ce50": 0.25, "prior_var_log_gamma": 0.16, "q_log_gamma": 0.0,
    "decision_every_s": 15.0, "induction_rate_weight": 3000.0, "induction_band_bis": 5.0,
    "induction_q_log_ce50": 3e-4,
}


class MisoMPC:
    """The MISO EKF-MPC of the module docstring for N patients at sample time `dt_s`: rates in mg/s (propofol)
    and ug/s (remifentanil), pump limits in mL/h of the given concentrations, times in s."""

    def __init__(self, n_patients: int, dt_s: float, *, target_bis: float = 50.0,
                 demographics: Sequence[Sequence[Any]] | None = None,
                 ratio_ug_per_mg: float = DEFAULT_RATIO_UG_PER_MG,
                 horizon_s: float = DEFAULTS["horizon_s"], block_s: float = DEFAULTS["block_s"],
                 eval_every_s: float = DEFAULTS["eval_every_s"], rate_weight: float = DEFAULTS["rate_weight"],
                 plan_weight: float = DEFAULTS["plan_weight"], low_weight: float = DEFAULTS["low_weight"],
                 iterations: int = 4,
                 measurement_var_bis2: float = DEFAULTS["measurement_var_bis2"],
                 q_log_ke0: float = DEFAULTS["q_log_ke0"], q_log_ce50: float = DEFAULTS["q_log_ce50"],
                 prior_var_log_ke0: float = DEFAULTS["prior_var_log_ke0"],
                 prior_var_log_ce50: float = DEFAULTS["prior_var_log_ce50"],
                 prior_var_log_gamma: float = DEFAULTS["prior_var_log_gamma"],
                 q_log_gamma: float = DEFAULTS["q_log_gamma"],
                 decision_every_s: float = DEFAULTS["decision_every_s"],
                 induction_rate_weight: float = DEFAULTS["induction_rate_weight"],
                 induction_band_bis: float = DEFAULTS["induction_band_bis"],
                 induction_q_log_ce50: float = DEFAULTS["induction_q_log_ce50"],
                 c50r_ng_per_ml: float = BOUILLON_C50R_NG_PER_ML,
                 remifentanil_model: str = DEFAULT_REMIFENTANIL_MODEL,
                 propofol_max_ml_per_h: float = DEFAULT_PROPOFOL_MAX_ML_PER_H,
                 remifentanil_max_ml_per_h: float = DEFAULT_REMIFENTANIL_MAX_ML_PER_H,
                 propofol_concentration_mg_per_ml: float = DEFAULT_CONCENTRATION_MG_PER_ML,
                 remifentanil_concentration_ug_per_ml: float = REMIFENTANIL_CONCENTRATION_UG_PER_ML) -> None:
        if isinstance(n_patients, bool) or not isinstance(n_patients, int) or n_patients < 1:
            raise MisoMpcError("the number of patients must be a positive integer", n_patients)
        dt = _positive("the sample time", dt_s)
        if not (0 < target_bis < 100):
            raise MisoMpcError("the target BIS must be in (0, 100)", target_bis)
        if not (horizon_s >= 2 * dt and 0 < block_s < horizon_s and dt <= eval_every_s <= horizon_s):
            raise MisoMpcError("horizons need dt <= eval_every_s <= horizon_s, 0 < block_s < horizon_s and "
                               "horizon_s >= 2 dt (horizon_s, block_s, eval_every_s)", (horizon_s, block_s, eval_every_s))
        if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
            raise MisoMpcError("iterations must be an integer >= 1", iterations)
        if not decision_every_s >= dt:
            raise MisoMpcError("decision_every_s must be at least the sample time", decision_every_s)
        if not np.isfinite(induction_band_bis):
            raise MisoMpcError("induction_band_bis must be a number", induction_band_bis)
        self.n, self.dt_s, self.target_bis = n_patients, dt, float(target_bis)
        self.ratio = _positive("ratio_ug_per_mg", ratio_ug_per_mg)
        pats = _demographics(demographics, n_patients)
        self._params: dict[str, Any] = {
            "target_bis": self.target_bis, "demographics": demographics_of(pats), "ratio_ug_per_mg": self.ratio,
            "horizon_s": float(horizon_s), "block_s": float(block_s), "eval_every_s": float(eval_every_s),
            "rate_weight": _non_negative("rate_weight", rate_weight),
            "plan_weight": _non_negative("plan_weight", plan_weight), "low_weight": _positive("low_weight", low_weight),
            "iterations": int(iterations), "measurement_var_bis2": _positive("measurement_var_bis2", measurement_var_bis2),
            "q_log_ke0": _non_negative("q_log_ke0", q_log_ke0), "q_log_ce50": _non_negative("q_log_ce50", q_log_ce50),
            "prior_var_log_ke0": _non_negative("prior_var_log_ke0", prior_var_log_ke0),
            "prior_var_log_ce50": _non_negative("prior_var_log_ce50", prior_var_log_ce50),
            "prior_var_log_gamma": _non_negative("prior_var_log_gamma", prior_var_log_gamma),
            "q_log_gamma": _non_negative("q_log_gamma", q_log_gamma), "decision_every_s": float(decision_every_s),
            "induction_rate_weight": _non_negative("induction_rate_weight", induction_rate_weight),
            "induction_band_bis": float(induction_band_bis),
            "induction_q_log_ce50": _non_negative("induction_q_log_ce50", induction_q_log_ce50),
            "c50r_ng_per_ml": _positive("c50r_ng_per_ml", c50r_ng_per_ml), "remifentanil_model": str(remifentanil_model),
            "propofol_max_ml_per_h": _positive("propofol_max_ml_per_h", propofol_max_ml_per_h),
            "remifentanil_max_ml_per_h": _positive("remifentanil_max_ml_per_h", remifentanil_max_ml_per_h),
            "propofol_concentration_mg_per_ml": _positive("propofol_concentration_mg_per_ml",
                                                          propofol_concentration_mg_per_ml),
            "remifentanil_concentration_ug_per_ml": _positive("remifentanil_concentration_ug_per_ml",
                                                              remifentanil_concentration_ug_per_ml)}
        p = self._params
        self.up_max_mg_per_s = float(ml_per_h_to_mg_per_s(p["propofol_max_ml_per_h"],
                                                          p["propofol_concentration_mg_per_ml"]))
        self.ur_max_ug_per_s = float(ml_per_h_to_ug_per_s(p["remifentanil_max_ml_per_h"],
                                                          p["remifentanil_concentration_ug_per_ml"]))
        self._pk = DiscretePK.build([schnider_parameters(d) for d in pats], dt)
        self._rk = DiscreteRemifentanil.build([remifentanil_pk(d, p["remifentanil_model"]) for d in pats], dt)
        self._ke0_nominal_per_s = np.array([schnider_parameters(d).ke0_per_min / 60.0 for d in pats])
        h = int(round(horizon_s / dt))
        b = max(1, int(round(block_s / dt)))
        self._eval = max(1, int(round(eval_every_s / dt)))
        self._decide_every = max(1, int(round(decision_every_s / dt)))
        # responses over the horizon from the internal models' exact ZOH, (N, h+1): propofol plasma (row 0 of
        # Ad^j, and c1 per mg/s held over the first block / the rest), remifentanil effect site (row 3)
        self._free, self._g0, self._g1 = horizon_responses(self._pk.ad, self._pk.bd, h, b, 0)
        self._free_r, self._r0, self._r1 = horizon_responses(self._rk.pk.ad, self._rk.pk.bd, h, b, 3)
        self._pd = (float(AVERAGE_PD["ce50_ug_per_ml"]), float(AVERAGE_PD["gamma"]), float(AVERAGE_PD["emax_bis"]))
        self.x = np.zeros((n_patients, 4))
        self.xr = np.zeros((n_patients, 4))
        self.z = np.zeros((n_patients, _NZ))
        self.p = np.zeros((n_patients, _NZ, _NZ))
        self.p[:] = np.diag([1e-4, p["prior_var_log_ke0"], p["prior_var_log_ce50"], p["prior_var_log_gamma"]])
        self.e0: np.ndarray | None = None
        self.last_rate = np.zeros(n_patients)
        self.plan = np.zeros(n_patients)
        self.last_r = np.zeros(n_patients)
        self.at_limit = np.zeros(n_patients, dtype=bool)
        self.inducing = np.ones(n_patients, dtype=bool)
        self.loop = np.full(n_patients, _MISO)
        self._k = 0

    # ---- the contract of controller/miso.py ---------------------------------------------------------------

    def parameters(self) -> dict[str, Any]:
        """The constructor's keyword arguments: `MisoMPC(n, dt, **c.parameters())` builds an equal controller."""
        return dict(self._params)

    def set_target_bis(self, bis: float) -> None:
        if not (0 < bis < 100):
            raise MisoMpcError("the target BIS must be in (0, 100)", bis)
        self.target_bis = float(bis)
        self._params["target_bis"] = self.target_bis

    @property
    def ke0_per_min(self) -> np.ndarray:
        """The estimated propofol effect-site rate constant of each patient (1/min)."""
        return self._ke0_nominal_per_s * 60.0 * np.exp(self.z[:, 1])

    @property
    def ce50_ug_per_ml(self) -> np.ndarray:
        """The estimated propofol C50 of each patient (ug/mL)."""
        return self._pd[0] * np.exp(self.z[:, 2])

    @property
    def gamma(self) -> np.ndarray:
        """The estimated surface slope of each patient."""
        return self._pd[1] * np.exp(self.z[:, 3])

    def _flags(self, v: bool | np.ndarray, name: str) -> np.ndarray:
        a = np.asarray(v)
        if a.dtype != bool:
            raise MisoMpcError(f"{name} must be True/False (one for all patients or one per patient)", v)
        return np.broadcast_to(a, (self.n,))

    def step(self, obs: Observation, *, propofol_pump: bool | np.ndarray = True,
             remifentanil_pump: bool | np.ndarray = True,
             remifentanil_delivered_ug_per_s: np.ndarray | None = None) -> MisoCommand:
        """One sample: the BIS observation with the propofol the pump delivered over the last period, which pumps
        are there, and (if known) the remifentanil delivered over the last period (else the rate last asked
        for); returns both rates (module docstring's rules)."""
        n = self.n
        pp, pr = self._flags(propofol_pump, "propofol_pump"), self._flags(remifentanil_pump, "remifentanil_pump")
        loop = np.where(~pp, _STOPPED, np.where(~pr, _ALONE, _MISO))
        ur_in = self.last_r if remifentanil_delivered_ug_per_s is None else np.broadcast_to(
            np.asarray(remifentanil_delivered_ug_per_s, dtype=float), (n,))
        c1_prev = self.x[:, 0].copy()
        self.x = self._pk.step(self.x, np.ascontiguousarray(np.broadcast_to(
            np.asarray(obs.delivered_mg_per_s, dtype=float), (n,))))
        self.xr = self._rk.step(self.xr, np.ascontiguousarray(ur_in))
        valid = np.ascontiguousarray(np.broadcast_to(np.asarray(obs.bis_valid, dtype=bool), (n,)))
        bis = np.ascontiguousarray(np.broadcast_to(np.asarray(obs.bis, dtype=float), (n,)))
        if self.e0 is None:
            if not valid.all():
                self.z[:, 0] = self.x[:, 3]
                self.loop = loop
                self.last_r = np.zeros(n)
                mode: Mode = Modes.WAITING_FOR_DEVICES if (loop == _STOPPED).any() else Modes.WAITING_FOR_BIS
                return MisoCommand(np.zeros(n), np.zeros(n), tuple(LOOPS[int(k)] for k in loop), mode)
            self.e0 = bis.copy()
        decide = (self._k % self._decide_every == 0) | (loop != self.loop)
        self._k += 1
        rho = np.where(loop == _MISO, self.ratio, 0.0)
        running = loop != _STOPPED
        p = self._params
        ce50, gam, emax = self._pd
        rate, plan, ur, at_limit = _miso_mpc_step(
            self.x, c1_prev, self.xr, self.z, self.p, bis, valid, self.e0, self._ke0_nominal_per_s, ce50, gam, emax,
            p["c50r_ng_per_ml"], self.dt_s, p["q_log_ke0"], p["q_log_ce50"], p["measurement_var_bis2"],
            self._free, self._g0, self._g1, self._free_r, self._r0, self._r1, self._eval, self.target_bis,
            self.last_rate, self.plan, self.up_max_mg_per_s, self.ur_max_ug_per_s, rho, running,
            p["rate_weight"], p["plan_weight"], p["low_weight"], p["iterations"], _BOUND, self.inducing,
            p["induction_rate_weight"], self.target_bis + p["induction_band_bis"], decide,
            p["induction_q_log_ce50"], p["q_log_gamma"])
        self.last_rate = np.where(running, rate, self.last_rate)
        self.plan, self.at_limit, self.loop = plan, at_limit, loop
        up = np.where(running, rate, 0.0)
        self.last_r = ur
        if not running.all():
            mode = Modes.WAITING_FOR_DEVICES
        elif not valid.all():
            mode = Modes.FALLBACK
        else:
            mode = Modes.CLOSED_LOOP
        return MisoCommand(up, ur, tuple(LOOPS[int(k)] for k in loop), mode)

    def export_state(self) -> MisoMpcState | None:
        """The state after the last sample (N = 1); None before the first valid BIS or for N > 1."""
        if self.e0 is None or self.n != 1:
            return None
        x, xr, z = self.x[0], self.xr[0], self.z[0]
        return MisoMpcState(
            (float(x[0]), float(x[1]), float(x[2]), float(x[3])), (float(xr[0]), float(xr[1]), float(xr[2]),
                                                                    float(xr[3])),
            float(z[0]), float(z[1]), float(z[2]), float(z[3]), tuple(float(v) for v in self.p[0].ravel()),
            float(self.e0[0]), float(self.last_rate[0]), float(self.plan[0]), float(self.last_r[0]),
            bool(self.at_limit[0]), bool(self.inducing[0]), int(self._k), LOOPS[int(self.loop[0])])

    def import_state(self, state: Any) -> None:
        """Take a MISO MPC state (N = 1): the next step goes on exactly as the exporter's would."""
        if not isinstance(state, MisoMpcState):
            raise MisoMpcError("a state of another algorithm was offered", type(state).__name__)
        if self.n != 1:
            raise MisoMpcError("a state is one patient's; this controller has", self.n)
        if len(state.covariance) != _NZ * _NZ:
            raise MisoMpcError(f"the covariance needs {_NZ * _NZ} values", len(state.covariance))
        self.x = np.array([state.model_x_ug_per_ml], dtype=float)
        self.xr = np.array([state.model_xr_ng_per_ml], dtype=float)
        self.z = np.array([[state.ce_ug_per_ml, state.log_ke0_factor, state.log_ce50_factor, state.log_gamma_factor]])
        self.p = np.array(state.covariance, dtype=float).reshape(1, _NZ, _NZ)
        self.e0 = None if state.e0_bis is None else np.array([state.e0_bis])
        self.last_rate, self.plan = np.array([state.last_rate_mg_per_s]), np.array([state.plan_rate_mg_per_s])
        self.last_r = np.array([state.last_remifentanil_ug_per_s])
        self.at_limit, self.inducing = np.array([state.rate_at_limit]), np.array([state.inducing])
        self._k = int(state.samples_since_baseline)
        self.loop = np.array([LOOPS.index(state.loop)])


@kernel
def _surface(cp, cr, c50p, c50r, gamma, e0, emax):
    """BIS of the additive surface at (Ce_p, Ce_r), -dBIS/d ln I (s) and I."""
    i = max(cp, 0.0) / c50p + max(cr, 0.0) / c50r
    if i <= 0.0:
        return e0, 0.0, 0.0
    r = i ** gamma
    q = 1.0 + r
    return e0 - emax * r / q, emax * gamma * r / (q * q), i


@kernel
def _cost(u0, u1, ce_f, ce_a, ce_b, cr_f, cr_a, cr_b, rho, ur_max, every, c50p, c50r, gamma, e0, emax, ref,
          low_w, u_prev, lam0, lam1):
    """The MPC's cost J of the propofol plan (u0, u1), remifentanil min(rho u, ur_max) beside it."""
    h = ce_f.shape[0] - 1
    v0 = min(rho * u0, ur_max)
    v1 = min(rho * u1, ur_max)
    cost = rate_cost(u0, u1, u_prev, lam0, lam1)
    for j in range(every, h + 1, every):
        y, _, _ = _surface(ce_f[j] + u0 * ce_a[j] + u1 * ce_b[j], cr_f[j] + v0 * cr_a[j] + v1 * cr_b[j], c50p, c50r,
                           gamma, e0, emax)
        e = y - ref
        cost += tracking_weight(e, low_w) * e * e
    return cost


@kernel
def _miso_mpc_step(x, c1_prev, xr, z, p, bis, valid, e0, ke0_nom, c50p_prior, gamma_prior, emax, c50r, dt, q_a,
                   q_b, r_var, free, g0, g1, free_r, r0, r1, every, target, u_prev, plan, u_max, ur_max, rho,
                   running, lam_m, lam1, low_w, iters, bound, inducing, lam_i, induction_end_bis, decide, q_b_i,
                   q_g):
    """One sample for N patients: EKF predict and update (z, p in place), then the two-block MPC of the propofol
    plan with remifentanil at the ratio. Returns (propofol rate, planned rate, remifentanil rate, at limit)."""
    n = x.shape[0]
    h = free.shape[1] - 1
    rate, plan_out, ur, at_limit = step_outputs(n)
    ce_f, ce_a, ce_b, fp, ph, hz, pn = scratch(h)
    cr_f = np.empty(h + 1)
    for i in range(n):
        # --- EKF predict and update: ekf_mpc.py's filter, the measurement through the surface at the Minto Ce_r
        ekf_predict(z, p, i, pn, fp, ke0_nom[i], dt, c1_prev[i], x[i, 0], q_a, q_b_i if inducing[i] else q_b, q_g)
        cer = xr[i, 3]
        if valid[i]:
            c50p = c50p_prior * np.exp(z[i, 2])
            gam = gamma_prior * np.exp(z[i, 3])
            y, s, ii = _surface(z[i, 0], cer, c50p, c50r, gam, e0[i], emax)
            if ii > 0.0:
                hz[0] = -s / ii / c50p  # dBIS / d Ce_p
                hz[2] = s / ii * max(z[i, 0], 0.0) / c50p  # dBIS / d ln C50p
                hz[3] = -s * np.log(ii)  # dBIS / d ln gamma
            else:
                hz[0], hz[2], hz[3] = 0.0, 0.0, 0.0
            hz[1] = 0.0
            ekf_update(z, i, pn, hz, ph, r_var, bis[i] - y)
        ekf_store(z, p, i, pn, bound)
        ce, a = z[i, 0], z[i, 1]
        c50p = c50p_prior * np.exp(z[i, 2])
        gam = gamma_prior * np.exp(z[i, 3])
        if inducing[i] and valid[i]:
            y_est, _, _ = _surface(ce, cer, c50p, c50r, gam, e0[i], emax)
            if y_est <= induction_end_bis:
                inducing[i] = False
        if not running[i]:  # propofol pump lost: nothing of either drug
            plan_out[i] = plan[i]
            continue
        lam0 = lam_i if inducing[i] else lam_m
        if not decide[i]:  # between decisions: hold the rates, keep the plan
            rate[i] = clip(u_prev[i], u_max)
            ur[i] = min(rho[i] * rate[i], ur_max)
            plan_out[i] = plan[i]
            continue
        # --- prediction over the horizon: Ce_p affine in (u0, u1) with the estimated ke0; Ce_r from Minto
        _, al = effect_site_decay(ke0_nom[i], a, dt)
        effect_site_horizon(free, g0, g1, i, x, ce, al, ce_f, ce_a, ce_b)
        r0_, r1_, r2_, r3_ = xr[i, 0], xr[i, 1], xr[i, 2], xr[i, 3]
        cr_f[0] = cer
        for j in range(h):
            cr_f[j + 1] = (free_r[i, j + 1, 0] * r0_ + free_r[i, j + 1, 1] * r1_ + free_r[i, j + 1, 2] * r2_
                           + free_r[i, j + 1, 3] * r3_)
        cr_a = r0[i]
        cr_b = r1[i]
        rh = rho[i]
        # the target interaction I* that gives the target BIS on the estimated curve
        num, den = target_ratio(e0[i], target, emax)
        i_target = (num / den) ** (1.0 / gam) if (num > 0.0 and den > 0.0) else 0.0
        ref = target if num > 0.0 else e0[i]
        # --- least-squares plan on I (affine in the plan while remifentanil stays below its limit)
        u0 = clip(u_prev[i], u_max)
        u1 = clip(plan[i], u_max)
        a00, a01, a11, q0, q1 = 1e-9, 0.0, 1e-9, 0.0, 0.0
        for j in range(every, h + 1, every):
            a00, a01, a11, q0, q1 = gauss_newton_add(
                a00, a01, a11, q0, q1, 1.0, ce_a[j] / c50p + rh * cr_a[j] / c50r, ce_b[j] / c50p + rh * cr_b[j] / c50r,
                i_target - ce_f[j] / c50p - cr_f[j] / c50r)
        _, d0, d1 = solve_2x2(a00, a01, a11, q0, q1)
        v0 = clip(d0, u_max)
        v1 = clip(d1, u_max)
        best = _cost(u0, u1, ce_f, ce_a, ce_b, cr_f, cr_a, cr_b, rh, ur_max, every, c50p, c50r, gam, e0[i], emax,
                     ref, low_w, u_prev[i], lam0, lam1)
        f = 1.0
        for _ in range(4):
            cv = _cost(f * v0, f * v1, ce_f, ce_a, ce_b, cr_f, cr_a, cr_b, rh, ur_max, every, c50p, c50r, gam, e0[i],
                       emax, ref, low_w, u_prev[i], lam0, lam1)
            if cv < best:
                best, u0, u1 = cv, f * v0, f * v1
            f *= 0.5
        # --- projected Gauss-Newton on J(u0, u1)
        for _ in range(iters):
            h00, h01, h11, g_0, g_1 = rate_gauss_newton(u0, u1, u_prev[i], lam0, lam1)
            d0 = rh if rh * u0 < ur_max else 0.0  # d u_r / d u_p of each block (0 at the remifentanil limit)
            d1 = rh if rh * u1 < ur_max else 0.0
            w0 = min(rh * u0, ur_max)
            w1 = min(rh * u1, ur_max)
            for j in range(every, h + 1, every):
                y, s, ii = _surface(ce_f[j] + u0 * ce_a[j] + u1 * ce_b[j], cr_f[j] + w0 * cr_a[j] + w1 * cr_b[j],
                                    c50p, c50r, gam, e0[i], emax)
                if ii <= 0.0:
                    continue
                e = y - ref
                dy = -s / ii  # dBIS / dI
                h00, h01, h11, g_0, g_1 = gauss_newton_add(
                    h00, h01, h11, g_0, g_1, tracking_weight(e, low_w), dy * (ce_a[j] / c50p + d0 * cr_a[j] / c50r),
                    dy * (ce_b[j] / c50p + d1 * cr_b[j] / c50r), e)
            stepped, u0, u1 = gauss_newton_step(h00, h01, h11, g_0, g_1, u0, u1, u_max)
            if not stepped:
                break
        at_limit[i] = u0 >= u_max
        rate[i] = u0
        plan_out[i] = u1
        ur[i] = min(rh * u0, ur_max)
    return rate, plan_out, ur, at_limit
