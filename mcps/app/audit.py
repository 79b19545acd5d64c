"""`mcps audit`: re-run the recorded controller on the recorded inputs and compare, sample by sample.

The controller's algorithm, parameters and setup come from its recorded configuration (DeviceInfo on
its config key), and so does the warm start it joined the case with (its `warm_start` detail: the
steps of pump history, E0 and a digest of the rates, which are the pump's recorded statuses, or zeros
at a fresh start). Each ControllerState names the BIS sample it acted on and the delivered infusion it
used; the audit checks those inputs against the recorded BIS and pump reports, re-computes the
command, and compares it bit for bit with the recorded PumpCommand.

Every message is read through the project's one typed decoder (`Recording.typed`). The result says how
much was verified: samples re-computed of the controller states recorded, and their case-time span. It
is "verified" only when the file is whole and every recorded state of the controller was re-computed;
a partial file, a state that does not decode, or the first divergence make it "not verified".
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np

from controller.base import Controller, ControllerError, ControllerSetup, Observation, create, switch_algorithm
from controller.node import warm_start_detail
from mcps.core import keys
from mcps.core.errors import McpsError
from mcps.core.messages import (
    BisMeasurement,
    ControllerState,
    DeviceInfo,
    Modes,
    PumpCommand,
    PumpStatus,
    none_if_unset,
)
from mcps.core.pkpd import PatientTraits, mg_per_s_to_ml_per_h
from recorder.reading import RECOVERED, Decoded, Recording


@dataclass(frozen=True)
class AuditResult:
    verified: bool
    samples: int                 # controller samples re-computed and found equal
    first_divergence: str = ""   # why it is not verified ("" when it is)
    states: int = 0              # ControllerState records of the audited controller in the file (valid or not)
    first_t_s: float | None = None  # case time of the first and last sample re-computed
    last_t_s: float | None = None

    def describe(self) -> str:
        """One line: what was verified, of how much, over which span; or why not."""
        span = (f", case time {self.first_t_s:.1f}-{self.last_t_s:.1f} s"
                if self.first_t_s is not None and self.last_t_s is not None else "")
        if self.verified:
            return (f"verified: {self.samples} of {self.states} recorded controller states re-computed bit for bit"
                    f"{span}")
        return f"NOT verified ({self.samples} of {self.states} recorded controller states agree{span}): " \
               f"{self.first_divergence}"


class _Divergence(McpsError):
    """The audit stops here: the recording does not show what the controller did, or disagrees with it."""


def _topic_id(topic: str) -> tuple[str, str]:
    """(kind, id) of a recorded key; ("", "") for a key that does not parse."""
    try:
        _, kind, dev, _ = keys.parse(topic)
    except keys.InvalidKey:
        return "", ""
    return kind, dev


def _setup(detail: dict[str, str]) -> tuple[ControllerSetup, dict, float]:
    try:
        traits = PatientTraits(**json.loads(detail["patient"]))
        params = json.loads(detail["parameters"])
    except RecursionError:
        raise ValueError("nested too deeply") from None
    if not isinstance(params, dict):
        raise ValueError(f"parameters are not an object: {params!r:.80}")
    setup = ControllerSetup((traits,), float(detail["dt_s"]), float(detail["max_rate_mg_per_s"]))
    return setup, params, float(detail["concentration_mg_per_ml"])


def audit(rec: Recording, controller_id: str | None = None) -> AuditResult:
    """Re-run the controller (the first configured one, or `controller_id`) on what the recording holds."""
    res = _audit(rec, controller_id)
    recovered = rec.meta(RECOVERED)
    problem = rec.problem or (f"recovered from {recovered.get('source', '?')}: {recovered.get('problem', '?')}"
                              if recovered else "")
    if not problem or "partial" in res.first_divergence:
        return res
    return dataclasses.replace(res, verified=False, first_divergence=f"the recording is partial ({problem}); "
                                                                     f"{res.first_divergence or 'the case may go on beyond it'}")


def _audit(rec: Recording, controller_id: str | None) -> AuditResult:
    configs = [d for d in rec.typed(DeviceInfo) if _topic_id(d.rec.topic)[0] == "controller"]
    if controller_id is None:
        if not configs:
            return AuditResult(False, 0, "no controller configuration in the recording")
        controller_id = _topic_id(configs[0].rec.topic)[1]
    configs = [d for d in configs if _topic_id(d.rec.topic)[1] == controller_id]
    recorded_states = sum(1 for m in rec.of_type("ControllerState") if _topic_id(m.topic) == ("controller", controller_id))
    states = [d for d in rec.typed(ControllerState) if _topic_id(d.rec.topic) == ("controller", controller_id)]
    run = _Run(rec, controller_id)
    try:
        if not configs or not states:
            raise _Divergence(f"no configuration or state recorded for controller {controller_id}")
        run.replay(configs, states)
        if run.n == 0:
            raise _Divergence("no controller sample to re-compute")
        if len(states) != recorded_states:
            raise _Divergence(f"{recorded_states - len(states)} of the controller's {recorded_states} recorded states "
                              "do not decode (damaged or altered)")
        if not rec.complete:
            raise _Divergence(f"the recording is partial ({rec.problem}): the case may go on beyond it")
    except _Divergence as e:
        return run.result(False, str(e), recorded_states)
    return run.result(True, "", recorded_states)


class _Run:
    """One audit: the recorded inputs by their identity, and the controller re-run on them."""

    def __init__(self, rec: Recording, controller_id: str) -> None:
        self.commands: dict[float, PumpCommand] = {}
        for c in rec.typed(PumpCommand):
            if c.msg.controller_id == controller_id and c.msg.action == "rate":
                self.commands.setdefault(c.msg.t_s, c.msg)
        self.bis: dict[tuple[str, int], BisMeasurement] = {(d.msg.source, d.msg.seq): d.msg
                                                            for d in rec.typed(BisMeasurement)}
        self.statuses = [d.msg for d in rec.typed(PumpStatus)]
        self.status: dict[tuple[str, int], PumpStatus] = {}
        for s in self.statuses:
            self.status.setdefault((s.source, s.step), s)
        self.lockstep = False  # the controller's configuration says: statuses are then numbered by its steps
        self.n = 0
        self.first_t: float | None = None
        self.last_t: float | None = None

    def result(self, verified: bool, why: str, states: int) -> AuditResult:
        return AuditResult(verified and self.n > 0, self.n, why, states, self.first_t, self.last_t)

    def replay(self, configs: list[Decoded[DeviceInfo]], states: list[Decoded[ControllerState]]) -> None:
        events: list[tuple[int, int, DeviceInfo | ControllerState]] = sorted(
            # in the controller's own order: its stamps (a lockstep file's publish times are case time, and a
            # configuration carries no case time of its own)
            [(d.msg.stamp_us, 0, d.msg) for d in configs] + [(d.msg.stamp_us, 1, d.msg) for d in states],
            key=lambda e: (e[0], e[1]))
        ctrl: Controller | None = None
        conc, algorithm, warm, pump_id, mon_id = 10.0, "", "", "", ""
        for _, _, m in events:
            if isinstance(m, DeviceInfo):
                detail = m.detail
                try:
                    setup, params, conc = _setup(detail)
                    w = detail.get("warm_start", "")
                    if w != warm:  # a controller (re)started into a case under way: built afresh, warm-started
                        ctrl = None
                    ctrl = _configure(ctrl, algorithm, detail["algorithm"], setup, params)
                    if w != warm:
                        self._warm_start(ctrl, w, detail.get("pump", ""))
                except (ControllerError, KeyError, TypeError, ValueError) as e:
                    raise _Divergence("the recorded controller configuration cannot be rebuilt: "
                                      f"{_why(e)}") from None
                algorithm, warm = detail["algorithm"], w
                self.lockstep = m.clock == "sim"
                pump_id, mon_id = detail.get("pump", ""), detail.get("monitor", "")
                continue
            if ctrl is None:
                raise _Divergence("controller state recorded before its configuration")
            self._sample(ctrl, m, conc, pump_id, mon_id)

    def _warm_start(self, ctrl: Controller, record: str, pump_id: str) -> None:
        """Repeat the recorded warm start: the history is zeros (a fresh start) or the pump's recorded
        statuses, whichever matches the recorded digest."""
        if not record:
            return
        try:
            w = json.loads(record)
            steps, e0, digest = int(w["steps"]), w["e0_bis"], str(w["sha256"])
            e0 = None if e0 is None else float(e0)
        except (RecursionError, KeyError, TypeError, ValueError) as e:
            raise ValueError(f"warm start record {record[:80]!r}: {_why(e)}") from None
        if not 0 <= steps <= len(self.statuses) + 10_000_000:
            raise ValueError(f"warm start of {steps} steps")
        mine = [s.delivered_mg_per_s for s in self.statuses if s.source == pump_id]
        for rates in (np.zeros(steps), np.array(mine[:steps], dtype=np.float64)):
            if len(rates) == steps and json.loads(warm_start_detail(rates, e0))["sha256"] == digest:
                ctrl.warm_start(rates, e0)
                return
        raise ValueError(f"the {steps} steps of pump history the controller warm-started from are not in the "
                         "recording (neither zeros nor the pump's recorded statuses match their digest)")

    def _sample(self, ctrl: Controller, d: ControllerState, conc: float, pump_id: str, mon_id: str) -> None:
        b = self.bis.get((mon_id, d.input_bis_seq))
        where = f"t={d.t_s:.1f} s (step {d.step})"
        # the controller may set a valid sample aside (implausible, or repeated on the pump's clock when BIS
        # stops coming: step -1), never use an invalid one
        if b is None or b.bis != d.input_bis or (d.input_bis_valid and not b.valid):
            raise _Divergence(f"{where}: the BIS the controller acted on ({d.input_bis!r}, "
                              f"{'valid' if d.input_bis_valid else 'invalid'}) is not the recorded sample "
                              f"{d.input_bis_seq} ({'missing' if b is None else repr(b.bis)}"
                              f"{'' if b is None else ', valid' if b.valid else ', invalid'})")
        if d.step > 0 and self.lockstep:  # (on the wall clock the pump numbers its own delivery periods)
            st = self.status.get((pump_id, d.step - 1))
            if st is not None and st.delivered_mg_per_s != d.input_delivered_mg_per_s:
                raise _Divergence(f"{where}: delivered infusion used {d.input_delivered_mg_per_s!r} mg/s differs "
                                  f"from the pump's report {st.delivered_mg_per_s!r} mg/s")
        cmd = ctrl.step(Observation(d.t_s, np.array([d.input_bis]), np.array([d.input_bis_valid]),
                                    np.array([d.input_delivered_mg_per_s])))
        if d.mode == Modes.STANDBY:  # it tracked the active controller: go on from the state it published
            if (internal := none_if_unset(d.internal_state)) is not None:
                try:
                    ctrl.import_state(ctrl.decode_state(d.state_schema, internal))
                except ControllerError as e:
                    raise _Divergence(f"{where}: the standby's recorded state is refused: {e}") from None
            self._count(d)
            return
        if d.mode == Modes.PAUSED:  # the pump got the rate held at the pause, not this sample's
            self._count(d)
            return
        expected = float(mg_per_s_to_ml_per_h(float(cmd.rate_mg_per_s[0]), conc))
        rc = self.commands.get(d.t_s)
        if rc is None:
            raise _Divergence(f"{where}: no recorded pump command")
        if rc.rate_ml_per_h != expected:
            raise _Divergence(f"{where}: recorded command {rc.rate_ml_per_h!r} mL/h, re-computed {expected!r} mL/h")
        self._count(d)

    def _count(self, d: ControllerState) -> None:
        self.n += 1
        if self.first_t is None:
            self.first_t = d.t_s
        self.last_t = d.t_s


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
