"""Fault-injection system tests: real processes killed with SIGKILL and restarted, on real Zenoh.

Wall clock at speed 5 (one BIS sample per 0.2 s). The pump's watchdog is 5 s of case time and it
holds the last rate for 5 s before its fallback (stop). Every case is recorded and checked.
"""
from __future__ import annotations

import functools
import json
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from conftest import wait_for

from mcps.core import keys
from mcps.core.messages import PumpCommand, encode, now_us
from recorder.reading import load

pytestmark = pytest.mark.faults

SPEED = "5"
WATCHDOG_S, HOLD_S = 5.0, 5.0
MAX_RATE = 1200.0


class Stack:
    """One room's processes plus a subscriber that keeps the latest messages of interest."""

    def __init__(self, procs, hub, tmp_path) -> None:
        self.procs, self.session, self.tmp = procs, hub[1], tmp_path
        self.mcap = tmp_path / "case.mcap"
        self.status: list[dict] = []
        self.states: list[dict] = []
        self.alarms: list[dict] = []
        self.answers: list[dict] = []
        self.patient: list[dict] = []
        self._subs = [
            self.session.declare_subscriber(keys.patient_state("or1", "patient1"), lambda s: self.patient.append(json.loads(s.payload.to_bytes()))),
            self.session.declare_subscriber(keys.pump_status("or1", "pump1"), lambda s: self.status.append(json.loads(s.payload.to_bytes()))),
            self.session.declare_subscriber(keys.any_of("or1", "controller", "state"), lambda s: self.states.append(json.loads(s.payload.to_bytes()))),
            self.session.declare_subscriber("mcps/or1/*/*/alarm", lambda s: self.alarms.append(json.loads(s.payload.to_bytes()))),
            self.session.declare_subscriber(keys.pump_answer("or1", "pump1"), lambda s: self.answers.append(json.loads(s.payload.to_bytes()))),
        ]
        self.args = {
            "recorder": ["record", "--out", str(self.mcap)],
            "monitor": ["monitor", "--clock", "wall", "--await-recorder"],
            "pump": ["pump", "--clock", "wall", "--speed", SPEED, "--watchdog-s", str(WATCHDOG_S), "--hold-s", str(HOLD_S),
                     "--lease-s", "5", "--standby-controller", "controller2", "--await-recorder"],
            "controller": ["controller", "--clock", "wall", "--await-recorder"],
            "patient": ["patient", "--clock", "wall", "--speed", SPEED, "--duration-min", "600", "--await-recorder"],
        }

    def start(self, name: str, *extra: str):
        # at INFO level: a failure's report then shows what each device found, chose and waited for
        return self.procs.start(name, *self.args[name], "--verbose", *extra)

    def up(self) -> None:
        self.start("recorder")
        for name in ("monitor", "pump", "controller", "patient"):
            self.start(name)
        self.wait_closed_loop()

    def wait_maintenance(self, settle_case_s: float = 30.0) -> None:
        """BIS below 55 and some case time more, so the infusion rate is in its maintenance regime."""
        wait_for(lambda: any(s["input_bis"] < 55 for s in self.states[-5:]), what="induction", timeout_s=120)
        self.run_for(settle_case_s)

    def run_for(self, case_s: float, timeout_s: float = 60.0) -> None:
        """Wait until the pump has reported `case_s` more of case time (its status is the case's clock)."""
        wait_for(lambda: self.status, what="a pump status", timeout_s=timeout_s)
        t0 = self.status[-1]["t_s"]
        wait_for(lambda: self.status[-1]["t_s"] >= t0 + case_s, what=f"{case_s} s more of case time",
                 timeout_s=timeout_s)

    def wait_closed_loop(self, n: int = 10, who: str = "controller1") -> None:
        start = len(self.states)
        wait_for(lambda: sum(1 for s in self.states[start:] if s["mode"] == "closed-loop" and s["source"] == who) >= n,
                 what=f"{who} in closed loop", timeout_s=90)

    def alarm(self, condition: str, active: bool = True, since: int = 0):
        return [a for a in self.alarms[since:] if a["condition"] == condition and a["active"] == active]

    def finish(self, complete: bool = True, foreign: tuple[str, ...] = (),
               forged: tuple[tuple[str, str], ...] = ()) -> object:
        """Stop everything; unless the recorder itself was the fault, check the recording lost nothing.
        `foreign`: sources whose numbering is their own business; `forged`: (key, source) pairs a test put
        under another's id."""
        for s in self._subs:
            s.undeclare()
        for name in ("patient", "controller", "controller2", "monitor", "pump", "recorder"):
            if name in self.procs.procs:
                self.procs.stop(name)
        rec = load(self.mcap) if self.mcap.exists() else None
        if complete:
            assert rec is not None and rec.complete
            events = [json.loads(m.data) for m in rec.of_type("RecorderEvent")]
            lost = [e for e in events if e["kind"] == "gap" and e["missing_count"] > 0
                    and not any(e["detail"].endswith(f" of {src}") for src in foreign)
                    and not any(e["key"] == k and e["detail"].endswith(f" of {src}") for k, src in forged)]
            assert lost == [], [(e['key'], e['detail']) for e in lost]  # a restarted publisher counts from 0 again: marked, nothing missing
        return rec

    def check_limits(self) -> None:
        assert self.status, "no pump status seen"
        assert max(s["rate_ml_per_h"] for s in self.status) <= MAX_RATE
        assert max(s["delivered_mg_per_s"] for s in self.status) <= MAX_RATE * 10 / 3600 + 1e-9


@pytest.fixture
def stack(procs, hub, tmp_path):
    st = Stack(procs, hub, tmp_path)
    yield st


def recorded_alarms(rec, condition: str) -> list[dict]:
    return [json.loads(m.data) for m in rec.of_type("Alarm") if json.loads(m.data)["condition"] == condition]


def test_controller_killed_pump_goes_safe_then_loop_recovers(stack):
    stack.up()
    stack.run_for(10.0)
    last_rate = stack.status[-1]["rate_ml_per_h"]
    model_ce_before = [s for s in stack.states if s["source"] == "controller1"][-1]["model_ce_ug_per_ml"]
    n0, ns0 = len(stack.status), len(stack.states)
    stack.procs.kill9("controller")
    wait_for(lambda: any(s["state"] == "safe-hold" for s in stack.status[n0:]), what="pump safe-hold", timeout_s=30)
    held = next(s for s in stack.status[n0:] if s["state"] == "safe-hold")
    # on the pump's own case clock: its last accepted command from the dead controller, then at most the
    # watchdog time and one delivery step (1 s) unsupervised
    last_cmd_t = max(a["t_s"] for a in stack.answers if a["accepted"] and a["command_source"] == "controller1")
    assert held["t_s"] - last_cmd_t <= WATCHDOG_S + 1.0
    assert held["rate_ml_per_h"] <= last_rate + 1e-9
    assert stack.alarm("controller-silent") and stack.alarm("controller-silent")[0]["priority"] == "high"
    wait_for(lambda: any(s["state"] == "fallback" for s in stack.status[n0:]), what="pump fallback", timeout_s=30)
    fb = next(s for s in stack.status[n0:] if s["state"] == "fallback")
    assert fb["rate_ml_per_h"] == 0.0 and fb["t_s"] - held["t_s"] <= HOLD_S + 1.0
    n1 = len(stack.status)
    stack.start("controller")
    # its lease again: the rate it asks may be 0 (idle) while the model's Ce is above target
    wait_for(lambda: any(s["lease_holder"] == "controller1" for s in stack.status[n1:]),
             what="the restarted controller to take the pump again", timeout_s=60)
    assert "rebuilt the internal model" in stack.procs.log("controller")
    # rebuilt from the pump's history, not a fresh (empty) model that would start a new induction
    first = next(s for s in stack.states[ns0:] if s["source"] == "controller1")
    assert first["model_ce_ug_per_ml"] > 0.5 * model_ce_before > 0
    stack.check_limits()
    rec = stack.finish()
    assert recorded_alarms(rec, "controller-silent")


def test_pump_killed_and_restarted_is_picked_up(stack):
    stack.up()
    stack.procs.kill9("pump")
    wait_for(lambda: stack.alarm("pump-absent"), what="pump-absent alarm", timeout_s=30)
    n = len(stack.status)
    stack.start("pump")
    wait_for(lambda: sum(1 for s in stack.status[n:] if s["lease_holder"] == "controller1") >= 5,
             what="commands to the restarted pump", timeout_s=60)
    stack.check_limits()
    rec = stack.finish()
    assert recorded_alarms(rec, "pump-absent")


def test_monitor_killed_controller_falls_back_open_loop_and_returns(stack):
    stack.up()
    n = len(stack.states)
    stack.procs.kill9("monitor")
    wait_for(lambda: any(s["mode"] == "fallback" for s in stack.states[n:]), what="open-loop fallback", timeout_s=30)
    wait_for(lambda: stack.alarm("bis-invalid") or stack.alarm("bis-absent"), what="BIS alarm", timeout_s=30)
    stack.run_for(2.0 * WATCHDOG_S)  # twice the pump's watchdog time without BIS
    assert not any(s["state"] in ("safe-hold", "fallback") for s in stack.status[-20:])  # still supervised
    stack.start("monitor")
    stack.wait_closed_loop(5)
    stack.check_limits()
    rec = stack.finish()
    assert recorded_alarms(rec, "bis-invalid") or recorded_alarms(rec, "bis-absent")


def test_patient_killed_and_restarted_resumes_from_pump_history(stack):
    stack.up()
    stack.run_for(10.0)
    stack.procs.kill9("patient")
    before = stack.patient[-1]
    n, npat = len(stack.states), len(stack.patient)
    wait_for(lambda: any(s["mode"] == "fallback" for s in stack.states[n:]), what="fallback without BIS", timeout_s=30)
    stack.start("patient")
    stack.wait_closed_loop(5)
    assert "resumed the case at step" in stack.procs.log("patient")
    after = stack.patient[npat]
    # the same patient, carrying the drug the pump delivered, not a fresh drug-free one
    assert after["step"] > before["step"] and after["ce_ug_per_ml"] > 0.5 * before["ce_ug_per_ml"] > 0
    stack.check_limits()
    rec = stack.finish()
    assert recorded_alarms(rec, "bis-invalid")


def test_recorder_killed_and_restarted_marks_its_gap(stack, tmp_path):
    stack.up()
    stack.run_for(5.0)
    stack.procs.kill9("recorder")
    stack.run_for(5.0)  # messages the first recorder misses
    second = tmp_path / "second.mcap"
    stack.procs.start("recorder2", "record", "--out", str(second))
    wait_for(lambda: second.exists() and second.stat().st_size > 2000, what="second recording", timeout_s=60)
    stack.run_for(10.0)
    stack.procs.stop("recorder2")
    stack.finish(complete=False)
    first = load(stack.mcap)
    assert not first.complete and len(first.messages) > 50
    rec2 = load(second)
    gaps = [json.loads(m.data) for m in rec2.of_type("RecorderEvent") if json.loads(m.data)["kind"] == "gap"]
    gap_keys = {g["key"] for g in gaps}
    assert keys.bis("or1", "monitor1") in gap_keys and keys.pump_status("or1", "pump1") in gap_keys
    # the two files together: each key's sequence is complete apart from the marked gap
    for key in (keys.bis("or1", "monitor1"), keys.pump_status("or1", "pump1")):
        s1 = sorted(m.sequence for m in first.messages if m.topic == key)
        s2 = sorted(m.sequence for m in rec2.messages if m.topic == key)
        g = next(g for g in gaps if g["key"] == key)
        assert s1 == list(range(len(s1)))
        assert s2 == list(range(s2[0], s2[0] + len(s2)))
        assert g["missing_from_seq"] == 0 and g["missing_count"] == s2[0]


def _rogue_command(session, **over: Any) -> None:
    fields: dict[str, Any] = dict(seq=10**9, stamp_us=now_us(), controller_id="controller1", t_s=0.0, step=-1, action="rate",
                  rate_ml_per_h=100.0, ttl_s=5.0)
    fields.update(over)
    fields["source"] = fields["controller_id"]  # the pump refuses a source that is not its controller_id
    session.put(keys.pump_command("or1", "pump1"), encode(PumpCommand(**fields)))


def test_out_of_limit_stale_and_unleased_commands_are_refused(stack):
    stack.up()
    n = len(stack.answers)
    s = stack.session
    token = s.liveliness().declare_token(keys.alive("or1", "controller", "intruder"))  # a controller, leaseless

    def seen_with_its_token(seq: int) -> bool:  # until the pump has the token, it refuses the intruder for that
        _rogue_command(s, controller_id="intruder", rate_ml_per_h=100.0, seq=seq)  # no lease
        a = wait_for(lambda: next((a for a in stack.answers[n:] if a["command_source"] == "intruder"
                                   and a["command_seq"] == seq), None), what=f"the answer to the intruder's {seq}")
        return "has no liveliness token" not in a["reason"]
    seqs = iter(range(10**9, 10**9 + 200))
    wait_for(lambda: seen_with_its_token(next(seqs)), what="the pump seeing the intruder's token")
    _rogue_command(s, rate_ml_per_h=5000.0, seq=2 * 10**9)                           # above the drug library
    _rogue_command(s, stamp_us=now_us() - 60 * 10**6, seq=3 * 10**9)         # stale
    wait_for(lambda: sum(1 for a in stack.answers[n:] if not a["accepted"]) >= 3, what="three refusals", timeout_s=20)
    refused = [a for a in stack.answers[n:] if not a["accepted"]]
    reasons = " | ".join(a["reason"] for a in refused)
    assert "lease held by controller1" in reasons and "exceeds the drug library maximum" in reasons and "stale" in reasons
    for cond in ("command-without-lease", "rate-limit", "stale-command"):
        wait_for(functools.partial(stack.alarm, cond), what=f"alarm {cond}", timeout_s=10)
    stack.run_for(2.5)  # the pump keeps delivering within its limits after the refusals
    stack.check_limits()
    token.undeclare()
    # the rogue's made-up sequence numbers, its own and under the holder's id, are its own business
    rec = stack.finish(foreign=("intruder",), forged=((keys.pump_command("or1", "pump1"), "controller1"),))
    assert any(not json.loads(m.data)["accepted"] for m in rec.of_type("PumpAnswer"))
    assert recorded_alarms(rec, "rate-limit")


def test_electrode_off_falls_back_and_returns(stack):
    stack.up()
    net = ["--connect", f"tcp/127.0.0.1:{stack.procs.hub_port}"]
    n = len(stack.states)
    subprocess.run([sys.executable, "-m", "mcps", "cmd", "fault", "monitor/monitor1", "electrode-off", "on", *net], check=True)
    wait_for(lambda: any(s["mode"] == "fallback" for s in stack.states[n:]), what="fallback", timeout_s=30)
    fb = [s for s in stack.states[n:] if s["mode"] == "fallback"]
    assert all(not s["input_bis_valid"] for s in fb)
    assert all(s["requested_rate_mg_per_s"] <= MAX_RATE * 10 / 3600 for s in fb)
    wait_for(lambda: stack.alarm("bis-invalid"), what="BIS alarm", timeout_s=10)
    subprocess.run([sys.executable, "-m", "mcps", "cmd", "fault", "monitor/monitor1", "electrode-off", "off", *net], check=True)
    stack.wait_closed_loop(5)
    wait_for(lambda: stack.alarm("bis-invalid", active=False), what="alarm cleared", timeout_s=10)
    alarm_id = stack.alarm("bis-invalid")[0]["alarm_id"]
    subprocess.run([sys.executable, "-m", "mcps", "cmd", "ack-alarm", alarm_id, *net], check=True)
    stack.finish()


def test_standby_controller_takes_over_bumplessly(stack):
    stack.up()
    stack.wait_maintenance()
    stack.procs.start("controller2", *stack.args["controller"], "--id", "controller2")
    wait_for(lambda: sum(1 for s in stack.states if s["source"] == "controller2" and s["mode"] == "standby") >= 10,
             what="controller2 standing by", timeout_s=60)
    stack.run_for(5.0)
    c1 = [s for s in stack.states if s["source"] == "controller1"]
    before = np.median([s["requested_rate_mg_per_s"] for s in c1[-10:]])
    n = len(stack.states)
    stack.procs.kill9("controller")
    wait_for(lambda: any(s["source"] == "controller2" and s["mode"] != "standby" for s in stack.states[n:]),
             what="takeover", timeout_s=30)
    wait_for(lambda: any(s["lease_holder"] == "controller2" for s in stack.status), what="lease to controller2", timeout_s=30)
    first = next(s for s in stack.states[n:] if s["source"] == "controller2" and s["mode"] != "standby")
    last = [s for s in stack.states if s["source"] == "controller1"][-1]  # the original's last command
    assert before > 0
    assert abs(first["requested_rate_mg_per_s"] - last["requested_rate_mg_per_s"]) <= 0.10 * last["requested_rate_mg_per_s"]
    stack.check_limits()
    stack.finish()


def test_algorithm_hot_swap_is_bumpless(stack):
    stack.up()
    stack.wait_maintenance()
    before = np.median([s["requested_rate_mg_per_s"] for s in stack.states[-10:]])
    net = ["--connect", f"tcp/127.0.0.1:{stack.procs.hub_port}"]
    n = len(stack.states)
    subprocess.run([sys.executable, "-m", "mcps", "cmd", "switch-algorithm", "pid", *net], check=True)
    wait_for(lambda: any(s["algorithm"] == "pid" for s in stack.states[n:]), what="the switch", timeout_s=30)
    i = next(i for i, s in enumerate(stack.states) if i >= n and s["algorithm"] == "pid")
    first, last = stack.states[i], stack.states[i - 1]  # no jump between the two consecutive commands
    assert last["algorithm"] == "model-based" and before > 0
    assert abs(first["requested_rate_mg_per_s"] - last["requested_rate_mg_per_s"]) <= 0.10 * last["requested_rate_mg_per_s"]
    stack.check_limits()
    stack.finish()
