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

A two-drug (MISO) controller (`controller.miso.MISO_CONTROLLERS`: its configuration names its algorithm, its
propofol and remifentanil pumps, their concentrations and limits) is rebuilt with `controller.miso.make_miso`
from its recorded parameters and re-run on each ControllerState/4's inputs (the BIS sample it names, both
deliveries: checked against the pumps' recorded statuses in lockstep), with each pump in the loop when the
controller commanded it at that sample (the node commands every pump in its loop, and only those). Both
requested rates are compared bit for bit with the state (propofol mg/s, remifentanil mg/s), and each pump's
recorded command with the rate the node makes of them (`controller.miso_node.pump_rates_ml_per_h`). A target
change is the controller's recorded target-change CaseEvent, applied where it happened (stamp order).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np

from controller.base import Controller, ControllerError, ControllerSetup, Observation, create, switch_algorithm
from controller.miso import MISO_CONTROLLERS, MisoController, make_miso
from controller.miso_node import PumpLimits, pump_rates_ml_per_h, takes_remifentanil_delivery
from controller.node import warm_start_detail
from mcps.core import keys
from mcps.core.errors import McpsError
from mcps.core.messages import (
    BisMeasurement,
    CaseEvent,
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
        self.pump_commands: dict[tuple[str, float], PumpCommand] = {}  # (pump id, t_s): a MISO controller's
        for c in rec.typed(PumpCommand):
            if c.msg.controller_id == controller_id and c.msg.action == "rate":
                self.commands.setdefault(c.msg.t_s, c.msg)
                self.pump_commands.setdefault((_topic_id(c.rec.topic)[1], c.msg.t_s), c.msg)
        self.target_changes = [d.msg for d in rec.typed(CaseEvent)
                               if d.msg.kind == "target-change" and d.msg.source == controller_id
                               and _topic_id(d.rec.topic) == ("controller", controller_id)]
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
        if configs and configs[0].msg.detail.get("algorithm") in MISO_CONTROLLERS:
            self._replay_miso(configs, states)
            return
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

    def _replay_miso(self, configs: list[Decoded[DeviceInfo]], states: list[Decoded[ControllerState]]) -> None:
        """A two-drug controller (module docstring): configurations, target changes and states in the
        controller's own order (its stamps)."""
        events: list[tuple[int, int, DeviceInfo | CaseEvent | ControllerState]] = sorted(
            [(d.msg.stamp_us, 0, d.msg) for d in configs] + [(m.stamp_us, 1, m) for m in self.target_changes]
            + [(d.msg.stamp_us, 2, d.msg) for d in states], key=lambda e: (e[0], e[1]))
        miso: _Miso | None = None
        for _, _, m in events:
            if isinstance(m, DeviceInfo):
                try:
                    miso = _miso_configure(miso, m.detail)
                except (ControllerError, KeyError, TypeError, ValueError) as e:
                    raise _Divergence("the recorded two-drug controller configuration cannot be rebuilt: "
                                      f"{_why(e)}") from None
                self.lockstep = m.clock == "sim"
            elif miso is None:
                raise _Divergence("controller state recorded before its configuration")
            elif isinstance(m, CaseEvent):
                try:
                    miso.ctrl.set_target_bis(m.value)
                except ControllerError as e:
                    raise _Divergence(f"t={m.t_s:.1f} s: the recorded target change is refused: {e}") from None
            else:
                self._miso_sample(miso, m)

    def _miso_sample(self, miso: _Miso, d: ControllerState) -> None:
        where = f"t={d.t_s:.1f} s (step {d.step})"
        b = self.bis.get((miso.monitor, d.input_bis_seq))
        if b is None or b.bis != d.input_bis or (d.input_bis_valid and not b.valid):
            raise _Divergence(f"{where}: the BIS the controller acted on ({d.input_bis!r}) is not the recorded sample "
                              f"{d.input_bis_seq} ({'missing' if b is None else repr(b.bis)})")
        remi_in = none_if_unset(d.input_remifentanil_delivered_mg_per_s)
        requested_remi = none_if_unset(d.requested_remifentanil_rate_mg_per_s)
        if remi_in is None or requested_remi is None:
            raise _Divergence(f"{where}: the state of a two-drug controller lacks its remifentanil request or delivery")
        if d.step > 0 and self.lockstep:
            for drug, pump, used in (("propofol", miso.pumps[0], d.input_delivered_mg_per_s),
                                     ("remifentanil", miso.pumps[1], remi_in)):
                st = self.status.get((pump, d.step - 1))
                if st is not None and st.delivered_mg_per_s != used:
                    raise _Divergence(f"{where}: {drug} delivery used {used!r} mg/s differs from pump {pump}'s report "
                                      f"{st.delivered_mg_per_s!r} mg/s")
        cmds = [self.pump_commands.get((pump, d.t_s)) for pump in miso.pumps]
        extra = ({"remifentanil_delivered_ug_per_s": np.array([remi_in * 1000.0])}
                 if takes_remifentanil_delivery(miso.ctrl) else {})  # (as the node gives it: miso-mpc's model)
        cmd = miso.ctrl.step(Observation(d.t_s, np.array([d.input_bis]), np.array([d.input_bis_valid]),
                                         np.array([d.input_delivered_mg_per_s])),
                             propofol_pump=cmds[0] is not None, remifentanil_pump=cmds[1] is not None, **extra)
        up, ur = float(cmd.propofol_mg_per_s[0]), float(cmd.remifentanil_ug_per_s[0])
        if up != d.requested_rate_mg_per_s or ur / 1000.0 != requested_remi:
            raise _Divergence(f"{where}: recorded requests propofol {d.requested_rate_mg_per_s!r} mg/s, remifentanil "
                              f"{requested_remi!r} mg/s; re-computed {up!r} mg/s, {ur / 1000.0!r} mg/s")
        if none_if_unset(d.target_bis) not in (None, miso.ctrl.target_bis):
            raise _Divergence(f"{where}: recorded target BIS {d.target_bis!r}, re-computed {miso.ctrl.target_bis!r} "
                              "(a target change without its recorded event)")
        for drug, c, rate in zip(("propofol", "remifentanil"), cmds, pump_rates_ml_per_h(up, ur, *miso.limits)):
            if c is not None and c.rate_ml_per_h != rate:
                raise _Divergence(f"{where}: recorded {drug} command {c.rate_ml_per_h!r} mL/h, re-computed {rate!r} mL/h")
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


@dataclass
class _Miso:
    """A two-drug controller being re-run: the law, its pumps' limits (propofol, remifentanil), their ids and
    the monitor's, as its configuration names them."""

    ctrl: MisoController
    algorithm: str
    params: dict
    limits: tuple[PumpLimits, PumpLimits]
    pumps: tuple[str, str]
    monitor: str


def _miso_configure(miso: _Miso | None, detail: dict[str, str]) -> _Miso:
    """The two-drug controller after one recorded configuration: built from its parameters, or the same one
    (its pumps and monitor as now named) when only its target differs (a target change, applied from its
    event)."""
    try:
        params = json.loads(detail["parameters"])
    except RecursionError:
        raise ValueError("nested too deeply") from None
    if not isinstance(params, dict):
        raise ValueError(f"parameters are not an object: {params!r:.80}")
    limits = (PumpLimits(float(detail["propofol_concentration_mg_per_ml"]), float(detail["propofol_max_rate_ml_per_h"])),
              PumpLimits(float(detail["remifentanil_concentration_mg_per_ml"]),
                         float(detail["remifentanil_max_rate_ml_per_h"])))
    pumps, name = (detail["pump"], detail["remifentanil_pump"]), detail["algorithm"]
    if miso is None:
        miso = _Miso(make_miso(name, 1, float(detail["dt_s"]), **params), name, params, limits, pumps,
                     detail.get("monitor", ""))
        if json.loads(json.dumps(miso.ctrl.parameters(), sort_keys=True)) != params:  # (as the node writes them)
            raise ControllerError(f"{name} rebuilt with parameters {miso.ctrl.parameters()!r}, recorded {params!r}")
        return miso
    drop = {"target_bis"}  # (a target change: its event sets it)
    if name != miso.algorithm or \
            {k: v for k, v in params.items() if k not in drop} != {k: v for k, v in miso.params.items() if k not in drop}:
        raise ControllerError(f"the two-drug controller was reconfigured mid-case ({miso.algorithm} -> {name}, "
                              f"parameters {miso.params!r} -> {params!r}), which no operator command does")
    miso.limits, miso.pumps, miso.monitor = limits, pumps, detail.get("monitor", miso.monitor)  # (a pump replaced)
    return miso


def _why(e: Exception) -> str:
    return f"missing {e}" if isinstance(e, KeyError) else str(e)
