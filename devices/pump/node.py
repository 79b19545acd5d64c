"""Infusion pump device process: the pump core behind the command gate, on Zenoh.

One drug per pump, from the drug library (`devices.pump.library`, `mcps pump --drug NAME`): its name and
concentration travel in the pump's DeviceInfo and in every PumpStatus, and its gate checks the entry's own
rate, bolus and hourly dose limits. Every command gets a PumpAnswer (accepted with the applied rate, or
refused with the reason); every step a PumpStatus with what was delivered. sim clock: one step per command for the current step that
the gate accepts or refuses only for what it asks (`Decision.attributed`: its sender passed identity,
lease and freshness), so a forged or lease-less command never uses up a step; a command for the step
just delivered is a re-send (the status and answer go out again, nothing changes), one for an older
step is refused as stale. wall clock: a timer at dt/speed delivers, and a watchdog takes
the pump to its safe state if the lease holder falls silent or its liveliness token disappears.

The end of the case (the `case-end` CaseEvent of the room's one patient) stops the infusion (rate 0, no
bolus pending, nothing delivered any more, every later command refused; a last PumpStatus says so: state
`stopped`, rate 0) and ends the process after
`END_LINGER_S`, in which it still answers its history; each fault injected into the pump is a
`fault-injection` CaseEvent.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

import numpy as np

from devices.pump.model import DrugLibraryEntry, PumpCore, PumpError
from devices.pump.safety import PRIORITY, CommandGate, SafetyConfig, Watchdog
from mcps.core import keys
from mcps.core.messages import (
    CASE_ENDED_REASON,
    CaseEvent,
    DeliveryHistory,
    FaultInjection,
    MessageError,
    PumpAnswer,
    PumpCommand,
    PumpStatus,
    command_identity,
    history_chunks,
    now_us,
)
from mcps.core.net import DEFAULT_DT_S, Node, ZenohOptions
from mcps.core.ratelimit import RateLimitedLog
from mcps.core.signing import Verifier

log = logging.getLogger("mcps.pump")

END_LINGER_S = 3.0  # wall s the pump answers (its history, refusals) after its case ended, then exits


@dataclass(frozen=True, kw_only=True)
class PumpNodeConfig:
    """What a pump process runs: where, its drug library entry, safety settings and syringe."""

    room: str = keys.DEFAULT_ROOM
    dev_id: str = "pump1"
    drug: DrugLibraryEntry = field(default_factory=DrugLibraryEntry)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    syringe_ml: float = 500.0
    dt_s: float = DEFAULT_DT_S
    clock: str = "wall"
    speed: float = 1.0
    net: ZenohOptions = field(default_factory=ZenohOptions)
    await_recorder: bool = False
    trusted_keys_dir: str = ""  # signed mode: <controller_id>.pub files of the controllers it obeys


class PumpNode:
    """The pump core behind its command gate on Zenoh; a context manager that closes its node."""

    def __init__(self, cfg: PumpNodeConfig) -> None:
        if cfg.safety.fallback_rate_ml_per_h > cfg.drug.max_rate_ml_per_h:
            raise PumpError(f"fallback rate {cfg.safety.fallback_rate_ml_per_h} mL/h exceeds the drug library "
                            f"maximum {cfg.drug.max_rate_ml_per_h} mL/h")
        self.cfg = cfg
        self.core = PumpCore(cfg.drug, 1, cfg.syringe_ml)
        self.gate = CommandGate(cfg.drug, cfg.safety,
                                Verifier.load_dir(cfg.trusted_keys_dir) if cfg.trusted_keys_dir else None)
        self.watchdog = Watchdog(cfg.safety, alarms=self.gate.alarms)  # one latch: published on change only
        self.k = 0
        self.t0 = time.monotonic()
        self.last_status: dict | None = None
        self.last_answer: dict[str, Any] | None = None  # sim: the answer to the command that delivered step k-1
        self.last_valid_s = 0.0
        self.supervised = False
        self.holder_present = True
        self.alive_controllers: set[str] = set()
        self.alive_patients: set[str] = set()  # the room's patients (whose case-end ends the pump: the only one)
        self.case_ended_at: float | None = None  # monotonic s its case ended (infusion stopped, exit due)
        self.active_alarms: set[str] = set()
        self.history: list[float] = []  # delivered mg/s per step, for controller takeover
        self.held_rate = 0.0
        self.refusal_log = RateLimitedLog(log)  # refused commands: at most a line per condition per 10 s
        self.status_key = keys.pump_status(cfg.room, cfg.dev_id)
        self.answer_key = keys.pump_answer(cfg.room, cfg.dev_id)
        d = cfg.drug
        self.node = Node("pump", cfg.dev_id, cfg.room, cfg.net, clock=cfg.clock, dt_s=cfg.dt_s, fields={
            "drug": d.drug, "concentration_mg_per_ml": d.concentration_mg_per_ml,
            "max_rate_ml_per_h": d.max_rate_ml_per_h, "max_bolus_ml": d.max_bolus_ml,
        }, detail={"max_dose_mg_per_h": repr(d.max_dose_mg_per_h), "lease_s": repr(cfg.safety.lease_s),
                   "watchdog_s": repr(cfg.safety.watchdog_s)}, await_recorder=cfg.await_recorder)
        with self.node.closing_on_error():
            self.node.subscribe(keys.pump_command(cfg.room, cfg.dev_id), PumpCommand, self._on_command,
                                on_refused=self._on_undecodable)
            self.node.subscribe(keys.fault(cfg.room, "pump", cfg.dev_id), FaultInjection, self._on_fault)
            self.node.watch_presence(keys.alive(cfg.room, "controller", "*"), self._on_controller)
            self.node.watch_presence(keys.alive(cfg.room, "patient", "*"), self._on_patient)
            self.node.subscribe(keys.case_events(cfg.room, "*", "patient"), CaseEvent, self._on_case_event)
            self.node.serve(keys.pump_history(cfg.room, cfg.dev_id), self._history)
            self.node.announce()
        with self.node.lock:  # the case clock starts when others can see the pump (announce may wait)
            self.t0 = time.monotonic()

    def __enter__(self) -> PumpNode:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.node.close()

    # -- time -----------------------------------------------------------------------------------
    def now_s(self) -> float:
        if self.cfg.clock == "sim":
            return self.k * self.cfg.dt_s
        return (time.monotonic() - self.t0) * self.cfg.speed

    # -- inputs ---------------------------------------------------------------------------------
    def _history(self) -> list[DeliveryHistory]:
        return history_chunks(self.cfg.dev_id, self.cfg.dt_s, list(self.history), self.cfg.clock, self.now_s(),
                              now_us())

    def _on_controller(self, key: str, alive: bool) -> None:
        dev = keys.parse(key)[2]
        (self.alive_controllers.add if alive else self.alive_controllers.discard)(dev)
        if alive:
            self.gate.new_incarnation(dev)  # a new incarnation may number its commands from 0 again
        self.holder_present = (not self.gate.lease_holder) or self.gate.lease_holder in self.alive_controllers
        if not alive and dev == self.gate.lease_holder and self.cfg.clock == "wall":
            log.warning("lease holder %s disappeared", dev)
            self._supervise()
            self.gate.expire(self.now_s())  # its token is gone: its standby may take the lease at once
            self._publish_alarms()

    def _on_patient(self, key: str, alive: bool) -> None:
        (self.alive_patients.add if alive else self.alive_patients.discard)(keys.parse(key)[2])

    def _on_case_event(self, key: str, ev: CaseEvent) -> None:
        """The end of the case: infusion to 0 and the process ends. Only the case-end of the room's one patient
        (its token alive, the event on its own key): with several patients in a room the pump cannot tell whose
        case it serves and runs on."""
        dev = keys.parse(key)[2]
        if ev.kind != "case-end" or ev.source != dev:
            return
        if self.alive_patients != {dev}:
            log.warning("not ending at the case end of %s: the room's patients are %s", dev,
                        ", ".join(sorted(self.alive_patients)) or "none alive")
            return
        if self.case_ended_at is not None:
            return
        self.core.set_rate(np.array([0.0]))
        self.core.bolus_remaining_ml[:] = 0.0
        self.held_rate = 0.0
        self.case_ended_at = time.monotonic()
        self._publish_stopped()
        log.info("case ended (%s): infusion stopped, %.1f mL infused; exiting in %g s", ev.text,
                 float(self.core.infused_ml[0]), END_LINGER_S)

    def _publish_stopped(self) -> None:
        """The pump's last status, at the case's end: stopped, rate 0, nothing delivered from the period it is
        in (`step`, the next to deliver) on; the totals as they stand. Not part of its delivery history."""
        now = self.now_s()
        self.node.publish(self.status_key, PumpStatus, t_s=now, step=self.k, state="stopped", rate_ml_per_h=0.0,
                          delivered_mg_per_s=0.0, infused_ml=float(self.core.infused_ml[0]),
                          infused_mg=float(self.core.infused_mg[0]),
                          remaining_ml=float(max(self.core.remaining_ml[0], 0.0)), bolus_remaining_ml=0.0,
                          lease_holder=self.gate.lease_holder if self.gate.lease_valid(now) else "",
                          alarms=sorted(self.active_conditions()), drug=self.cfg.drug.drug,
                          concentration_mg_per_ml=self.cfg.drug.concentration_mg_per_ml)

    def _on_fault(self, key: str, f: FaultInjection) -> None:
        if f.fault == "occlusion":
            self.core.occluded[:] = f.active
            self._alarm("occlusion", "occlusion: no flow" if f.active else "occlusion cleared", f.active)
        elif f.fault == "syringe-empty" and f.active:
            self.core.remaining_ml[:] = 0.0
        else:
            return  # a monitor's fault, or clearing an empty syringe (nothing to undo)
        self.node.publish(keys.case_events(self.cfg.room, self.cfg.dev_id, "pump"), CaseEvent, t_s=self.now_s(),
                          step=self.k, kind="fault-injection", detail=f.fault, value=1.0 if f.active else 0.0,
                          text=f"simulated fault {f.fault} {'injected into' if f.active else 'cleared on'} "
                               f"pump {self.cfg.dev_id} by {f.source}")

    def _on_command(self, key: str, cmd: PumpCommand) -> None:
        now = self.now_s()
        if self.case_ended_at is not None:  # answered (every command is), never acted on
            self.node.publish(self.answer_key, PumpAnswer, command_source=cmd.controller_id, command_seq=cmd.seq,
                              t_s=now, step=cmd.step, accepted=False, applied_rate_ml_per_h=0.0,
                              reason=CASE_ENDED_REASON)
            return
        if self.cfg.clock == "sim" and cmd.step < self.k:
            la = self.last_answer
            if (self.last_status is not None and la is not None and cmd.step == self.k - 1
                    and (cmd.controller_id, cmd.seq) == (la["command_source"], la["command_seq"])):
                # the command that delivered this step, re-sent: re-send its outcome, change nothing
                self.node.publish(self.status_key, PumpStatus, **self.last_status)
                self.node.publish(self.answer_key, PumpAnswer, **la)
                return
            why = f"stale command: step {cmd.step} already delivered (the pump is at step {self.k})"
            self.refusal_log("stale-step", logging.WARNING, "refused command %d from %s: %s", cmd.seq,
                             cmd.controller_id[:64], why)
            self.node.publish(self.answer_key, PumpAnswer, command_source=cmd.controller_id, command_seq=cmd.seq,
                              t_s=now, step=cmd.step, accepted=False,
                              applied_rate_ml_per_h=float(self.core.rate_ml_per_h[0]), reason=why)
            return
        # its age in case seconds (the pump's --speed times the wall age), the clock of ttl_s, watchdog, lease
        # and hold alike; negative: stamped in the future (refused beyond 1 case second)
        age = (now_us() - cmd.stamp_us) / 1e6 * self.cfg.speed
        dec = self.gate.check_command(cmd, age_s=0.0 if self.cfg.clock == "sim" else age, now_s=now,
                                      step_ok=self.cfg.clock != "sim" or cmd.step == self.k,
                                      pending_bolus_ml=float(self.core.bolus_remaining_ml[0]),
                                      token_alive=cmd.controller_id in self.alive_controllers)
        if dec.accepted:
            self.supervised = self.supervised or cmd.action != "release"
            self.last_valid_s = now
            self.holder_present = True
            self.watchdog.restore(now, cmd.controller_id)  # only the lease holder's commands are accepted
            if cmd.action == "rate":
                self.core.set_rate(np.array([cmd.rate_ml_per_h]))
            elif cmd.action == "bolus":
                self.core.bolus(np.array([cmd.bolus_ml]))
            elif cmd.action == "stop":
                self.core.set_rate(np.array([0.0]))
                self.core.bolus_remaining_ml[:] = 0.0
            elif cmd.action == "release":
                # handing back control stops the infusion: nothing runs unsupervised
                self.core.set_rate(np.array([0.0]))
                self.core.bolus_remaining_ml[:] = 0.0
                self.supervised = False
            self.held_rate = float(self.core.rate_ml_per_h[0])
        else:
            self.refusal_log(dec.alarm or "refused", logging.WARNING, "refused command %d from %s: %s", cmd.seq,
                             cmd.controller_id[:64], dec.reason)
        applied = float(self.core.rate_ml_per_h[0])
        answer: dict[str, Any] = dict(command_source=cmd.controller_id, command_seq=cmd.seq, t_s=now,
                      step=cmd.step, accepted=dec.accepted,
                      applied_rate_ml_per_h=applied, reason=dec.reason)
        # lockstep: its sender's command for this step (accepted, or refused only for what it asks, e.g. at
        # the dose limit) advances the pump one step; a forged, lease-less or stale one does not. The status
        # goes out first: it is what the patient waits for
        if self.cfg.clock == "sim" and cmd.step == self.k and dec.attributed:
            self.last_answer = answer
            self._deliver()
        self._publish_alarms()  # latched: a flood of refused commands raises one alarm
        self.node.publish(self.answer_key, PumpAnswer, **answer)

    def _on_undecodable(self, key: str, payload: bytes, err: MessageError) -> None:
        """A command that failed to decode is answered (refused, with the decoder's reason) whenever its
        controller_id and seq can be read: its sender learns why, and nothing is acted on."""
        ident = command_identity(payload)
        if ident is None:
            return  # nobody to answer: logged (rate-limited) by the subscription
        controller, seq = ident
        why = f"undecodable command: {err.reason}"
        self.gate.alarms.occur("command-malformed", PRIORITY["command-malformed"], why, self.now_s())
        self._publish_alarms()
        self.node.publish(self.answer_key, PumpAnswer, command_source=controller, command_seq=seq, t_s=self.now_s(),
                          step=-1, accepted=False, applied_rate_ml_per_h=float(self.core.rate_ml_per_h[0]),
                          reason=why[:2000])

    # -- delivery -------------------------------------------------------------------------------
    def _publish_alarms(self) -> None:
        """Publish what the gate's and watchdog's latch raised, escalated or cleared since the last call."""
        for c in self.gate.alarms.drain():
            self.node.raise_alarm(f"{self.cfg.dev_id}.{c.condition}", c.priority, c.condition,
                                  c.text if c.count == 1 else f"{c.text} ({c.count} occurrences)", c.t_s, c.active)

    def active_conditions(self) -> set[str]:
        """The device's own alarm conditions and the gate's and watchdog's latched ones."""
        return self.active_alarms | set(self.gate.alarms.active)

    def _alarm(self, condition: str, text: str, active: bool, transient: bool = False) -> None:
        if active and not transient and condition in self.active_alarms:
            return
        if not active and condition not in self.active_alarms and not transient:
            return
        if not transient:
            (self.active_alarms.add if active else self.active_alarms.discard)(condition)
        self.node.raise_alarm(f"{self.cfg.dev_id}.{condition}", PRIORITY.get(condition, "medium"),
                              condition, text, self.now_s(), active)

    def _supervise(self) -> None:
        now = self.now_s()
        before = self.watchdog.state
        state = self.watchdog.update(now, self.last_valid_s, self.holder_present, self.supervised,
                                     holder=self.gate.lease_holder)
        if state == "safe-hold" and before != "safe-hold":  # the watchdog raised controller-silent (high)
            self.core.bolus_remaining_ml[:] = 0.0
            self.core.set_rate(np.array([min(self.held_rate, self.cfg.drug.max_rate_ml_per_h)]))
        elif (state == "fallback" and not self.gate.dose_limited
              and self.core.rate_ml_per_h[0] != self.cfg.safety.fallback_rate_ml_per_h):
            log.warning("watchdog: fallback rate %.1f mL/h", self.cfg.safety.fallback_rate_ml_per_h)
            self.core.set_rate(np.array([self.cfg.safety.fallback_rate_ml_per_h]))
            self.gate.expire(now)  # the silent controller loses the lease; its standby may take over
        self._publish_alarms()

    def _deliver(self) -> None:
        now = self.now_s()
        mg = float(self.core.step(self.cfg.dt_s)[0])
        rate = mg / self.cfg.dt_s
        self.history.append(rate)
        if not self.gate.record_delivery(now, mg):  # latches dose-limit (high) until the hour has room
            self.core.set_rate(np.array([0.0]))
            self.core.bolus_remaining_ml[:] = 0.0
        if self.core.syringe_empty[0]:
            self._alarm("syringe-empty", "syringe empty", True)
        conditions = self.active_conditions()
        if self.watchdog.state in ("safe-hold", "fallback"):
            state = self.watchdog.state
        elif conditions & {"occlusion", "syringe-empty", "dose-limit"}:
            state = "alarm"
        else:
            state = "infusing" if rate > 0 else "idle"
        core = self.core
        self.last_status = dict(
            t_s=now, step=self.k, state=state,  # the delivery period it reports (both clocks)
            rate_ml_per_h=core.rate_ml_per_h.item(0), delivered_mg_per_s=rate,
            infused_ml=core.infused_ml.item(0), infused_mg=core.infused_mg.item(0),
            remaining_ml=float(max(core.remaining_ml.item(0), 0.0)),
            bolus_remaining_ml=core.bolus_remaining_ml.item(0),
            lease_holder=self.gate.lease_holder if self.gate.lease_valid(now) else "", alarms=sorted(conditions),
            drug=self.cfg.drug.drug, concentration_mg_per_ml=self.cfg.drug.concentration_mg_per_ml)
        self.k += 1
        # lockstep: put at once, the patient waits on it (wall clock: after the tick, not under the node lock)
        self.node.publish(self.status_key, PumpStatus, now=self.cfg.clock == "sim", **self.last_status)
        self._publish_alarms()  # after the status the loop waits on

    def tick(self) -> float:
        if self.case_ended_at is not None:
            left = self.case_ended_at + END_LINGER_S - time.monotonic()
            if left <= 0:
                self.node.stop.set()
            return max(0.0, min(left, 0.2))
        if self.cfg.clock == "sim":
            return 0.2
        self._supervise()
        self._deliver()
        period = self.cfg.dt_s / self.cfg.speed
        return max(0.0, self.t0 + self.k * period - time.monotonic())

    def run(self) -> None:
        """Deliver until SIGINT/SIGTERM (the caller closes the node: `with PumpNode(...)`)."""
        self.node.run_until_stopped(self.tick)


def main(cfg: PumpNodeConfig) -> None:
    with PumpNode(cfg) as pump:
        pump.run()
