"""In-process closed-loop two-drug case: the two-drug patient core, the BIS monitor's noise model and the MISO
PID core, stepped together (no processes, no network). Returns arrays; no CLI here (wiring is later work).

Per sample k: true BIS of state k (`mcps.core.twodrug.TwoDrugBatch`, Bouillon 2004 surface) -> monitor
(+ disturbance(t_k) + noise_k, clamped; `devices.monitor.model`, the noise streams of `mcps.app.sim`) ->
`controller.miso_pid.MisoPID.step` with the pumps present at t_k -> both rates -> patient.step. The rates
reach the patient as commanded; a lost pump delivers nothing.

With `TwoDrugCase.pumps` the case is what the network runs (`mcps up --controller miso-pid`, lockstep), bit for
bit: the law is built with both pumps' drug-library limits (`controller.miso_node.limits_parameters`), its rates
are turned into each pump's mL/h as the two-drug controller node turns them (`pump_rates_ml_per_h`), each drug's
pump core (`devices.pump.model.PumpCore` with its `devices.pump.library.DRUG_LIBRARY` entry) delivers them, and
the patient takes the delivered mg/s (remifentanil as ug/s, 1000 x mg/s, as the two-drug patient device does).
The rates in the result are then the delivered ones.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import product
from types import MappingProxyType
from typing import Any

import numpy as np

from controller.base import Observation
from controller.miso import MISO_CONTROLLERS, make_miso
from controller.miso_node import (
    DRUGS,
    PumpLimits,
    limits_parameters,
    patient_parameters,
    pump_rates_ml_per_h,
    takes_remifentanil_delivery,
)
from devices.monitor.model import BandLimitedNoise, disturbance_by_name, measured_bis, noise_rng
from devices.patient.model import DEFAULT_PATIENT_ID, PatientTraits, patient_by_id
from devices.pump.model import DrugLibraryEntry, PumpCore
from mcps.core.errors import McpsError
from mcps.core.metrics import CaseMetrics, case_metrics
from mcps.core.minto import DEFAULT_REMIFENTANIL_MODEL
from mcps.core.net import DEFAULT_DT_S
from mcps.core.surface import BOUILLON_BETA
from mcps.core.twodrug import TwoDrugBatch


class TwoDrugSimError(McpsError, ValueError):
    """A two-drug case that cannot be run as asked."""

    def __init__(self, what: str, value: object) -> None:
        super().__init__(f"two-drug case: {what}, got {value!r}")


@dataclass(frozen=True)
class TwoDrugCase:
    """One in-process two-drug case: Table 1 patients, duration and sample time (s), the target BIS, the
    monitor's noise (None: noise-free) and disturbance profile, the surface's beta, the remifentanil PK model,
    the times (s) from which a pump is lost (None: never) and the MISO PID's keyword arguments."""

    patient_ids: tuple[int, ...] = (DEFAULT_PATIENT_ID,)
    duration_s: float = 1800.0
    dt_s: float = DEFAULT_DT_S
    target_bis: float = 50.0
    noise_seed: int | None = None
    noise_std_bis: float = 3.0
    disturbance: str = "none"
    beta: float = BOUILLON_BETA
    remifentanil_model: str = DEFAULT_REMIFENTANIL_MODEL
    remifentanil_pump_lost_at_s: float | None = None
    propofol_pump_lost_at_s: float | None = None
    controller_params: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    controller: str = "miso-pid"  # a name of `controller.miso.MISO_CONTROLLERS`
    pumps: bool = False  # through both drugs' pump cores, as the network delivers (module docstring)
    syringe_ml: float = 500.0  # each pump's syringe (with `pumps`)

    def __post_init__(self) -> None:
        if not self.patient_ids:
            raise TwoDrugSimError("at least one patient id is needed", self.patient_ids)
        if not (self.duration_s >= self.dt_s > 0):
            raise TwoDrugSimError("duration and sample time need duration >= dt > 0", (self.duration_s, self.dt_s))


@dataclass(frozen=True)
class TwoDrugResult:
    """Per-sample arrays (steps, N): time (steps,), the true BIS (drug effect), the measured one (+ disturbance
    + noise, clamped) and the observed one (+ disturbance, clamped, no noise), both rates as given, propofol
    Cp/Ce (ug/mL) and remifentanil Cp/Ce (ng/mL) of the state each sample saw; loop names per sample and patient."""

    case: TwoDrugCase
    t_s: np.ndarray
    bis_true: np.ndarray
    bis_measured: np.ndarray
    bis_observed: np.ndarray
    propofol_mg_per_s: np.ndarray
    remifentanil_ug_per_s: np.ndarray
    cp_ug_per_ml: np.ndarray
    ce_ug_per_ml: np.ndarray
    cp_remifentanil_ng_per_ml: np.ndarray
    ce_remifentanil_ng_per_ml: np.ndarray
    loop: tuple[tuple[str, ...], ...]

    def metrics(self, measured: bool = False) -> list[CaseMetrics]:
        """Per-patient metrics (`mcps.core.metrics.case_metrics`) of the observed BIS (or the measured one)
        against the case's target; their dose is propofol's (mg), remifentanil's is `remifentanil_dose_ug`."""
        bis = self.bis_measured if measured else self.bis_observed
        return [case_metrics(self.t_s, bis[:, i], True, self.case.target_bis, self.propofol_mg_per_s[:, i],
                             self.case.dt_s) for i in range(bis.shape[1])]

    def remifentanil_dose_ug(self) -> np.ndarray:
        """Total remifentanil per patient (ug), the rates held over each sample."""
        return self.remifentanil_ug_per_s.sum(axis=0) * self.case.dt_s


def _noise(case: TwoDrugCase, traits: Sequence[PatientTraits], steps: int) -> np.ndarray:
    """(steps, N): patient i's stream is its Table 1 id (else its index i), as `mcps.app.sim` draws it."""
    n = len(traits)
    if case.noise_seed is None:
        return np.zeros((steps, n))
    streams = [int(tr.id) if tr.id.isdigit() else i for i, tr in enumerate(traits)]
    return np.stack([BandLimitedNoise(noise_rng(case.noise_seed, s), case.dt_s, case.noise_std_bis).take(steps)
                     for s in streams], axis=1)


def run_twodrug_case(case: TwoDrugCase, patients: TwoDrugBatch | None = None,
                     progress: Callable[[int, int], None] | None = None) -> TwoDrugResult:
    """Simulate the case (module docstring); `patients` overrides the batch built from the ids (same order;
    then only the ids' count is used, each patient's noise stream coming from its traits' id as in
    `mcps.app.sim`). `progress(k, steps)` is called every `max(1, steps // 100)` samples and at the end."""
    batch = patients or TwoDrugBatch(tuple(patient_by_id(i) for i in case.patient_ids), case.dt_s,
                                     remifentanil_model=case.remifentanil_model, beta=case.beta)
    if batch.n != len(case.patient_ids) or batch.dt_s != case.dt_s:
        raise TwoDrugSimError("the patient batch must match the case's patients and sample time",
                              (batch.n, batch.dt_s))
    n, dt = batch.n, case.dt_s
    steps = int(round(case.duration_s / dt))
    params = dict(case.controller_params)
    pumps: tuple[PumpCore, PumpCore] | None = None
    if case.pumps:
        entries = _library()
        lims = tuple(PumpLimits(e.concentration_mg_per_ml, e.max_rate_ml_per_h) for e in entries)
        cls = MISO_CONTROLLERS[case.controller]
        params = {**limits_parameters(cls, lims[0], lims[1]), **patient_parameters(cls, batch.traits), **params}
        pumps = (PumpCore(entries[0], n, case.syringe_ml), PumpCore(entries[1], n, case.syringe_ml))
    ctrl = make_miso(case.controller, n, dt, target_bis=case.target_bis, **params)
    t = np.arange(steps) * dt
    dist_s = disturbance_by_name(case.disturbance).array(t)
    dist = dist_s.tolist()
    noise = np.ascontiguousarray(_noise(case, batch.traits, steps))
    every = max(1, steps // 100)
    out = {k: np.empty((steps, n)) for k in ("bis_true", "bis_measured", "up", "ur", "cp", "ce", "cpr", "cer")}
    loops: list[tuple[str, ...]] = []
    valid = np.ones(n, dtype=bool)
    up = np.zeros(n)
    ur = np.zeros(n)  # (with `pumps`, what a law that takes it is given: the delivery of the step before)
    takes_r = takes_remifentanil_delivery(ctrl)
    r_lost = np.inf if case.remifentanil_pump_lost_at_s is None else case.remifentanil_pump_lost_at_s
    p_lost = np.inf if case.propofol_pump_lost_at_s is None else case.propofol_pump_lost_at_s
    for k in range(steps):
        tk = float(t[k])
        bis_true = batch.bis()
        y = measured_bis(bis_true, dist[k], noise[k])
        pr_ok, pp_ok = bool(tk < r_lost), bool(tk < p_lost)
        extra = {"remifentanil_delivered_ug_per_s": ur} if pumps is not None and takes_r else {}
        cmd = ctrl.step(Observation(tk, y, valid, up), propofol_pump=pp_ok, remifentanil_pump=pr_ok, **extra)
        if pumps is None:
            up = cmd.propofol_mg_per_s if pp_ok else np.zeros(n)
            ur = cmd.remifentanil_ug_per_s if pr_ok else np.zeros(n)
        else:
            up, ur = _deliver(pumps, lims, cmd.propofol_mg_per_s, cmd.remifentanil_ug_per_s, pp_ok, pr_ok, dt)
        out["bis_true"][k], out["bis_measured"][k], out["up"][k], out["ur"][k] = bis_true, y, up, ur
        out["cp"][k], out["ce"][k] = batch.x[:, 0], batch.x[:, 3]
        out["cpr"][k], out["cer"][k] = batch.xr[:, 0], batch.xr[:, 3]
        loops.append(cmd.loop)
        batch.step(up, ur)
        if progress is not None and ((k + 1) % every == 0 or k + 1 == steps):
            progress(k + 1, steps)
    bis_observed = measured_bis(out["bis_true"], dist_s[:, None], 0.0)
    return TwoDrugResult(case, t, out["bis_true"], out["bis_measured"], bis_observed, out["up"], out["ur"], out["cp"], out["ce"],
                         out["cpr"], out["cer"], tuple(loops))


def _library() -> tuple[DrugLibraryEntry, DrugLibraryEntry]:
    """The propofol and remifentanil drug-library entries the network's pumps use (`mcps pump --drug NAME`)."""
    from devices.pump.library import DRUG_LIBRARY
    return DRUG_LIBRARY[DRUGS[0]], DRUG_LIBRARY[DRUGS[1]]


def _deliver(pumps: tuple[PumpCore, PumpCore], lims: tuple[PumpLimits, ...], up_mg_per_s: np.ndarray,
             ur_ug_per_s: np.ndarray, propofol_ok: bool, remifentanil_ug_ok: bool,
             dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """One step of both pumps as the network runs it: the node's mL/h per patient (`pump_rates_ml_per_h`), each
    pump core's delivery (mg/s); a lost pump delivers nothing. Returns propofol mg/s and remifentanil ug/s."""
    rates = [pump_rates_ml_per_h(float(p), float(r), lims[0], lims[1]) for p, r in zip(up_mg_per_s, ur_ug_per_s)]
    out = []
    for j, (pump, ok) in enumerate(zip(pumps, (propofol_ok, remifentanil_ug_ok))):
        if ok:
            pump.set_rate(np.array([r[j] for r in rates]))
            out.append(pump.step(dt_s) / dt_s)
        else:
            out.append(np.zeros(pump.n))
    return out[0], out[1] * 1000.0


@dataclass(frozen=True)
class MisoScore:
    """A MISO PID candidate on a patient set: its keyword arguments; of the noise-free case the mean IAE (BIS
    min), the worst nadir (BIS), the worst TT (min: first BIS < target + 5, Ionescu 2008, as `case_metrics`;
    inf if never), the worst time to BIS < 60 (min) and the worst error from the target over the last minute
    (BIS); of the noisy case with the +10 BIS step (NaN if not run) the mean IAE of the measured BIS and the
    lowest observed BIS (drug effect + step, without the noise) after its induction (minute 5 on)."""

    params: Mapping[str, Any]
    mean_iae_bis_min: float
    worst_nadir_bis: float
    worst_tt_min: float
    worst_time_to_60_min: float
    worst_final_error_bis: float
    noisy_mean_iae_bis_min: float = float("nan")
    noisy_worst_nadir_bis: float = float("nan")

    @property
    def objective(self) -> float:
        """Both mean IAEs + 100 per BIS of nadir below 45, per minute of TT beyond 4 min and per BIS of final
        error beyond 1, all of the noise-free case (controller/pid.py's objective, on this case), + 100 per BIS
        of the noisy case's nadir after induction below 40 (the step's end drops the BIS by 10 at once, to 40
        from a settled 50: a loop that sinks further was overdosing under the noise)."""
        noisy = 0.0 if np.isnan(self.noisy_mean_iae_bis_min) else self.noisy_mean_iae_bis_min
        deep = 0.0 if np.isnan(self.noisy_worst_nadir_bis) else max(0.0, 40.0 - self.noisy_worst_nadir_bis)
        return (self.mean_iae_bis_min + noisy + 100.0 * deep + 100.0 * max(0.0, 45.0 - self.worst_nadir_bis)
                + 100.0 * max(0.0, self.worst_tt_min - 4.0) + 100.0 * max(0.0, self.worst_final_error_bis - 1.0))


def _mean_iae(result: TwoDrugResult, bis: np.ndarray) -> float:
    case = result.case
    return float(np.mean([case_metrics(result.t_s, bis[:, i], True, case.target_bis, result.propofol_mg_per_s[:, i],
                                       case.dt_s).iae_bis_min for i in range(bis.shape[1])]))


def score(result: TwoDrugResult, noisy: TwoDrugResult | None = None) -> MisoScore:
    """Scores of a noise-free case's BIS against its target, and the IAE of the measured BIS of a noisy one."""
    case, bis, t = result.case, result.bis_observed, result.t_s
    below = bis < 60.0
    tt = np.where(below.any(axis=0), t[below.argmax(axis=0)] / 60.0, np.inf)
    last = t >= t[-1] - 60.0 + case.dt_s / 2
    tt_min = np.array([m.tt_min for m in result.metrics()])
    return MisoScore(dict(case.controller_params), _mean_iae(result, bis), float(bis.min()),
                     float(np.where(np.isnan(tt_min), np.inf, tt_min).max()), float(tt.max()),
                     float(np.abs(bis[last] - case.target_bis).max()),
                     float("nan") if noisy is None else _mean_iae(noisy, noisy.bis_measured),
                     float("nan") if noisy is None else float(noisy.bis_observed[noisy.t_s >= 300.0].min()))


def tune_miso_pid(patient_ids: Sequence[int] = tuple(range(1, 14)), duration_s: float = 1800.0,
                  kp: Sequence[float] = (0.01, 0.02, 0.03, 0.045, 0.07), ti_s: Sequence[float] = (120.0, 240.0, 480.0),
                  td_s: Sequence[float] = (0.0, 10.0, 30.0), ref_tau_s: Sequence[float] = (0.0, 30.0, 60.0, 90.0),
                  ratio_ug_per_mg: float = 2.0, noise_seed: int | None = 1) -> list[MisoScore]:
    """Grid search of the MISO PID's gains, best first by `MisoScore.objective`: per candidate one batched
    noise-free case of these patients and (unless `noise_seed` is None) one with BIS noise (std 3) and the +10
    BIS step disturbance (minutes 10-20), as controller/pid.py's gains were searched."""
    scores = []
    for k, i, d, r in product(kp, ti_s, td_s, ref_tau_s):
        params = MappingProxyType({"kp_mg_per_s_per_bis": k, "ti_s": i, "td_s": d, "ref_tau_s": r,
                                   "ratio_ug_per_mg": ratio_ug_per_mg})
        nominal = run_twodrug_case(TwoDrugCase(tuple(patient_ids), duration_s, controller_params=params))
        noisy = None if noise_seed is None else run_twodrug_case(TwoDrugCase(
            tuple(patient_ids), duration_s, noise_seed=noise_seed, disturbance="step", controller_params=params))
        scores.append(score(nominal, noisy))
    return sorted(scores, key=lambda s: s.objective)
