"""`mcps audit`: re-run the recorded controller on the recorded inputs and compare, sample by sample.

The controller's algorithm, parameters and setup come from its recorded configuration (DeviceInfo on
its config key). Each ControllerState names the BIS sample it acted on and the delivered infusion it
used; the audit checks those inputs against the recorded BIS and pump reports, re-computes the
command, and compares it bit for bit with the recorded PumpCommand. Verified, or the first divergence.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from controller.base import ControllerSetup, Observation, create
from controller.node import switch_algorithm
from mcps.core import keys
from mcps.core.pkpd import PatientTraits, mg_per_s_to_ml_per_h
from recorder.reading import Recording


@dataclass(frozen=True)
class AuditResult:
    verified: bool
    samples: int
    first_divergence: str = ""


def _setup(detail: dict) -> tuple[ControllerSetup, dict, float]:
    traits = PatientTraits(**json.loads(detail["patient"]))
    setup = ControllerSetup((traits,), float(detail["dt_s"]), float(detail["max_rate_mg_per_s"]))
    return setup, json.loads(detail["parameters"]), float(detail["concentration_mg_per_ml"])


def audit(rec: Recording, controller_id: str | None = None) -> AuditResult:
    configs = [m for m in rec.of_type("DeviceInfo") if keys.parse(m.topic)[1] == "controller"]
    if controller_id is None:
        if not configs:
            return AuditResult(False, 0, "no controller configuration in the recording")
        controller_id = keys.parse(configs[0].topic)[2]
    configs = [m for m in configs if keys.parse(m.topic)[2] == controller_id]
    states = [m for m in rec.of_type("ControllerState") if keys.parse(m.topic)[2] == controller_id]
    commands = [json.loads(m.data) for m in rec.of_type("PumpCommand")]
    commands = [c for c in commands if c["controller_id"] == controller_id and c["action"] == "rate"]
    bis = {}
    for m in rec.of_type("BisMeasurement"):
        d = json.loads(m.data)
        bis[(d["source"], d["seq"])] = d
    status = {}
    for m in rec.of_type("PumpStatus"):
        d = json.loads(m.data)
        status.setdefault((d["source"], d["step"]), d)
    if not configs or not states:
        return AuditResult(False, 0, f"no configuration or state recorded for controller {controller_id}")
    by_time: dict[float, dict] = {}
    for c in commands:
        by_time.setdefault(c["t_s"], c)
    events = sorted([(m.publish_time, 0, json.loads(m.data)) for m in configs] +
                    [(m.publish_time, 1, json.loads(m.data)) for m in states], key=lambda e: (e[0], e[1]))
    ctrl, conc, algorithm, target = None, 10.0, None, None
    n = 0
    for _, kind, d in events:
        if kind == 0:
            detail = d["detail"]
            setup, params, conc = _setup(detail)
            if ctrl is None:
                ctrl = create(detail["algorithm"], setup, **{k: v for k, v in params.items() if k != "algorithm"
                                                             and k in _accepted(detail["algorithm"])})
            elif detail["algorithm"] != algorithm:
                ctrl = switch_algorithm(ctrl, detail["algorithm"], setup)
            elif "target_bis" in params and params["target_bis"] != target:
                ctrl.set_target_bis(params["target_bis"])
            algorithm, target = detail["algorithm"], params.get("target_bis")
            pump_id, mon_id = detail.get("pump", ""), detail.get("monitor", "")
            continue
        if ctrl is None:
            return AuditResult(False, n, "controller state recorded before its configuration")
        b = bis.get((mon_id, d["input_bis_seq"]))
        where = f"t={d['t_s']:.1f} s (step {d['step']})"
        if b is None or b["bis"] != d["input_bis"] or b["valid"] != d["input_bis_valid"]:
            return AuditResult(False, n, f"{where}: the BIS the controller acted on ({d['input_bis']!r}) is not the "
                                         f"recorded sample {d['input_bis_seq']} ({b['bis'] if b else 'missing'!r})")
        if d["step"] > 0:
            st = status.get((pump_id, d["step"] - 1))
            if st is not None and st["delivered_mg_per_s"] != d["input_delivered_mg_per_s"]:
                return AuditResult(False, n, f"{where}: delivered infusion used {d['input_delivered_mg_per_s']!r} mg/s "
                                             f"differs from the pump's report {st['delivered_mg_per_s']!r} mg/s")
        cmd = ctrl.step(Observation(d["t_s"], np.array([d["input_bis"]]), np.array([d["input_bis_valid"]]),
                                    np.array([d["input_delivered_mg_per_s"]])))
        if d["mode"] == "paused":
            n += 1
            continue
        expected = float(mg_per_s_to_ml_per_h(float(cmd.rate_mg_per_s[0]), conc))
        rc = by_time.get(d["t_s"])
        if rc is None:
            return AuditResult(False, n, f"{where}: no recorded pump command")
        if rc["rate_ml_per_h"] != expected:
            return AuditResult(False, n, f"{where}: recorded command {rc['rate_ml_per_h']!r} mL/h, "
                                         f"re-computed {expected!r} mL/h")
        n += 1
    return AuditResult(True, n)


def _accepted(algorithm: str) -> set[str]:
    import inspect

    from controller.base import _REGISTRY, available
    available()
    return set(inspect.signature(_REGISTRY[algorithm].__init__).parameters) - {"self", "setup"}
