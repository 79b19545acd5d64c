"""The pump's safety paths at node level: a real `mcps pump` process on the lockstep clock, commanded
over Zenoh by the test acting as the controller, faults injected with FaultInjection messages.

On the sim clock the lease holder's command for step k advances the pump exactly one step, so each
test walks the pump through its steps one command at a time and reads what it answered and reported.
"""
from __future__ import annotations

import itertools
import json
from typing import Any, Literal

import msgspec
import pytest
from conftest import Inbox, wait_alive

from mcps.core import keys
from mcps.core.messages import Alarm, FaultInjection, PumpAnswer, PumpCommand, PumpStatus, encode, now_us

ROOM, PUMP, CTL = "or1", "pump1", "ctl1"
Action = Literal["rate", "bolus", "stop", "release"]
Fault = Literal["electrode-off", "artefact", "occlusion", "syringe-empty"]
MAX_RATE = 1200.0  # mL/h of 10 mg/mL: 10/3 mg/s


class PumpDriver:
    """The test's side of one pump: commands for its current step, its answers, statuses and alarms."""

    def __init__(self, procs: Any, hub: Any, *pump_args: str) -> None:
        self.session = hub[1]
        self.answers = Inbox(self.session, keys.pump_answer(ROOM, PUMP), PumpAnswer)
        self.status = Inbox(self.session, keys.pump_status(ROOM, PUMP), PumpStatus)
        self.alarms = Inbox(self.session, keys.alarm(ROOM, "pump", PUMP), Alarm)
        self.seq = itertools.count(1)
        self.k = 0
        self.token = self.session.liveliness().declare_token(keys.alive(ROOM, "controller", CTL))  # its controller
        proc = procs.start("pump", "pump", "--clock", "sim", *pump_args)
        wait_alive(self.session, keys.alive(ROOM, "pump", PUMP), proc=proc)

    def command(self, action: Action = "rate", step: int | None = None, seq: int | None = None, **fields: Any) -> int:
        """Put a command (for the current step unless `step`); returns its sequence number."""
        seq = next(self.seq) if seq is None else seq
        step = self.k if step is None else step
        msg = PumpCommand(source=CTL, seq=seq, stamp_us=now_us(), controller_id=CTL, t_s=float(step), step=step,
                          action=action, **fields)
        self.session.put(keys.pump_command(ROOM, PUMP), encode(msg))
        return seq

    def step(self, action: Action = "rate", **fields: Any) -> tuple[PumpAnswer, PumpStatus]:
        """Command step k; returns the pump's answer and its status for step k (the step was delivered)."""
        n_a, n_s = len(self.answers), len(self.status)
        seq = self.command(action, **fields)
        answer = self.answers.wait(lambda a: a.command_seq == seq, since=n_a, what=f"the answer to command {seq}")
        status = self.status.wait(lambda s: s.step == self.k, since=n_s, what=f"the status of step {self.k}")
        self.k += 1
        return answer, status

    def fault(self, fault: Fault, active: bool) -> None:
        self.session.put(keys.fault(ROOM, "pump", PUMP),
                         encode(FaultInjection(source="test", seq=0, stamp_us=now_us(), fault=fault, active=active)))

    def alarm(self, condition: str, active: bool = True, since: int = 0) -> Alarm:
        return self.alarms.wait(lambda a: a.condition == condition and a.active == active, since=since,
                                what=f"alarm {condition} {'on' if active else 'off'}")

    def close(self) -> None:
        for inbox in (self.answers, self.status, self.alarms):
            inbox.close()


@pytest.fixture
def pump_factory(procs, hub):
    made: list[PumpDriver] = []

    def make(*args: str) -> PumpDriver:
        d = PumpDriver(procs, hub, *args)
        made.append(d)
        return d
    yield make
    for d in made:
        d.close()


def _same_but_stamp(a: PumpStatus, b: PumpStatus) -> bool:
    fa = {f: getattr(a, f) for f in a.__struct_fields__ if f not in ("seq", "stamp_us")}
    fb = {f: getattr(b, f) for f in b.__struct_fields__ if f not in ("seq", "stamp_us")}
    return fa == fb


def test_a_re_sent_command_gets_the_same_status_and_changes_nothing(pump_factory):
    p = pump_factory()
    a0, s0 = p.step(rate_ml_per_h=600.0)
    assert a0.accepted and s0.step == 0 and s0.delivered_mg_per_s == pytest.approx(600.0 * 10 / 3600)
    assert s0.lease_holder == CTL and s0.state == "infusing"
    n_s, n_a = len(p.status), len(p.answers)
    p.command(rate_ml_per_h=900.0, step=0, seq=1)  # the same step re-sent (the controller saw no status)
    again = p.status.wait(lambda s: s.seq > s0.seq, since=n_s, what="the re-sent status")
    assert _same_but_stamp(again, s0) and again.seq == s0.seq + 1  # the same outcome, numbered anew
    a1, s1 = p.step(rate_ml_per_h=300.0)
    assert a1.accepted and s1.step == 1 and s1.delivered_mg_per_s == pytest.approx(300.0 * 10 / 3600)
    # every command gets an answer: the re-sent one its first answer again (same outcome), then step 1's
    assert [a.command_seq for a in p.answers.items[n_a:]] == [a0.command_seq, a1.command_seq]
    assert _same_but_stamp(p.answers.items[n_a], a0)
    assert s1.infused_mg == pytest.approx(s0.infused_mg + 300.0 * 10 / 3600)  # its 900 mL/h never applied


def test_a_command_for_another_step_is_refused_and_does_not_advance_the_pump(pump_factory):
    p = pump_factory()
    p.step(rate_ml_per_h=600.0)
    n_a, n_s = len(p.answers), len(p.status)
    p.command(rate_ml_per_h=600.0, step=5)
    refused = p.answers.wait(lambda a: True, since=n_a, what="the answer to a command for step 5")
    assert not refused.accepted and "another step" in refused.reason
    assert p.alarm("stale-command").priority == "medium"
    a, s = p.step(rate_ml_per_h=600.0)
    assert a.accepted and s.step == 1
    assert [st.step for st in p.status.items[n_s:]] == [1]  # the refused command delivered nothing


def test_a_command_that_fails_to_decode_is_answered_with_the_reason_and_changes_nothing(pump_factory):
    p = pump_factory()
    a0, s0 = p.step(rate_ml_per_h=600.0)
    n_a, n_s = len(p.answers), len(p.status)
    good = msgspec.to_builtins(PumpCommand(source=CTL, seq=50, stamp_us=now_us(), controller_id=CTL, t_s=1.0,
                                           step=1, action="rate", rate_ml_per_h=1200.0))
    bad = {
        50: {**good, "schema": "PumpCommand/v99"},  # a schema version this pump does not speak
        51: {**good, "seq": 51, "stamp_us": float(good["stamp_us"])},  # a float stamp
        52: {**good, "seq": 52, "rate_ml_per_h": -5.0},  # out of range
        53: {**good, "seq": 53, "colour": "red"},  # an unknown field
        55: {**{k: v for k, v in good.items() if k != "stamp_us"}, "seq": 55, "schema": "mcps.PumpCommand/1",
             "stamp_ns": good["stamp_us"] * 1000},  # as a controller of schema version 1 sends it
    }
    for payload in bad.values():
        p.session.put(keys.pump_command(ROOM, PUMP), json.dumps(payload).encode())
    p.session.put(keys.pump_command(ROOM, PUMP), b'{"seq": 54, "controller_id": "bad id!"}')  # nobody to answer
    answers = [p.answers.wait(lambda a, q=seq: a.command_seq == q, since=n_a, what=f"the answer to {seq}")
               for seq in bad]
    assert all(not a.accepted and a.command_source == CTL and a.reason.startswith("undecodable command: ")
               for a in answers)
    assert "PumpCommand/v99" in answers[0].reason and "stamp_us" in answers[1].reason
    assert "rate_ml_per_h" in answers[2].reason and "colour" in answers[3].reason
    assert answers[4].reason == ("undecodable command: mcps.PumpCommand/1 is an older version of PumpCommand: "
                                 "this system speaks mcps.PumpCommand/2 (PROTOCOL.md, Schema versions)")
    assert p.alarm("command-malformed").priority == "medium"
    a1, s1 = p.step(rate_ml_per_h=300.0)  # the pump went on at the holder's rate: nothing refused was acted on
    assert a1.accepted and s1.step == 1 and s1.delivered_mg_per_s == pytest.approx(300.0 * 10 / 3600)
    assert [s.step for s in p.status.items[n_s:]] == [1]
    assert all(a.command_seq != 54 for a in p.answers.items)


def test_occlusion_stops_the_flow_with_a_high_alarm_until_cleared(pump_factory):
    p = pump_factory()
    _, s0 = p.step(rate_ml_per_h=MAX_RATE)
    assert s0.delivered_mg_per_s == pytest.approx(10 / 3)
    p.fault("occlusion", True)
    assert p.alarm("occlusion").priority == "high"
    a, s1 = p.step(rate_ml_per_h=MAX_RATE)
    assert a.accepted  # the command is fine: the line is blocked
    assert s1.delivered_mg_per_s == 0.0 and s1.infused_mg == s0.infused_mg
    assert s1.state == "alarm" and "occlusion" in s1.alarms
    n = len(p.alarms)
    p.fault("occlusion", False)
    p.alarm("occlusion", active=False, since=n)
    _, s2 = p.step(rate_ml_per_h=MAX_RATE)
    assert s2.delivered_mg_per_s == pytest.approx(10 / 3) and s2.state == "infusing" and s2.alarms == []


def test_a_syringe_running_empty_delivers_exactly_its_volume_then_nothing(pump_factory):
    p = pump_factory("--syringe-ml", "1.0")
    statuses = []
    for _ in range(6):  # 1 mL at 1/3 mL per step: empty during the third or fourth step
        statuses.append(p.step(rate_ml_per_h=MAX_RATE)[1])
        if "syringe-empty" in statuses[-1].alarms:
            break
    last = statuses[-1]
    assert "syringe-empty" in last.alarms and last.state == "alarm" and len(statuses) <= 4
    assert last.infused_ml == pytest.approx(1.0) and last.infused_mg == pytest.approx(10.0)
    assert last.remaining_ml == 0.0
    assert p.alarm("syringe-empty").priority == "high"
    _, after = p.step(rate_ml_per_h=MAX_RATE)
    assert after.delivered_mg_per_s == 0.0 and after.infused_mg == last.infused_mg


def test_an_injected_empty_syringe_stops_delivery(pump_factory):
    p = pump_factory()
    _, s0 = p.step(rate_ml_per_h=MAX_RATE)
    assert s0.remaining_ml == pytest.approx(500.0 - 1 / 3)
    p.fault("syringe-empty", True)
    # the fault and the next command travel on different keys: it acts on the next step at the latest
    s1 = p.step(rate_ml_per_h=MAX_RATE)[1]
    s = s1 if "syringe-empty" in s1.alarms else p.step(rate_ml_per_h=MAX_RATE)[1]
    assert "syringe-empty" in s.alarms and s.remaining_ml == 0.0 and s.delivered_mg_per_s == 0.0
    assert p.alarm("syringe-empty").priority == "high"


def test_the_hourly_dose_limit_stops_the_infusion_until_the_hour_has_room(pump_factory):
    # one-minute steps: 1200 mL/h of 10 mg/mL is 200 mg a step; the limit 1000 mg in any hour
    p = pump_factory("--dt", "60", "--max-dose-mg-per-h", "1000", "--max-bolus-ml", "30")
    statuses = []
    for _ in range(8):
        a, s = p.step(rate_ml_per_h=MAX_RATE)
        assert a.accepted
        statuses.append(s)
        if "dose-limit" in s.alarms:
            break
    hit = statuses[-1]
    assert "dose-limit" in hit.alarms and hit.state == "alarm" and hit.rate_ml_per_h == 0.0
    assert hit.infused_mg == pytest.approx(1000.0, rel=1e-6)  # stopped on reaching it, never beyond
    assert p.alarm("dose-limit").priority == "high"
    refused, s = p.step(rate_ml_per_h=600.0)
    assert not refused.accepted and "maximum dose per hour" in refused.reason and refused.applied_rate_ml_per_h == 0.0
    assert s.delivered_mg_per_s == 0.0
    bolus, _ = p.step("bolus", bolus_ml=1.0)
    assert not bolus.accepted and "maximum dose per hour" in bolus.reason
    stop, _ = p.step("stop")
    assert stop.accepted  # stopping is always allowed
    # the rolling hour: once the first doses are older than 3600 s there is room again (10 % below the limit)
    for _ in range(60):
        a, s = p.step(rate_ml_per_h=MAX_RATE)
        if a.accepted:
            break
    assert a.accepted and s.delivered_mg_per_s == pytest.approx(10 / 3)
    assert (p.k - 1) * 60.0 > 3600.0  # not before the first doses had left the rolling hour
