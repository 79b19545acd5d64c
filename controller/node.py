"""Plug-and-play controller process.

Finds the patient record, BIS monitor and pump of its room by their liveliness tokens and DeviceInfo
(no ids configured), checks they are compatible (drug, concentration, clock, sample time, schema
versions) and only then closes the loop. Its internal model is driven by the pump's reported
delivery, never by what it asked for. A second controller stands by while another holds the pump's
lease, tracking the case passively, and takes over when the active one disappears.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from controller.base import ControllerSetup, Observation, create
from mcps.core import keys
from mcps.core.messages import (
    BisMeasurement,
    ControllerHistory,
    ControllerState,
    DeviceInfo,
    OperatorCommand,
    PumpAnswer,
    PumpCommand,
    PumpStatus,
    controller_history_chunks,
    schema_versions,
)
from mcps.core.net import Node, ZenohOptions
from mcps.core.pkpd import PatientTraits, mg_per_s_to_ml_per_h, ml_per_h_to_mg_per_s

log = logging.getLogger("mcps.controller")

NEEDS = ("patient", "monitor", "pump")


class Incompatible(ValueError):
    pass


@dataclass(frozen=True)
class ControllerNodeConfig:
    algorithm: str = "model-based"
    params: dict = field(default_factory=dict)
    room: str = "or1"
    dev_id: str = "controller1"
    clock: str = "wall"
    dt_s: float = 1.0
    drug: str = "propofol"
    ttl_s: float = 5.0
    net: ZenohOptions = field(default_factory=ZenohOptions)
    await_recorder: bool = False


def check_compatible(info: DeviceInfo, cfg: ControllerNodeConfig) -> None:
    """Raise Incompatible with a clear reason if this device cannot be in our loop."""
    ours = schema_versions()
    for name, v in info.schema_versions.items():
        if name in ours and ours[name] != v:
            raise Incompatible(f"{info.kind} {info.source}: schema {name} v{v}, controller speaks v{ours[name]}")
    if info.clock != cfg.clock:
        raise Incompatible(f"{info.kind} {info.source}: clock {info.clock}, controller runs {cfg.clock}")
    if info.kind in ("monitor", "pump") and abs(info.dt_s - cfg.dt_s) > 1e-9:
        raise Incompatible(f"{info.kind} {info.source}: sample time {info.dt_s} s, controller needs {cfg.dt_s} s")
    if info.kind == "pump":
        if info.drug != cfg.drug:
            raise Incompatible(f"pump {info.source}: drug {info.drug!r}, controller doses {cfg.drug!r}")
        if not (info.concentration_mg_per_ml > 0 and info.max_rate_ml_per_h > 0):
            raise Incompatible(f"pump {info.source}: no concentration or rate limit in its information")
    if info.kind == "patient":
        for f in ("age_yr", "height_cm", "weight_kg", "sex"):
            if f not in info.detail:
                raise Incompatible(f"patient {info.source}: record lacks {f}")


def traits_from_record(info: DeviceInfo) -> PatientTraits:
    d = info.detail
    # The controller only knows demographics; PD placeholders are Table 2's averages (unused by the PK).
    return PatientTraits(age_yr=float(d["age_yr"]), height_cm=float(d["height_cm"]), weight_kg=float(d["weight_kg"]),
                         sex=d["sex"], ce50_ug_per_ml=4.92, gamma=2.69, e0_bis=93.0, emax_bis=87.5,
                         id=d.get("patient", info.source))


class ControllerNode:
    def __init__(self, cfg: ControllerNodeConfig) -> None:
        self.cfg = cfg
        create(cfg.algorithm, ControllerSetup((traits_from_record_default(),), cfg.dt_s), **cfg.params)  # validate early
        self.node = Node("controller", cfg.dev_id, cfg.room, cfg.net, cfg.clock, cfg.dt_s,
                         {"detail": {"algorithm": cfg.algorithm}})
        self.seen: dict[str, dict[str, str]] = {k: {} for k in NEEDS}   # kind -> id -> key (alive)
        self.controllers_alive: set[str] = set()
        self.selected: dict[str, DeviceInfo] = {}
        self.rejected: dict[str, str] = {}
        self.ctrl = None
        self.traits: PatientTraits | None = None
        self.algorithm = cfg.algorithm
        self.params = dict(cfg.params)
        self.mode = "waiting-for-devices"
        self.paused_rate: float | None = None
        self.last_delivered = 0.0
        self.delivered: dict[int, float] = {}
        self.bis_wait: dict[int, BisMeasurement] = {}
        self.k_next = 0
        self.last_cmd: dict | None = None
        self.last_bis: BisMeasurement | None = None
        self.status_since_bis = 0
        self.lease_holder = ""
        self.standby = False
        self.state_key = keys.controller_state(cfg.room, cfg.dev_id)
        self._reported = ""
        self.pending_ack: dict[int, int] = {}
        self.loop_latency_us = -1
        # every decision's inputs (t_s, step, BIS, delivered), answered to history queries: the case's series
        # for a runner that does not record, fetched at the end rather than watched step by step
        self.taken: list[tuple[float, int, float, float]] = []
        self.taken_stamps_ns = [0, 0]
        self.last_state: ControllerState | None = None
        self.node.watch_presence(keys.any_alive(cfg.room), self._on_presence)
        self.node.subscribe(keys.any_of(cfg.room, "monitor", "bis"), BisMeasurement, self._on_bis)
        self.node.subscribe(keys.any_of(cfg.room, "pump", "status"), PumpStatus, self._on_status)
        self.node.subscribe(keys.any_of(cfg.room, "pump", "answer"), PumpAnswer, self._on_answer)
        self.node.subscribe(keys.operator_command(cfg.room, "*"), OperatorCommand, self._on_operator)
        self.node.subscribe(keys.any_of(cfg.room, "controller", "state"), ControllerState, self._on_peer_state,
                            remote_only=True)  # its own states would only cost a decode per step
        self.node.serve(keys.controller_history(cfg.room, cfg.dev_id), self._history)
        self.node.serve(self.state_key, lambda: [self.last_state] if self.last_state is not None else [])
        self.node.await_recorder = cfg.await_recorder
        self.node.announce()

    def _history(self) -> list[ControllerHistory]:
        return controller_history_chunks(self.cfg.dev_id, list(self.taken), tuple(self.taken_stamps_ns),
                                         time.time_ns())

    # -- discovery ------------------------------------------------------------------------------
    def _on_presence(self, key: str, alive: bool) -> None:
        room, kind, dev, _ = keys.parse(key)
        if kind == "controller" and dev != self.cfg.dev_id:
            (self.controllers_alive.add if alive else self.controllers_alive.discard)(dev)
            if not alive and dev == self.lease_holder:
                log.warning("active controller %s disappeared: taking over", dev)
                self.lease_holder = ""
        if kind not in NEEDS:
            return
        if alive:
            self.seen[kind][dev] = key
            return
        self.seen[kind].pop(dev, None)
        self.rejected.pop(f"{kind}/{dev}", None)
        if kind in self.selected and self.selected[kind].source == dev:
            del self.selected[kind]
            log.warning("%s %s left", kind, dev)
            if kind == "pump":
                self.last_delivered = 0.0  # a pump that is gone delivers nothing
                if self.ctrl is not None:
                    self.node.raise_alarm(f"{self.cfg.dev_id}.pump-absent", "high", "pump-absent",
                                          f"pump {dev} disappeared: no infusion control", self._t())
            elif kind == "monitor" and self.ctrl is not None:
                self.node.raise_alarm(f"{self.cfg.dev_id}.bis-absent", "medium", "bis-absent",
                                      f"monitor {dev} disappeared: open-loop on the model", self._t())

    def _t(self) -> float:
        return float((self.last_cmd or {}).get("t_s", 0.0))

    def _discover(self) -> None:
        for kind in NEEDS:
            if kind in self.selected:
                continue
            for dev in sorted(self.seen[kind]):
                if f"{kind}/{dev}" in self.rejected:
                    continue
                info = self.node.query_info(self.cfg.room, kind, dev, timeout_s=1.0)
                if info is None:
                    continue
                try:
                    check_compatible(info, self.cfg)
                    if kind == "pump" and self.ctrl is not None and info.concentration_mg_per_ml != self.conc:
                        raise Incompatible(f"pump {dev}: concentration changed mid-case")
                except Incompatible as e:
                    self.rejected[f"{kind}/{dev}"] = str(e)
                    log.error("refusing closed loop with %s/%s: %s", kind, dev, e)
                    self.node.raise_alarm(f"{self.cfg.dev_id}.incompatible", "medium", "incompatible-device", str(e),
                                          self._t())
                    continue
                self.selected[kind] = info
                log.info("found %s %s", kind, dev)
                if self.ctrl is not None and kind in ("pump", "monitor"):
                    self.node.raise_alarm(f"{self.cfg.dev_id}.{kind}-absent", "high" if kind == "pump" else "medium",
                                          f"{kind}-absent", f"{kind} {dev} back", self._t(), active=False)
                break
        if self.ctrl is None and all(k in self.selected for k in NEEDS):
            self._build()
        if self.ready and self.mode == "waiting-for-devices":
            self._set_mode("closed-loop", "all devices present")
        missing = [k for k in NEEDS if k not in self.selected]
        if missing and self.ctrl is None:
            msg = "closed loop refused: missing " + ", ".join(missing)
            if self.rejected:
                msg += " (incompatible: " + "; ".join(self.rejected.values()) + ")"
            if msg != self._reported:
                log.warning("%s", msg)
                self._reported = msg

    def _build(self) -> None:
        pump = self.selected["pump"]
        self.conc = pump.concentration_mg_per_ml
        self.max_rate = ml_per_h_to_mg_per_s(pump.max_rate_ml_per_h, self.conc)
        self.max_rate_ml_per_h = pump.max_rate_ml_per_h
        self.traits = traits_from_record(self.selected["patient"])
        self.ctrl = create(self.algorithm, ControllerSetup((self.traits,), self.cfg.dt_s, self.max_rate), **self.params)
        if self.cfg.clock == "wall":
            hist = self.node.query_history(keys.pump_history(self.cfg.room, pump.source), timeout_s=2.0)
            if hist is not None and hist.delivered_mg_per_s:
                mon = self.selected.get("monitor")
                e0 = float(mon.detail["baseline_bis"]) if mon is not None and "baseline_bis" in mon.detail else None
                # the first observation brings the latest delivery itself: replay all but that one
                self.ctrl.warm_start(np.array(hist.delivered_mg_per_s[:-1]), e0)
                log.warning("rebuilt the internal model from %d steps of pump history (E0 %s)",
                            len(hist.delivered_mg_per_s), e0)
        self._publish_parameters()

    def _publish_parameters(self) -> None:
        """What the recorder stores as metadata: algorithm, parameters and the loop's setup."""
        self.node.info_fields["detail"] = {
            "algorithm": self.algorithm, "parameters": json.dumps(self.ctrl.parameters(), sort_keys=True),
            "patient": json.dumps(dataclasses.asdict(self.traits)), "dt_s": repr(self.cfg.dt_s),
            "max_rate_mg_per_s": repr(self.max_rate), "concentration_mg_per_ml": repr(self.conc),
            "pump": self.selected["pump"].source, "monitor": self.selected.get("monitor", DeviceInfo(
                source="-", seq=0, stamp_ns=0, kind="monitor", room=self.cfg.room, software_version="", clock="wall",
                dt_s=1.0, schema_versions={})).source}
        info = self.node.info()
        self.node.publish(keys.device_config(self.cfg.room, "controller", self.cfg.dev_id), DeviceInfo,
                          **{f: getattr(info, f) for f in info.__struct_fields__ if f not in ("source", "seq", "stamp_ns")})

    def _set_mode(self, mode: str, why: str) -> None:
        if mode != self.mode:
            log.info("mode %s -> %s (%s)", self.mode, mode, why)
            self.mode = mode

    @property
    def ready(self) -> bool:
        """The loop can run: controller built and a pump to command (the monitor may be absent: fallback)."""
        return self.ctrl is not None and "pump" in self.selected

    # -- inputs ---------------------------------------------------------------------------------
    def _on_status(self, key: str, st: PumpStatus) -> None:
        if "pump" not in self.selected or keys.parse(key)[2] != self.selected["pump"].source:
            return
        self.last_delivered = st.delivered_mg_per_s
        self.lease_holder = st.lease_holder if st.lease_holder in self.controllers_alive else ""
        self.standby = bool(self.lease_holder) and self.lease_holder != self.cfg.dev_id
        if self.cfg.clock == "sim":
            self.delivered[st.step] = st.delivered_mg_per_s
            self._run_sim()
            return
        # wall clock: the pump's steady status stream is the fallback clock when BIS stops coming
        self.status_since_bis += 1
        if self.ready and self.status_since_bis >= 3 and self.last_bis is not None:
            b = self.last_bis
            self._control(BisMeasurement(source=b.source, seq=b.seq, stamp_ns=time.time_ns(), t_s=st.t_s, step=-1,
                                         bis=b.bis, signal_quality_pct=0.0, valid=False), self.last_delivered)

    def _on_peer_state(self, key: str, st: ControllerState) -> None:
        """Standing by: track the active controller's internal state, so a takeover is bumpless."""
        if (self.standby and st.source == self.lease_holder and st.algorithm == self.algorithm
                and self.ctrl is not None and st.internal_state):
            self.ctrl.import_state(list(st.internal_state))

    def _on_answer(self, key: str, a: PumpAnswer) -> None:
        if a.command_source != self.cfg.dev_id:
            return
        sent = self.pending_ack.pop(a.command_seq, None)
        if sent is not None:  # BIS sample sent by the monitor -> the pump's answer here (before our lock)
            self.loop_latency_us = (self.node.received_ns - sent) // 1000
        if not a.accepted:
            log.warning("pump refused command %d: %s", a.command_seq, a.reason)

    def _on_bis(self, key: str, m: BisMeasurement) -> None:
        if not self.ready or "monitor" not in self.selected or keys.parse(key)[2] != self.selected["monitor"].source:
            return
        if self.cfg.clock == "sim":
            if m.step < self.k_next:
                if self.last_cmd is not None and m.step == self.k_next - 1:
                    self._send(self.last_cmd)  # a re-sent sample: re-send our answer to it
                return
            self.bis_wait[m.step] = m
            self._run_sim()
        else:
            self.last_bis = m
            self.status_since_bis = 0
            self._control(m, self.last_delivered)

    def _run_sim(self) -> None:
        if not self.ready:
            return
        while self.k_next in self.bis_wait and (self.k_next == 0 or self.k_next - 1 in self.delivered):
            k = self.k_next
            m = self.bis_wait.pop(k)
            d = 0.0 if k == 0 else self.delivered.pop(k - 1)
            self._control(m, d)
            self.k_next = k + 1

    def _control(self, m: BisMeasurement, delivered: float) -> None:
        cmd = self.ctrl.step(Observation(m.t_s, np.array([m.bis]), np.array([m.valid]), np.array([delivered])))
        rate = float(cmd.rate_mg_per_s[0])
        mode = cmd.mode
        if mode != "closed-loop" and self.mode == "closed-loop" and not m.valid:
            self.node.raise_alarm(f"{self.cfg.dev_id}.bis-invalid", "medium", "bis-invalid",
                                  f"BIS invalid or absent: {mode} ({self.algorithm})", m.t_s)
            self._set_mode("fallback", "BIS invalid")
        elif m.valid and self.mode == "fallback":
            self.node.raise_alarm(f"{self.cfg.dev_id}.bis-invalid", "medium", "bis-invalid", "BIS valid again: closed loop",
                                  m.t_s, active=False)
            self._set_mode("closed-loop", "BIS valid")
        if self.mode == "fallback":
            mode = "fallback"
        if self.paused_rate is not None:
            rate, mode = self.paused_rate, "paused"
        if self.standby:
            mode = "standby"
        # the mg/s -> mL/h round trip may land a hair above the pump's maximum: never ask for more than it allows
        fields = dict(controller_id=self.cfg.dev_id, t_s=m.t_s, step=m.step, action="rate",
                      rate_ml_per_h=min(float(mg_per_s_to_ml_per_h(rate, self.conc)), self.max_rate_ml_per_h),
                      ttl_s=self.cfg.ttl_s)
        if not self.standby:
            self.last_cmd = fields
            sent = self._send(fields)
            self.pending_ack = {sent.seq: m.stamp_ns}  # the answer to this command closes the loop
        num = lambda a: None if not np.isfinite(a[0]) else float(a[0])  # noqa: E731
        self.taken.append((m.t_s, m.step, m.bis, delivered))
        self.last_state = self.node.publish(self.state_key, ControllerState, t_s=m.t_s, step=m.step, algorithm=self.algorithm,
                          mode=mode, target_bis=float(getattr(self.ctrl, "target_bis", 50.0)),
                          requested_rate_mg_per_s=rate, target_ce_ug_per_ml=num(cmd.target_ce_ug_per_ml),
                          model_ce_ug_per_ml=num(cmd.model_ce_ug_per_ml), innovation_ug_per_ml=num(cmd.innovation_ug_per_ml),
                          input_bis=m.bis, input_bis_valid=m.valid, input_bis_seq=m.seq, input_delivered_mg_per_s=delivered,
                          loop_latency_us=self.loop_latency_us,
                          internal_state=[float(v) for v in self.ctrl.export_state()] if self.cfg.clock == "wall" else [])
        if not self.taken_stamps_ns[0]:
            self.taken_stamps_ns[0] = self.last_state.stamp_ns
        self.taken_stamps_ns[1] = self.last_state.stamp_ns

    def _send(self, fields: dict):
        # put at once: the pump (and the loop) waits on it, not on the controller's state built after it
        return self.node.publish(keys.pump_command(self.cfg.room, self.selected["pump"].source), PumpCommand, now=True,
                                 **fields)

    def _on_operator(self, key: str, op: OperatorCommand) -> None:
        """Operator input never stops the loop: a command that cannot be applied is logged and refused."""
        try:
            self._apply_operator(op)
        except ValueError as e:
            log.error("operator command %s refused: %s", op.action, e)

    def _apply_operator(self, op: OperatorCommand) -> None:
        log.info("operator: %s %s %s", op.action, op.value, op.algorithm)
        if op.action == "set-target-bis" and self.ctrl is not None:
            try:
                self.ctrl.set_target_bis(op.value)
                self.params["target_bis"] = op.value
                self._publish_parameters()
            except ValueError as e:
                log.error("operator command refused: %s", e)
        elif op.action == "set-target-ce" and self.ctrl is not None and hasattr(self.ctrl, "set_target_ce"):
            self.ctrl.set_target_ce(op.value)
            self._publish_parameters()
        elif op.action == "pause" and self.ctrl is not None:
            self.paused_rate = float(ml_per_h_to_mg_per_s((self.last_cmd or {}).get("rate_ml_per_h", 0.0), self.conc))
        elif op.action == "resume":
            self.paused_rate = None
        elif op.action == "bolus" and self.ready and not self.standby:
            ml = op.value / self.conc
            self._send(dict(controller_id=self.cfg.dev_id, t_s=self._t(), step=(self.last_cmd or {}).get("step", -1),
                            action="bolus", bolus_ml=ml, ttl_s=self.cfg.ttl_s))
        elif op.action == "switch-algorithm":
            self._switch(op.algorithm)

    def _switch(self, name: str) -> None:
        from controller.base import available
        if name not in available():
            raise ValueError(f"unknown algorithm {name!r}")
        if self.ctrl is None:
            self.algorithm, self.params = name, {}
            return
        try:
            new = switch_algorithm(self.ctrl, name, ControllerSetup((self.traits,), self.cfg.dt_s, self.max_rate))
        except ValueError as e:
            log.error("algorithm switch refused: %s", e)
            return
        self.ctrl, self.algorithm, self.params = new, name, {}
        self._publish_parameters()
        log.info("switched algorithm to %s", name)

    def tick(self) -> float:
        if any(k not in self.selected for k in NEEDS):
            self._discover()
            return 0.05
        return 0.2

    def run(self) -> None:
        try:
            self.node.run_until_stopped(self.tick)
        finally:
            self.node.close()


def switch_algorithm(old, name: str, setup: ControllerSetup):
    """A new controller of another algorithm, handed the old one's state (bumpless) if it can take it."""
    new = create(name, setup)
    handover = getattr(new, "take_over_from", None)
    if handover is not None and old is not None:
        handover(old)
    return new


def traits_from_record_default() -> PatientTraits:
    return PatientTraits(age_yr=38, height_cm=169, weight_kg=65, sex="F", ce50_ug_per_ml=4.92, gamma=2.69,
                         e0_bis=93.0, emax_bis=87.5)


def main(cfg: ControllerNodeConfig) -> None:
    ControllerNode(cfg).run()
