"""In-process closed loop: patients, monitors, pumps and a controller stepped together.

The same cores run in the device processes; with one patient, the same seed and the same
controller the networked lockstep case reproduces this runner bit for bit.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controller.base import ControllerSetup, Observation, create
from devices.monitor.model import BandLimitedNoise, disturbance_by_name, measured_bis
from devices.patient.model import PatientBatch, PatientTraits, patient_by_id
from devices.pump.model import DrugLibraryEntry, PumpCore, mg_per_s_to_ml_per_h
from mcps.metrics import CaseMetrics, case_metrics


def noise_rng(seed: int, stream: int) -> np.random.Generator:
    """The monitor's noise generator: one independent stream per patient (its Table 1 id)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(stream,)))


@dataclass(frozen=True)
class CaseConfig:
    """One simulated case (or a batch of cases sharing a controller and a schedule)."""

    patient_ids: tuple[int, ...] = (13,)
    controller: str = "model-based"
    controller_params: dict = field(default_factory=dict)
    duration_s: float = 1200.0
    dt_s: float = 1.0
    noise_seed: int | None = None
    noise_std_bis: float = 3.0
    disturbance: str = "none"
    max_rate_ml_per_h: float = 1200.0
    concentration_mg_per_ml: float = 10.0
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

    def metrics(self, target_bis: float = 50.0) -> list[CaseMetrics]:
        return [case_metrics(self.t_s, self.bis_observed[:, i], self.rate_mg_per_s[:, i], self.config.dt_s, target_bis)
                for i in range(len(self.patients))]


def run_case(config: CaseConfig, patients: PatientBatch | None = None, progress=None) -> CaseResult:
    """Simulate the case; `patients` overrides the Table 1 ids (e.g. a drawn population)."""
    batch = patients or PatientBatch(tuple(patient_by_id(i) for i in config.patient_ids), config.dt_s)
    n, dt = batch.n, config.dt_s
    steps = int(round(config.duration_s / dt))
    drug = config.drug()
    pump = PumpCore(drug, n, config.syringe_ml)
    ctrl = create(config.controller, ControllerSetup(batch.traits, dt, drug.max_rate_mg_per_s), **config.controller_params)
    t = np.arange(steps) * dt
    dist = disturbance_by_name(config.disturbance).array(t)
    if config.noise_seed is None:
        noise = np.zeros((n, steps))
    else:
        streams = [int(tr.id) if tr.id.isdigit() else i for i, tr in enumerate(batch.traits)]
        noise = np.stack([BandLimitedNoise(noise_rng(config.noise_seed, s), dt, config.noise_std_bis).take(steps)
                          for s in streams])
    out = {k: np.empty((steps, n)) for k in ("bis_true", "bis_measured", "bis_observed", "rate", "cp", "ce", "tce", "mce", "inn")}
    delivered = np.zeros(n)
    valid = np.ones(n, dtype=bool)
    for k in range(steps):
        bis_true = batch.bis()
        y = measured_bis(bis_true, dist[k], noise[:, k])
        cmd = ctrl.step(Observation(float(t[k]), y, valid, delivered))
        pump.set_rate(mg_per_s_to_ml_per_h(cmd.rate_mg_per_s, drug.concentration_mg_per_ml))
        delivered = pump.step(dt) / dt
        out["bis_true"][k], out["bis_measured"][k] = bis_true, y
        out["bis_observed"][k] = measured_bis(bis_true, dist[k], 0.0)
        out["rate"][k], out["cp"][k], out["ce"][k] = delivered, batch.x[:, 0], batch.x[:, 3]
        out["tce"][k], out["mce"][k], out["inn"][k] = cmd.target_ce_ug_per_ml, cmd.model_ce_ug_per_ml, cmd.innovation_ug_per_ml
        batch.step(delivered)
        if progress is not None:
            progress(k + 1, steps)
    return CaseResult(config, batch.traits, t, out["bis_true"], out["bis_measured"], out["bis_observed"], out["rate"],
                      out["cp"], out["ce"], out["tce"], out["mce"], out["inn"])
