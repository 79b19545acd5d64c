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

from controller.base import Controller, ControllerError, ControllerSetup, Observation, create, switch_algorithm
from mcps.core import keys
from mcps.core.messages import Modes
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
    bis: dict[tuple[str, int], dict] = {}
    for m in rec.of_type("BisMeasurement"):
        d = json.loads(m.data)
        bis[(d["source"], d["seq"])] = d
    status: dict[tuple[str, int], dict] = {}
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
    ctrl: Controller | None = None
    conc, algorithm, pump_id, mon_id = 10.0, "", "", ""
    n = 0
    for _, kind, d in events:
        if kind == 0:
            detail = d["detail"]
            try:
                setup, params, conc = _setup(detail)
                ctrl = _configure(ctrl, algorithm, detail["algorithm"], setup, params)
            except (ControllerError, KeyError, TypeError, ValueError) as e:
                return AuditResult(False, n, f"the recorded controller configuration cannot be rebuilt: {_why(e)}")
            algorithm = detail["algorithm"]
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
        if d["mode"] == Modes.STANDBY:  # it tracked the active controller: go on from the state it published
            if d.get("internal_state") is not None:
                try:
                    ctrl.import_state(ctrl.decode_state(d.get("state_schema", ""), d["internal_state"]))
                except ControllerError as e:
                    return AuditResult(False, n, f"{where}: the standby's recorded state is refused: {e}")
            n += 1
            continue
        if d["mode"] == Modes.PAUSED:  # the pump got the rate held at the pause, not this sample's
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


# operator changes of a running algorithm that its recorded parameters show, and how to repeat them
_SETTERS = {"target_bis": "set_target_bis", "target_ce_ug_per_ml": "set_target_ce"}


def _configure(ctrl: Controller | None, algorithm: str, name: str, setup: ControllerSetup,
               params: dict) -> Controller:
    """The controller after one recorded configuration: built from its parameters, switched (as the
    controller process switches), or with an operator's target change applied; its parameters must then be
    the recorded ones."""
    if ctrl is None:
        ctrl = create(name, setup, **params)
    elif name != algorithm:
        ctrl = switch_algorithm(ctrl, name, setup)
    else:
        now = ctrl.parameters()
        for k in sorted(set(params) | set(now)):
            if params.get(k) != now.get(k):
                if k not in _SETTERS:
                    raise ControllerError(f"parameter {k} changed mid-case ({now.get(k)!r} -> {params.get(k)!r}), "
                                          "which no operator command does")
                getattr(ctrl, _SETTERS[k])(params[k])
    if ctrl.parameters() != params:
        raise ControllerError(f"{name} rebuilt with parameters {ctrl.parameters()!r}, recorded {params!r}")
    return ctrl


def _why(e: Exception) -> str:
    return f"missing {e}" if isinstance(e, KeyError) else str(e)
