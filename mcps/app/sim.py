"""In-process closed loop: patients, monitors, pumps and a controller stepped together.

The same cores run in the device processes; with one patient, the same seed and the same
controller the networked lockstep case reproduces this runner bit for bit.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from controller.base import AVERAGE_E0_BIS, AVERAGE_PD, ControllerSetup, Observation, create
from devices.monitor.model import BandLimitedNoise, disturbance_by_name, measured_bis, noise_rng
from devices.patient.model import DEFAULT_PATIENT_ID, PatientBatch, PatientTraits, patient_by_id
from devices.patient.node import DEFAULT_DURATION_S
from devices.pump.model import DrugLibraryEntry, PumpCore, mg_per_s_to_ml_per_h
from mcps.core.errors import McpsError
from mcps.core.metrics import CaseMetrics, case_metrics
from mcps.core.pkpd import DEFAULT_CONCENTRATION_MG_PER_ML, DEFAULT_MAX_RATE_ML_PER_H

# The BIS a simulated case's metrics are computed on, and how a table or CSV names it.
NOISE_FREE = "noise-free"  # bis_observed: drug effect + stimulation, clamped, no measurement noise
MEASURED = "measured"      # bis_measured: what the monitor displays (noise included), as `mcps up` records it
BIS_BASES = {NOISE_FREE: "noise-free BIS (drug effect + stimulation)",
             MEASURED: "measured BIS"}


class SimError(McpsError, ValueError):
    """An in-process case that cannot be run or read as asked."""

    def __init__(self, why: str) -> None:
        super().__init__(f"in-process case: {why}")


@dataclass(frozen=True)
class CaseConfig:
    """One simulated case (or a batch of cases sharing a controller and a schedule)."""

    patient_ids: tuple[int, ...] = (DEFAULT_PATIENT_ID,)
    controller: str = "model-based"
    controller_params: dict = field(default_factory=dict)
    duration_s: float = DEFAULT_DURATION_S
    dt_s: float = 1.0
    noise_seed: int | None = None
    noise_std_bis: float = 3.0
    disturbance: str = "none"
    max_rate_ml_per_h: float = DEFAULT_MAX_RATE_ML_PER_H
    concentration_mg_per_ml: float = DEFAULT_CONCENTRATION_MG_PER_ML
    syringe_ml: float = 500.0

    def drug(self) -> DrugLibraryEntry:
        return DrugLibraryEntry(concentration_mg_per_ml=self.concentration_mg_per_ml,
                                max_rate_ml_per_h=self.max_rate_ml_per_h)


@dataclass
class CaseResult:
    """Time series (rows = samples, columns = patients) of a simulated case."""

    config: CaseConfig
    patients: tuple[PatientTraits, ...]
    t_s: np.ndarray
    bis_true: np.ndarray
    bis_measured: np.ndarray
    bis_observed: np.ndarray  # true BIS + disturbance, clamped, without measurement noise
    rate_mg_per_s: np.ndarray
    cp_ug_per_ml: np.ndarray
    ce_ug_per_ml: np.ndarray
    target_ce_ug_per_ml: np.ndarray
    model_ce_ug_per_ml: np.ndarray
    innovation_ug_per_ml: np.ndarray

    def bis(self, basis: str = NOISE_FREE) -> np.ndarray:
        """The BIS series a basis names: "noise-free" (`bis_observed`) or "measured" (`bis_measured`)."""
        try:
            return {NOISE_FREE: self.bis_observed, MEASURED: self.bis_measured}[basis]
        except KeyError:
            raise SimError(f"unknown BIS basis {basis!r}; choose one of {list(BIS_BASES)}") from None

    def metrics(self, target_bis: float = 50.0, basis: str = NOISE_FREE) -> list[CaseMetrics]:
        """Per-patient metrics on the BIS of `basis` (every sample valid: the in-process monitor has no faults),
        against a constant target."""
        bis = self.bis(basis)
        return [case_metrics(self.t_s, bis[:, i], True, target_bis, self.rate_mg_per_s[:, i], self.config.dt_s)
                for i in range(len(self.patients))]


def _noise(config: CaseConfig, traits: tuple[PatientTraits, ...], steps: int) -> np.ndarray:
    """Measurement noise (N, steps): patient i uses stream = its Table 1 id (else its index)."""
    n = len(traits)
    if config.noise_seed is None:
        return np.zeros((n, steps))
    streams = [int(tr.id) if tr.id.isdigit() else i for i, tr in enumerate(traits)]
    return np.stack([BandLimitedNoise(noise_rng(config.noise_seed, s), config.dt_s, config.noise_std_bis).take(steps)
                     for s in streams])


def told_to_controller(traits: tuple[PatientTraits, ...]) -> tuple[PatientTraits, ...]:
    """What a controller is told of patients whose truth is not their Table 1 model: the demographics, with the
    population's average PD (as the networked controller builds its patient from the record,
    `controller.discovery.traits_from_record`), never the truth model's own PD."""
    return tuple(replace(t, ce50_ug_per_ml=AVERAGE_PD["ce50_ug_per_ml"], gamma=AVERAGE_PD["gamma"],
                         emax_bis=AVERAGE_PD["emax_bis"], e0_bis=AVERAGE_E0_BIS) for t in traits)


def run_case(config: CaseConfig, patients: PatientBatch | None = None, progress=None) -> CaseResult:
    """Simulate the case; `patients` overrides the Table 1 ids with a batch that carries each patient's truth
    model (e.g. a drawn population, or `mcps.app.trial`'s patients under Eleveld or Schnider + Bouillon; the
    controller is then told only their demographics, `told_to_controller`).

    Per sample k: true BIS of state k -> monitor (+ disturbance(t_k) + noise_k, clamped) ->
    controller.step -> pump.set_rate(mL/h) -> pump.step(dt) -> delivered mg/s -> patient.step.
    Every core call is element-wise over patients, so column i is what a one-patient run of the
    same patient, seed and controller computes, bit for bit. `progress(k, steps)` is called every
    `max(1, steps // 100)` samples and at the end.
    """
    batch = patients or PatientBatch(tuple(patient_by_id(i) for i in config.patient_ids), config.dt_s)
    if abs(batch.dt_s - config.dt_s) > 0:
        raise SimError(f"patient batch dt {batch.dt_s} s differs from the case's {config.dt_s} s")
    n, dt = batch.n, config.dt_s
    steps = int(round(config.duration_s / dt))
    if steps < 1:
        raise SimError(f"duration {config.duration_s!r} s is shorter than one sample of {dt} s")
    drug = config.drug()
    conc = drug.concentration_mg_per_ml
    pump = PumpCore(drug, n, config.syringe_ml)
    told = batch.traits if all(tr == "schnider" for tr in (batch.truths or ())) else told_to_controller(batch.traits)
    ctrl = create(config.controller, ControllerSetup(told, dt, drug.max_rate_mg_per_s), **config.controller_params)
    t = np.arange(steps) * dt
    dist = disturbance_by_name(config.disturbance).array(t)
    noise = np.ascontiguousarray(_noise(config, batch.traits, steps).T)  # (steps, N)
    bis_true_s = np.empty((steps, n))
    bis_meas_s = np.empty((steps, n))
    rate_s = np.empty((steps, n))
    cp_s = np.empty((steps, n))
    ce_s = np.empty((steps, n))
    tce_s = np.empty((steps, n))
    mce_s = np.empty((steps, n))
    inn_s = np.empty((steps, n))
    delivered = np.zeros(n)
    valid = np.ones(n, dtype=bool)
    every = max(1, steps // 100)
    t_list = t.tolist()
    dist_list = dist.tolist()
    for k in range(steps):
        x = batch.x
        bis_true = batch.bis()
        y = measured_bis(bis_true, dist_list[k], noise[k])
        cmd = ctrl.step(Observation(t_list[k], y, valid, delivered))
        pump.set_rate(mg_per_s_to_ml_per_h(cmd.rate_mg_per_s, conc))
        delivered = pump.step(dt)
        if dt != 1.0:  # (x / 1.0 is x itself, bit for bit)
            delivered = delivered / dt
        bis_true_s[k] = bis_true
        bis_meas_s[k] = y
        rate_s[k] = delivered
        cp_s[k] = x[:, 0]
        ce_s[k] = x[:, 3]
        tce_s[k] = cmd.target_ce_ug_per_ml
        mce_s[k] = cmd.model_ce_ug_per_ml
        inn_s[k] = cmd.innovation_ug_per_ml
        batch.step(delivered)
        if progress is not None and ((k + 1) % every == 0 or k + 1 == steps):
            progress(k + 1, steps)
    bis_obs_s = measured_bis(bis_true_s, dist[:, None], 0.0)  # element-wise, as per sample
    return CaseResult(config, batch.traits, t, bis_true_s, bis_meas_s, bis_obs_s, rate_s,
                      cp_s, ce_s, tce_s, mce_s, inn_s)
