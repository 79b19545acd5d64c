"""Plug-and-play controller process: the pure parts wired to Zenoh.

Finds the patient record, BIS monitor and pump of its room by their liveliness tokens and DeviceInfo
(the ids configured with `--patient/--monitor/--pump`, else the room's only patient and the one
monitor that announces it; `controller.discovery`), checks they are compatible and only then closes
the loop. Each BIS sample is judged before it is acted on (`controller.inputs`: time, rate,
plausibility); a sample from another monitor is ignored and counted.
Its internal model is driven by the pump's reported delivery, never by what it asked for. In lockstep
the BIS sample of a step and the delivery of the step before are paired (`controller.pairing`); the
mode machine (`controller.modes`) says which mode each state carries and which alarms to send; a second
controller stands by while another holds the pump's lease, tracking its published state
(`controller.lease`), and takes over when the active one disappears; operator commands are decided in
`controller.operator` (operator role and clinical ranges; a refusal is published as an alarm). With
`signing_key`, every pump command is signed, and so is every state that carries the internal model (wall
clock; mcps.core.signing). With `trusted_keys_dir` (keyed mode) a standby imports a state only if it
verifies as the lease holder's, and an operator command is obeyed only if it verifies as a configured
operator's; a BIS sample, when the directory holds the bound monitor's key, is acted on only if it verifies
as that monitor's (others are ignored and counted, under a latched `bis-unauthenticated` alarm that a
genuine sample clears after `BIS_AUTH_QUIET_S` without a false one; wall clock only: lockstep is a
simulation on one machine); without it (open mode) identities are only claimed.

The case's clinical events are CaseEvents on its `case-event` key: each change of the mode its states carry
(the first from none), each operator command it accepts (and the target it sets), the model's target Ce
reaching and leaving its cap (`ce_max_ug_per_ml`, also a medium `target-ce-at-cap` alarm); a standby puts only
its mode changes. Events and alarms carry the case time of the latest sample it decided. The end of the case
(the `case-end` CaseEvent of its patient, put before the end-of-case state) ends it: it raises no alarm any
more (the monitor and pump leaving are the case's end, not a fault), still decides a sample that comes (the
end-of-case reading; the pump, stopped, refuses its command), answers its queryables for `END_LINGER_S` (a
runner fetches its history) and exits.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
from msgspec import UNSET, UnsetType

from controller import modes
from controller import operator as ops
from controller.base import (
    Controller,
    ControllerError,
    ControllerSetup,
    Observation,
    available,
    create,
    encode_state,
    switch_algorithm,
)
from controller.discovery import (
    DEFAULT_TRAITS,
    NEEDS,
    Binding,
    Choice,
    Discovery,
    LoopNeeds,
    monitor_baseline,
    monitor_range,
    traits_from_record,
)
from controller.inputs import InputLimits, SampleGate, Verdict
from controller.lease import Lease, state_disagreement
from controller.pairing import Arrival, LockstepPairing
from controller.wiring import END_LINGER_S, ControllerWiring, invalid_sample
from mcps.core import keys
from mcps.core.messages import (
    DEFAULT_TTL_S,
    BisMeasurement,
    CaseEvent,
    ControllerState,
    DeviceInfo,
    Message,
    Mode,
    Modes,
    OperatorCommand,
    PumpAnswer,
    PumpCommand,
    PumpStatus,
    none_if_unset,
    now_us,
    unset_if_none,
)
from mcps.core.net import DEFAULT_DT_S, Node, ZenohOptions
from mcps.core.pkpd import DEFAULT_DRUG, PatientTraits, mg_per_s_to_ml_per_h, ml_per_h_to_mg_per_s
from mcps.core.ratelimit import RateLimitedLog
from mcps.core.signing import SigningKey, Verifier

log = logging.getLogger("mcps.controller")

REFUSAL_REPUBLISH_S = 1.0  # the latched operator-refused alarm is published again at most this often
BIS_AUTH_SUFFIX = ".bis-unauthenticated"  # the alarm id's suffix
BIS_AUTH_QUIET_S = 5.0  # monotonic s without an unauthenticated BIS sample before a genuine one clears the alarm


@dataclass(frozen=True, kw_only=True)
class ControllerNodeConfig:
    """The controller process: algorithm and its parameters, where it runs, what it needs of its devices."""

    algorithm: str = "model-based"
    params: dict[str, Any] = field(default_factory=dict)
    room: str = keys.DEFAULT_ROOM
    dev_id: str = "controller1"
    clock: str = "wall"
    dt_s: float = DEFAULT_DT_S
    drug: str = DEFAULT_DRUG
    ttl_s: float = DEFAULT_TTL_S
    net: ZenohOptions = field(default_factory=ZenohOptions)
    await_recorder: bool = False
    binding: Binding = field(default_factory=Binding)  # configured patient, monitor and pump ids
    limits: ops.ClinicalLimits = field(default_factory=ops.ClinicalLimits)  # operator role, clinical ranges
    signing_key: str = ""  # <dev_id>.key: sign every pump command (the pump verifies it) and model-carrying state
    trusted_keys_dir: str = ""  # <id>.pub of peer controllers and operators: verify their states and commands
    operator_quiet_s: float = modes.OPERATOR_QUIET_S  # the operator-refused alarm clears after this long without one


@dataclass
class Loop:
    """The loop once every device was found: the controller and the pump it commands."""

    ctrl: Controller
    traits: PatientTraits
    concentration_mg_per_ml: float
    max_rate_mg_per_s: float
    max_rate_ml_per_h: float
    warm_start: str = ""  # warm_start_detail of the history the controller joined the case with ("": none)

    def setup(self, dt_s: float) -> ControllerSetup:
        return ControllerSetup((self.traits,), dt_s, self.max_rate_mg_per_s)


def warm_start_detail(delivered_mg_per_s: np.ndarray, e0_bis: float | None) -> str:
    """What a warm start used, for the recording (the controller's `warm_start` detail), so `mcps audit`
    repeats it: the number of steps, E0 and a SHA-256 of the float64 rates (the rates are the pump's
    recorded statuses, or zeros at a fresh start)."""
    import hashlib
    rates = np.ascontiguousarray(delivered_mg_per_s, dtype=np.float64)
    return json.dumps({"steps": len(rates), "e0_bis": e0_bis, "sha256": hashlib.sha256(rates.tobytes()).hexdigest()})


class StartTargetError(ControllerError):
    """A start-up target outside the controller's clinical range: a case it would run where no operator may
    set it (`mcps cmd set-target-bis` is refused there)."""

    def __init__(self, what: str, value: float, low: float, high: float, unit: str, widen: str = "") -> None:
        self.value = value
        super().__init__(f"start-up {what} {value:g}{unit} outside the clinical range {low:g}-{high:g}{unit} in "
                         f"which an operator may set it: choose a target within that range"
                         + (f" or widen it ({widen})" if widen else ""))


def check_start_target(ctrl: Controller, limits: ops.ClinicalLimits, widen_bis: str = "") -> None:
    """The target `ctrl` starts with (given, or its algorithm's default) within the clinical ranges of
    `limits`, as an operator's target must be (StartTargetError if not; `widen_bis`: the options that widen
    the BIS range, for its message)."""
    params = ctrl.parameters()
    bis, ce = params.get("target_bis"), params.get("target_ce_ug_per_ml")
    if isinstance(bis, (int, float)) and not limits.target_bis_min <= bis <= limits.target_bis_max:
        raise StartTargetError("target BIS", float(bis), limits.target_bis_min, limits.target_bis_max, "",
                               widen_bis)
    if isinstance(ce, (int, float)) and not (
            limits.target_ce_min_ug_per_ml <= ce <= limits.target_ce_max_ug_per_ml):
        raise StartTargetError("target Ce", float(ce), limits.target_ce_min_ug_per_ml,
                               limits.target_ce_max_ug_per_ml, " ug/mL")


class ControllerNode(ControllerWiring):
    def __init__(self, cfg: ControllerNodeConfig) -> None:
        self.cfg = cfg
        # validate early: the algorithm and its parameters, and its start-up target within the clinical range
        check_start_target(create(cfg.algorithm, ControllerSetup((DEFAULT_TRAITS,), cfg.dt_s), **cfg.params),
                           cfg.limits, "--target-bis-min/--target-bis-max")
        self.signer = SigningKey.load(cfg.signing_key) if cfg.signing_key else None
        if self.signer is not None and self.signer.controller_id != cfg.dev_id:
            raise ControllerError(f"signing key {cfg.signing_key} is {self.signer.controller_id!r}'s, "
                                  f"not this controller's ({cfg.dev_id!r})")
        self.verifier = Verifier.load_dir(cfg.trusted_keys_dir) if cfg.trusted_keys_dir else None
        self.node = Node("controller", cfg.dev_id, cfg.room, cfg.net, clock=cfg.clock, dt_s=cfg.dt_s,
                         detail={"algorithm": cfg.algorithm}, await_recorder=cfg.await_recorder,
                         operators=cfg.limits.operators, verifier=self.verifier)
        # what the network can repeat at will is logged at most once per reason per 10 s, with the count
        self.say = RateLimitedLog(log)
        self.discovery = Discovery(LoopNeeds(clock=cfg.clock, dt_s=cfg.dt_s, drug=cfg.drug), cfg.binding)
        self.gate = SampleGate(InputLimits(dt_s=cfg.dt_s))
        self.refused_ops = modes.Latch()  # operator commands refused (the operator-refused alarm)
        self._refusal_published_s = -np.inf  # when the operator-refused alarm was last published (monotonic s)
        self._refusal_pending: modes.AlarmChange | None = None  # the latest refusal, not yet published
        self.unauthenticated_bis = modes.Latch()  # BIS samples on the bound monitor's key that did not verify
        self.info_problems: dict[str, str] = {}  # "kind/id" -> why its token came without valid information
        self.incompatible: dict[str, str] = {}  # "kind/id" -> reason of the refused devices the alarm is about
        self.refused_target = modes.Latch()  # the holder's BIS target outside the clinical range (standby)
        self.bolus_times_s: list[float] = []
        self._waiting: dict[str, str] = {}  # kind -> why none is selected (alarm when ambiguous)
        self._input_alarms = (False, False)
        self.lease = Lease(cfg.dev_id)
        self.pairing = LockstepPairing()
        self.loop: Loop | None = None
        self.algorithm = cfg.algorithm
        self.params = dict(cfg.params)
        self.mode: Mode = Modes.WAITING_FOR_DEVICES  # the loop's mode (modes.py); a state may carry another
        self.paused_rate: float | None = None
        self.last_delivered = 0.0
        self.last_cmd: dict[str, Any] | None = None
        self.last_bis: BisMeasurement | None = None
        self.sample_t_s = 0.0  # case time and step of the latest sample decided (active or standing by): events'
        self.sample_step = -1  # and alarms' time (0.0, step -1: none decided yet)
        self.status_since_bis = 0
        self.state_key = keys.controller_state(cfg.room, cfg.dev_id)
        self.pending_ack: dict[int, int] = {}
        self.loop_latency_us = -1
        # every decision's inputs (t_s, step, BIS, its validity, delivered), answered to history queries: the case's series
        # for a runner that does not record, fetched at the end rather than watched step by step
        self.taken: list[tuple[float, int, float, bool, float]] = []
        self.taken_stamps_us = [0, 0]
        self.last_state: ControllerState | None = None
        self.published_mode: Mode | None = None  # the mode of the latest state (mode-change events; None: no state yet)
        self.ce_cap: float | None = None  # the law's target-Ce cap (ce_max_ug_per_ml), None when it has none
        self.at_cap = False  # the latest decision's target Ce sat at that cap (limit-reached, alarm)
        self.case_ended_at: float | None = None  # monotonic s the case-end of its patient arrived
        self.events_key = keys.case_events(cfg.room, cfg.dev_id, "controller")
        with self.node.closing_on_error():
            self.node.watch_presence(keys.any_alive(cfg.room), self._on_presence)
            self.node.subscribe(keys.any_of(cfg.room, "monitor", "bis"), BisMeasurement, self._on_bis)
            self.node.subscribe(keys.any_of(cfg.room, "pump", "status"), PumpStatus, self._on_status)
            self.node.subscribe(keys.any_of(cfg.room, "pump", "answer"), PumpAnswer, self._on_answer)
            self.node.subscribe(keys.operator_command(cfg.room, "*"), OperatorCommand, self._on_operator)
            self.node.subscribe(keys.any_of(cfg.room, "controller", "state"), ControllerState, self._on_peer_state,
                                remote_only=True)  # its own states would only cost a decode per step
            self.node.subscribe(keys.case_events(cfg.room, "*", "patient"), CaseEvent, self._on_case_event)
            self.node.serve(keys.controller_history(cfg.room, cfg.dev_id), self._history)
            self.node.serve(self.state_key, lambda: [self.last_state] if self.last_state is not None else [])
            self.node.announce()

    @property
    def ctrl(self) -> Controller | None:
        return None if self.loop is None else self.loop.ctrl

    @property
    def ready(self) -> bool:
        """The loop can run: controller built and a pump to command (the monitor may be absent: fallback);
        in wall clock only once the pump has said who holds its lease (a standby never commands)."""
        return (self.loop is not None and "pump" in self.discovery.selected
                and (self.cfg.clock == "sim" or self.lease.status_seen))

    def _t(self) -> float:
        """The case time of the latest decided sample (0.0 before the first): what an event or alarm not tied
        to a sample of its own is stamped with."""
        return self.sample_t_s

    # -- discovery ------------------------------------------------------------------------------
    def _on_presence(self, key: str, alive: bool) -> None:
        _, kind, dev, _ = keys.parse(key)
        if self.case_ended_at is not None:  # the case is over: devices leave as it ends
            log.info("%s %s %s after the case's end", kind, dev, "joined" if alive else "left")
            return
        if kind == "controller" and self.lease.presence(dev, alive):
            log.warning("active controller %s disappeared: taking over", dev)
            self._check_takeover(dev)
        if kind in ("monitor", "patient"):
            self.gate.reset()  # a monitor or patient that left or came back may start its case time afresh
        if not alive:
            self._incompatible_gone(lambda k: k == f"{kind}/{dev}", f"{kind} {dev} left")
            if f"{kind}/{dev}" in self.info_problems:
                del self.info_problems[f"{kind}/{dev}"]
                self._alarm(modes.device_info(kind, dev, f"{kind} {dev} left", False), self._t())
        if self.discovery.presence(kind, dev, key, alive):
            log.warning("%s %s left", kind, dev)
            if kind == "pump":
                self.last_delivered = 0.0  # a pump that is gone delivers nothing
            self._alarm(modes.device_left(kind, dev, self.loop is not None), self._t())

    def _discover(self) -> None:
        asked: dict[str, list[DeviceInfo]] = {}
        for kind, dev in self.discovery.candidates():
            refused: list[str] = []
            info = self.node.query_info(self.cfg.room, kind, dev, timeout_s=1.0, refused=refused)
            key = keys.info(self.cfg.room, kind, dev)
            if info is None and refused:  # e.g. an older schema version: the decoder's reason names it
                self._info_problem(kind, dev, f"device token without valid information: the DeviceInfo on {key} "
                                              f"is refused: {refused[0]}")
            elif info is None:
                self._info_problem(kind, dev, f"device token without valid information: no valid DeviceInfo "
                                              f"on {key} within 1 s")
            elif (info.kind, info.source) != (kind, dev):
                self._info_problem(kind, dev, f"device token without valid information: the DeviceInfo on {key} "
                                              f"is of {info.kind} {info.source}")
            else:
                self._info_problem(kind, dev, "")
                asked.setdefault(kind, []).append(info)
        for kind in NEEDS:
            if kind in self.discovery.selected or kind not in asked:
                continue  # (a monitor is chosen once the patient is: it must announce that patient)
            if kind == "monitor" and not self.discovery.patient_id():
                continue
            self._choose(self.discovery.choose(kind, asked[kind], None if self.loop is None
                                               else self.loop.concentration_mg_per_ml))
        if self.loop is None and self.discovery.complete:
            self._build()
        if self.ready:
            self.mode = modes.on_ready(self.mode, self.lease.standby)
        if self.loop is None and (msg := self.discovery.refusal()):
            log.warning("%s", msg)

    def _info_problem(self, kind: str, dev: str, why: str) -> None:
        """Log and raise (low) the first problem with a device's information; clear it ("" ) once it is gone."""
        name = f"{kind}/{dev}"
        if why and name not in self.info_problems:
            log.warning("%s", why)
            self._alarm(modes.device_info(kind, dev, why), self._t())
        elif not why and name in self.info_problems:
            log.info("%s %s now answers with valid information", kind, dev)
            self._alarm(modes.device_info(kind, dev, f"{kind} {dev} answers with valid information", False), self._t())
        if why:
            self.info_problems[name] = why
        else:
            self.info_problems.pop(name, None)

    def _choose(self, c: Choice) -> None:
        for offer in c.refused:
            log.error("refusing closed loop with %s/%s: %s", offer.kind, offer.dev, offer.refusal)
            first = not self.incompatible
            self.incompatible[f"{offer.kind}/{offer.dev}"] = str(offer.refusal)
            if first:  # latched: raised with the first refusal, counted until every refused device is gone
                self._alarm(modes.incompatible(str(offer.refusal)), self._t())
            else:
                self.node.alarms.get(self.cfg.dev_id + ".incompatible", {})["count"] = len(self.incompatible)
        if c.selected is not None:
            self._incompatible_gone(lambda k: k.startswith(f"{c.kind}/"), f"{c.kind} {c.selected.source} selected")
        if c.selected is None:
            if c.waiting and self._waiting.get(c.kind) != c.waiting:
                self._waiting[c.kind] = c.waiting
                (log.error if c.ambiguous else log.info)("no %s selected: %s", c.kind, c.waiting)
                if c.ambiguous:
                    self._alarm(modes.binding(c.kind, c.waiting, True), self._t())
            return
        if self._waiting.pop(c.kind, None) is not None:
            self._alarm(modes.binding(c.kind, f"{c.kind} {c.selected.source} selected", False), self._t())
        dev = c.selected.source
        if c.kind == "monitor":  # (its range was checked as it was chosen: check_compatible)
            bis_min, bis_max = monitor_range(c.selected)
            self.gate.limits = InputLimits(dt_s=c.selected.dt_s, bis_min=bis_min, bis_max=bis_max)
            self.gate.reset()
        log.info("found %s %s", c.kind, dev)
        self._alarm(modes.device_back(c.kind, dev, self.loop is not None), self._t())

    def _incompatible_gone(self, which: Any, why: str) -> None:
        """Forget the refused devices `which("kind/id")` selects; clear the alarm once none is left."""
        gone = [k for k in self.incompatible if which(k)]
        for k in gone:
            del self.incompatible[k]
        if gone and not self.incompatible:
            self._alarm(modes.incompatible(f"no incompatible device in the loop's way any more: {why}", False),
                        self._t(), count=len(gone))

    def _baseline(self) -> float | None:
        """E0 of a warm start: the selected monitor's announced baseline (checked as it was chosen)."""
        mon = self.discovery.selected.get("monitor")
        return None if mon is None else monitor_baseline(mon)

    def _check_takeover(self, holder: str) -> None:
        """Taking over from `holder`: keep the imported state only if it agrees with the pump's delivery
        history (replayed through a fresh model); else rebuild the model from that history."""
        lp, pump = self.loop, self.discovery.source("pump")
        if lp is None or pump is None or self.cfg.clock != "wall":
            return
        hist = self.node.query_history(keys.pump_history(self.cfg.room, pump), timeout_s=2.0)
        if hist is None or not hist.delivered_mg_per_s:
            return
        fresh = self._warm(np.array(hist.delivered_mg_per_s[:-1]))
        why = state_disagreement(lp.ctrl.handover().model_x_ug_per_ml[0].tolist(),
                                 fresh.handover().model_x_ug_per_ml[0].tolist())
        if why:
            log.error("state imported from %s differs from the pump's delivery history (%s): rebuilt the model "
                      "from %d steps of history", holder, why, len(hist.delivered_mg_per_s))
            self._alarm(modes.AlarmChange(".state-rejected", "medium", "controller-state-rejected",
                                          f"state of {holder} rejected at takeover: {why}"), self._t())
            lp.ctrl = fresh
        else:
            log.info("state imported from %s agrees with the pump's delivery history", holder)

    def _warm(self, delivered_mg_per_s: np.ndarray) -> Controller:
        """A controller of the current algorithm that joined the case on `delivered_mg_per_s` (one rate per step)."""
        assert self.loop is not None
        ctrl = create(self.algorithm, self.loop.setup(self.cfg.dt_s), **self.params)
        ctrl.warm_start(delivered_mg_per_s, self._baseline())
        return ctrl

    def _build(self) -> None:
        pump = self.discovery.selected["pump"]
        conc = pump.concentration_mg_per_ml
        traits = traits_from_record(self.discovery.selected["patient"])
        max_rate = ml_per_h_to_mg_per_s(pump.max_rate_ml_per_h, conc)
        ctrl = create(self.algorithm, ControllerSetup((traits,), self.cfg.dt_s, max_rate), **self.params)
        self.loop = Loop(ctrl, traits, conc, max_rate, pump.max_rate_ml_per_h)
        if self.cfg.clock == "wall":
            hist = self.node.query_history(keys.pump_history(self.cfg.room, pump.source), timeout_s=2.0)
            if hist is not None and hist.delivered_mg_per_s:
                e0 = self._baseline()
                # the first observation brings the latest delivery itself: replay all but that one
                ctrl.warm_start(np.array(hist.delivered_mg_per_s[:-1]), e0)
                self.loop.warm_start = warm_start_detail(np.array(hist.delivered_mg_per_s[:-1]), e0)
                log.warning("rebuilt the internal model from %d steps of pump history (E0 %s)",
                            len(hist.delivered_mg_per_s), e0)
        self._publish_parameters()

    def _publish_parameters(self) -> None:
        """What the recorder stores as metadata: algorithm, parameters and the loop's setup."""
        assert self.loop is not None
        lp = self.loop
        params = lp.ctrl.parameters()
        cap = params.get("ce_max_ug_per_ml")
        self.ce_cap = float(cap) if isinstance(cap, (int, float)) and not isinstance(cap, bool) else None
        if self.ce_cap is None and self.at_cap:  # switched to a law without the cap: the limit is gone with it
            self.at_cap = False
            text = f"target-Ce cap gone with the switch to {self.algorithm}"
            self._event("limit-cleared", text, self._t(), self.sample_step, 0.0, "target-ce-at-cap")
            self._alarm(modes.target_ce_at_cap(text, False), self._t())
        self.node.set_detail({
            "algorithm": self.algorithm, "parameters": json.dumps(params, sort_keys=True),
            "patient": json.dumps(dataclasses.asdict(lp.traits)), "dt_s": repr(self.cfg.dt_s),
            "max_rate_mg_per_s": repr(lp.max_rate_mg_per_s), "concentration_mg_per_ml": repr(lp.concentration_mg_per_ml),
            "pump": self.discovery.source("pump") or "-", "monitor": self.discovery.source("monitor") or "-",
            **({"warm_start": lp.warm_start} if lp.warm_start else {})}, replace=True)
        info = self.node.info()
        self.node.publish(keys.device_config(self.cfg.room, "controller", self.cfg.dev_id), DeviceInfo,
                          **{f: getattr(info, f) for f in info.__struct_fields__ if f not in ("source", "seq", "stamp_us")})

    # -- inputs ---------------------------------------------------------------------------------
    def _on_status(self, key: str, st: PumpStatus) -> None:
        if keys.parse(key)[2] != self.discovery.source("pump"):
            return
        self.last_delivered = st.delivered_mg_per_s
        self.lease.on_status(st.lease_holder)
        self.gate.on_pump_clock(st.t_s)
        if self.cfg.clock == "sim":
            if self.pairing.on_delivery(st.step, st.delivered_mg_per_s) is Arrival.AHEAD:
                self.say("delivery ahead", logging.WARNING, "ignoring the delivery of step %d: beyond the steps kept "
                         "(next to decide %d)", st.step, self.pairing.k_next)
            self._run_sim()
            return
        # wall clock: the pump's steady status stream is the fallback clock when BIS stops coming
        self.status_since_bis += 1
        if self.ready and self.status_since_bis >= 3 and self.last_bis is not None:
            b = self.last_bis
            self._control(BisMeasurement(source=b.source, seq=b.seq, stamp_us=now_us(), t_s=st.t_s, step=-1,
                                         bis=b.bis, signal_quality_pct=0.0, valid=False), self.last_delivered)

    def _on_peer_state(self, key: str, st: ControllerState) -> None:
        """Standing by: track the active controller's internal state and BIS target, so a takeover is bumpless.
        A state of another schema or version is refused (logged, rate-limited) and not imported."""
        ctrl = self.ctrl
        internal = none_if_unset(st.internal_state)
        if ctrl is None or internal is None or not self.lease.tracks(st.source, st.algorithm, self.algorithm):
            return
        if self.verifier is not None and (why := self.verifier.verify(st)):
            # keyed mode: not the authenticated holder's; at a takeover the model is checked against (and if
            # need be rebuilt from) the pump's delivery history
            self.say("unverified state", logging.ERROR, "not importing a state on the key of %s (seq %d): %s",
                     st.source, st.seq, why)
            return
        try:
            ctrl.import_state(ctrl.decode_state(st.state_schema, internal))
            target = none_if_unset(st.target_bis)
            if target is not None and ctrl.target_bis is not None and target != ctrl.target_bis:
                self._take_target(st.source, target, st.t_s)
            elif self.refused_target.end():
                self._alarm(modes.target_refused(f"{st.source}'s BIS target agrees again", False), st.t_s)
        except ControllerError as e:
            self.say("state mismatch", logging.ERROR, "not tracking %s: %s", st.source, e)

    def _take_target(self, holder: str, target_bis: float, t_s: float) -> None:
        """The operator's target of the active one, for the takeover: only within the clinical range (an
        out-of-range one is refused with a latched alarm; the standby keeps its own target)."""
        assert self.ctrl is not None
        lim = self.cfg.limits
        if not lim.target_bis_min <= target_bis <= lim.target_bis_max:
            self.say("target refused", logging.ERROR, "not taking %s's BIS target %g: outside %g-%g", holder,
                     target_bis, lim.target_bis_min, lim.target_bis_max)
            if self.refused_target.occur(time.monotonic()):
                self._alarm(modes.target_refused(f"BIS target {target_bis:g} of {holder} outside the clinical range "
                                                 f"{lim.target_bis_min:g}-{lim.target_bis_max:g}: keeping "
                                                 f"{self.ctrl.target_bis}", True), t_s)
            return
        if self.refused_target.end():
            self._alarm(modes.target_refused(f"{holder}'s BIS target {target_bis:g} within range again", False), t_s)
        self.ctrl.set_target_bis(target_bis)
        self.params["target_bis"] = target_bis
        self._publish_parameters()

    def _on_answer(self, key: str, a: PumpAnswer) -> None:
        if a.command_source != self.cfg.dev_id:
            return
        sent = self.pending_ack.pop(a.command_seq, None)
        if sent is not None:  # BIS sample sent by the monitor -> the pump's answer here (before our lock)
            self.loop_latency_us = max(self.node.received_us - sent, -1)  # clocks apart: unknown
        if a.accepted:
            return
        pump = keys.parse(key)[2]
        if a.command_seq >= self.node.next_seq(keys.pump_command(self.cfg.room, pump)):
            # never sent by this controller: someone commands the pump with its id (logged rate-limited)
            self.say("answer to a foreign command", logging.ERROR, "%s answered a command %d in the name of %s that "
                     "it never sent (%s): someone sends commands with this controller's id", pump, a.command_seq,
                     self.cfg.dev_id, a.reason)
        else:
            self.say("pump refused", logging.INFO if self.case_ended_at is not None else logging.WARNING,
                     "pump refused command %d: %s", a.command_seq, a.reason)

    def _on_bis(self, key: str, m: BisMeasurement) -> None:
        if not self.ready:
            return
        dev = keys.parse(key)[2]
        if dev != self.discovery.source("monitor") or m.source != dev:
            self.say("foreign bis", logging.WARNING, "ignoring a BIS sample not from the bound monitor %s (%s on %s)",
                     self.discovery.source("monitor"), m.source, key)
            return
        if not self._authentic(m):
            return
        if self.cfg.clock == "sim":
            arrival = self.pairing.on_bis(m)
            if arrival is Arrival.AHEAD:
                self.say("bis ahead", logging.WARNING, "ignoring BIS sample of step %d: beyond the steps kept "
                         "(next to decide %d)", m.step, self.pairing.k_next)
            elif arrival is Arrival.RESENT and self.last_cmd is not None:
                self._send(self.last_cmd)  # a re-sent sample: re-send our answer to it
            elif arrival is Arrival.NEW:
                self._run_sim()
        else:
            j = self.gate.judge(m, self.node.received_us)
            if j.verdict is not Verdict.ACCEPT:
                self.say(f"bis {j.verdict.value}", logging.WARNING, "BIS sample of %s %s (seq %d): %s", m.source,
                         j.verdict.value, m.seq, j.reason)
            self._input_alarm(m.t_s, j.reason)
            if not j.verdict.steps:
                return
            if j.verdict is Verdict.IMPLAUSIBLE:  # a step on the model alone: the value is not used
                m = invalid_sample(m)
            self.last_bis = m
            self.status_since_bis = 0
            self._control(m, self.last_delivered)

    def _authentic(self, m: BisMeasurement) -> bool:
        """Keyed mode with the bound monitor's key: True only for a sample that verifies as that monitor's;
        another is ignored (counted, a rate-limited log line) under the latched bis-unauthenticated alarm,
        which a genuine sample clears once none failed for `BIS_AUTH_QUIET_S`."""
        v = self.verifier
        if v is None or m.source not in v.trusted or self.cfg.clock == "sim":
            return True  # lockstep is a simulation on one machine: not verified (it would cost ~8 % per step)
        why = v.verify(m)
        latch, alarm_id = self.unauthenticated_bis, self.cfg.dev_id + BIS_AUTH_SUFFIX
        if why is None:
            n = latch.count
            if latch.quiet(time.monotonic(), BIS_AUTH_QUIET_S):
                self._alarm(modes.AlarmChange(BIS_AUTH_SUFFIX, "medium", "bis-unauthenticated",
                                              f"genuine BIS samples of {m.source} again ({n} unauthenticated "
                                              f"ignored)", False), m.t_s, count=n)
            return True
        # per kind of reason (a bounded set: unsigned, malformed, bad signature), so one kind hides no other
        self.say("unauthenticated bis: " + why.split(":")[0], logging.ERROR,
                 "ignoring a BIS sample on the key of %s (seq %d): %s", m.source, m.seq, why)
        if latch.occur(time.monotonic()):
            self._alarm(modes.AlarmChange(BIS_AUTH_SUFFIX, "medium", "bis-unauthenticated",
                                          f"BIS samples on the key of {m.source} ignored: {why}"), self._t())
        else:
            self.node.alarms.get(alarm_id, {})["count"] = latch.count
        return False

    def _input_alarm(self, t_s: float, reason: str) -> None:
        """Raise or clear the input alarms as the gate's state changed (medium priority)."""
        a = self.gate.alarms
        now = (a.implausible, a.too_fast)
        if now == self._input_alarms:
            return
        if now[0] != self._input_alarms[0]:
            self._alarm(modes.bis_implausible(reason or "BIS samples plausible again", now[0]), t_s)
        if now[1] != self._input_alarms[1]:
            self._alarm(modes.bis_too_fast(f"BIS samples faster than the declared period: {self.gate.too_fast} "
                                           f"refused" if now[1] else "BIS sample rate as declared again", now[1]), t_s)
        self._input_alarms = now

    def _run_sim(self) -> None:
        if self.ready:
            for m, delivered in self.pairing.ready():
                reason = self.gate.plausibility(m)
                self._input_alarm(m.t_s, reason)
                self._control(invalid_sample(m) if reason else m, delivered)

    def _control(self, m: BisMeasurement, delivered: float) -> None:
        assert self.loop is not None
        lp = self.loop
        self.mode = modes.on_ready(self.mode, self.lease.standby)  # the loop runs (in wall clock, once the pump named its holder)
        cmd = lp.ctrl.step(Observation(m.t_s, np.array([m.bis]), np.array([m.valid]), np.array([delivered])))
        rate = float(cmd.rate_mg_per_s[0])
        d = modes.on_sample(self.mode, cmd.mode, m.valid, self.paused_rate is not None, self.lease.standby,
                            self.algorithm)
        if d.loop_mode != self.mode:
            log.info("mode %s -> %s", self.mode, d.loop_mode)
            self.mode = d.loop_mode
        self.sample_t_s, self.sample_step = m.t_s, m.step
        for a in d.alarms:
            self._alarm(a, m.t_s)
        if d.published != self.published_mode:
            text = (f"mode {d.published} ({self.algorithm}): its first state" if self.published_mode is None
                    else f"mode {self.published_mode} -> {d.published} ({self.algorithm})")
            self._event("mode-change", text, m.t_s, m.step, detail=d.published)
            self.published_mode = d.published
        if self.lease.standby:  # the law's cap is the active controller's to report, not a standby's
            self._stand_by_cap()
        elif self.ce_cap is not None:
            self._cap(float(cmd.target_ce_ug_per_ml[0]), m.t_s, m.step)
        if self.paused_rate is not None:
            rate = self.paused_rate
        # the mg/s -> mL/h round trip may land a hair above the pump's maximum: never ask for more than it allows
        fields = dict(controller_id=self.cfg.dev_id, t_s=m.t_s, step=m.step, action="rate",
                      rate_ml_per_h=min(float(mg_per_s_to_ml_per_h(rate, lp.concentration_mg_per_ml)),
                                        lp.max_rate_ml_per_h),
                      ttl_s=self.cfg.ttl_s)
        if not self.lease.standby:  # (after the case's end too: the pump refuses it, the audit finds it)
            self.last_cmd = fields
            sent = self._send(fields)
            self.pending_ack = {sent.seq: m.stamp_us}  # the answer to this command closes the loop
        state, schema = None, ""
        if self.cfg.clock == "wall" and (exported := lp.ctrl.export_state()) is not None:
            state, schema = encode_state(exported)
        self.taken.append((m.t_s, m.step, m.bis, m.valid, delivered))
        make: type[Message] = ControllerState
        if state is not None and (signer := self.signer) is not None:  # only a state a standby may import
            make = cast(type[Message], lambda **kw: signer.sign(ControllerState(**kw)))
        published = self.node.publish(
            self.state_key, make, t_s=m.t_s, step=m.step, algorithm=self.algorithm, mode=d.published,
            target_bis=unset_if_none(lp.ctrl.target_bis), requested_rate_mg_per_s=rate,
            target_ce_ug_per_ml=_finite(cmd.target_ce_ug_per_ml), model_ce_ug_per_ml=_finite(cmd.model_ce_ug_per_ml),
            innovation_ug_per_ml=_finite(cmd.innovation_ug_per_ml), input_bis=m.bis, input_bis_valid=m.valid,
            input_bis_seq=m.seq, input_delivered_mg_per_s=delivered, loop_latency_us=self.loop_latency_us,
            internal_state=unset_if_none(state), state_schema=schema)
        assert isinstance(published, ControllerState)
        self.last_state = published
        if not self.taken_stamps_us[0]:
            self.taken_stamps_us[0] = published.stamp_us
        self.taken_stamps_us[1] = published.stamp_us

    def _cap(self, target_ce: float, t_s: float, step: int) -> None:
        """The model's target Ce at its cap (the law asks for more than it may give): limit-reached and a medium
        alarm when it gets there, limit-cleared and the alarm cleared when it leaves."""
        assert self.ce_cap is not None
        at_cap = target_ce >= self.ce_cap
        if at_cap == self.at_cap:
            return
        self.at_cap = at_cap
        cap = f"{self.ce_cap:g} ug/mL"
        text = (f"target Ce at its cap of {cap}: the law asks for more drug than the cap lets it" if at_cap else
                f"target Ce below its cap of {cap} again ({target_ce:.2f} ug/mL)")
        self._event("limit-reached" if at_cap else "limit-cleared", text, t_s, step, self.ce_cap, "target-ce-at-cap")
        self._alarm(modes.target_ce_at_cap(text, at_cap), t_s)

    def _stand_by_cap(self) -> None:
        """Standing by: no cap of its own to report; an alarm it raised while it was active is cleared."""
        if self.at_cap:
            self.at_cap = False
            self._alarm(modes.target_ce_at_cap("standing by: the target-Ce cap is the active controller's", False),
                        self._t())

    def _send(self, fields: dict[str, Any]) -> PumpCommand:
        # put at once: the pump (and the loop) waits on it, not on the controller's state built after it
        pump = self.discovery.source("pump")
        assert pump is not None
        signer = self.signer
        make: type[Message] = PumpCommand
        if signer is not None:  # the node numbers and stamps the command; it is signed as it is built
            make = cast(type[Message], lambda **kw: signer.sign(PumpCommand(**kw)))
        sent = self.node.publish(keys.pump_command(self.cfg.room, pump), make, now=True, **fields)
        assert isinstance(sent, PumpCommand)
        return sent

    # -- operator -------------------------------------------------------------------------------
    def situation(self) -> ops.Situation:
        lp = self.loop
        return ops.Situation(built=lp is not None, ready=self.ready, standby=self.lease.standby,
                             concentration_mg_per_ml=lp.concentration_mg_per_ml if lp is not None else 0.0,
                             last_rate_ml_per_h=float((self.last_cmd or {}).get("rate_ml_per_h", 0.0)),
                             algorithms=tuple(available()), t_s=self._t(), bolus_times_s=tuple(self.bolus_times_s))

    def _on_operator(self, key: str, op: OperatorCommand) -> None:
        """Operator input never stops the loop: a command that cannot be applied is logged and refused, and
        the refusal is published as an alarm (`<id>.operator-refused`) the sender sees."""
        if op.action == "ack-alarm":
            return  # the node scaffold acknowledges alarms
        who = ops.sender_refusal(op, keys.parse(key)[2], self.cfg.limits)
        if not who and self.verifier is not None:  # keyed mode: the operator role needs the operator's key
            who = self.verifier.verify(op) or ""
        action = ops.Refused(op.action, who) if who else ops.decide(op, self.situation(), self.cfg.limits)
        if not isinstance(action, (ops.Ignore, ops.Refused)):
            log.info("operator: %s %s %s", op.action, op.value, op.algorithm)
        try:
            self._apply(action)
        except ControllerError as e:
            action = ops.Refused(op.action, str(e))
        if not isinstance(action, (ops.Ignore, ops.Refused)):
            self._accepted(op, action)
        if isinstance(action, ops.Refused):
            # per action and role (a bounded set of reasons): an operator's refusal is not hidden by a flood
            self.say(f"operator {op.action} refused" + (" (not an operator)" if who else ""), logging.ERROR,
                     "operator command %s from %s refused: %s", action.action, op.source, action.reason)
            # latched (cleared in `tick` after a quiet period); re-published with the latest refusal's reason and
            # the count at most every REFUSAL_REPUBLISH_S, so a sender at a human pace sees every reason and a
            # flood costs one alarm a second at most
            now = time.monotonic()
            first = self.refused_ops.occur(now)
            self._refusal_pending = modes.operator_refused(op.source, op.seq, action.action, action.reason)
            if first or now - self._refusal_published_s >= REFUSAL_REPUBLISH_S:
                self._publish_refusal(now)
            else:  # published by `tick` once a second has passed: the latest reason is never lost
                self.node.alarms.get(self.cfg.dev_id + ".operator-refused", {})["count"] = self.refused_ops.count

    def _accepted(self, op: OperatorCommand, action: ops.Action) -> None:
        """An accepted operator command as case events: operator-command, and target-change for a new target,
        stamped with the latest decided sample; none from a standby (the active controller's events are the case's)."""
        if self.lease.standby:
            return
        t_s, step = self._t(), self.sample_step
        what = {"set-target-bis": f"target BIS {op.value:g}", "set-target-ce": f"target Ce {op.value:g} ug/mL",
                "bolus": f"bolus {op.value:g} mg", "pause": "pause (the rate at the pause held)",
                "resume": "resume", "switch-algorithm": f"switch to {op.algorithm}"}.get(op.action, op.action)
        self._event("operator-command", f"{op.source}: {what}", t_s, step, op.value, op.action)
        if isinstance(action, (ops.SetTargetBis, ops.SetTargetCe)):
            unit = "" if isinstance(action, ops.SetTargetBis) else " ug/mL"
            name = "target BIS" if isinstance(action, ops.SetTargetBis) else "target Ce"
            self._event("target-change", f"{name} set to {op.value:g}{unit} by {op.source}", t_s, step, op.value,
                        op.action.removeprefix("set-"))

    def _publish_refusal(self, now: float) -> None:
        if self._refusal_pending is not None:
            self._refusal_published_s = now
            self._alarm(self._refusal_pending, self._t(), count=self.refused_ops.count)
            self._refusal_pending = None

    def _apply(self, action: ops.Action) -> None:
        ctrl = self.ctrl
        if isinstance(action, ops.SetTargetBis) and ctrl is not None:
            ctrl.set_target_bis(action.bis)
            self.params["target_bis"] = action.bis
            self._publish_parameters()
        elif isinstance(action, ops.SetTargetCe) and ctrl is not None:
            ctrl.set_target_ce(action.ce_ug_per_ml)
            self._publish_parameters()
        elif isinstance(action, ops.Pause):
            self.paused_rate = action.rate_mg_per_s
        elif isinstance(action, ops.Resume):
            self.paused_rate = None
        elif isinstance(action, ops.Bolus):
            self.bolus_times_s.append(self._t())
            self._send(dict(controller_id=self.cfg.dev_id, t_s=self._t(), step=self.sample_step,
                            action="bolus", bolus_ml=action.bolus_ml, ttl_s=self.cfg.ttl_s))
        elif isinstance(action, ops.Switch):
            self._switch(action.algorithm)

    def _switch(self, name: str) -> None:
        if self.loop is None:
            self.algorithm, self.params = name, {}
            return
        self.loop.ctrl = switch_algorithm(self.loop.ctrl, name, self.loop.setup(self.cfg.dt_s))
        self.algorithm, self.params = name, {}
        self._publish_parameters()
        log.info("switched algorithm to %s", name)

    # -- life cycle -----------------------------------------------------------------------------
    def tick(self) -> float:
        if self.case_ended_at is not None:
            left = self.case_ended_at + END_LINGER_S - time.monotonic()
            if left <= 0:
                log.info("case over: controller %s exits", self.cfg.dev_id)
                self.node.stop.set()
            return max(0.0, min(left, 0.2))
        n = self.refused_ops.count
        if self._refusal_pending is not None and time.monotonic() - self._refusal_published_s >= REFUSAL_REPUBLISH_S:
            self._publish_refusal(time.monotonic())
        if self.refused_ops.quiet(time.monotonic(), self.cfg.operator_quiet_s):
            self._alarm(modes.operator_refusals_ended(n), self._t(), count=n)
        if any(k not in self.discovery.selected for k in NEEDS):
            self._discover()
            return 0.05
        return 0.2

def _finite(a: np.ndarray) -> float | UnsetType:
    """A signal for ControllerState: left out (UNSET) when the algorithm has none (NaN)."""
    v = float(a[0])
    return v if math.isfinite(v) else UNSET


def main(cfg: ControllerNodeConfig) -> None:
    ControllerNode(cfg).run()
