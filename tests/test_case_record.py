"""A complete record and an interactive case (real processes, real Zenoh on loopback, real MCAP files).

- The record holds the stimulation (PatientState.stimulation_bis) and the case's clinical events (CaseEvent:
  case start and end, mode changes, the target Ce reaching and leaving its cap, which is also an alarm;
  operator commands and target changes; fault injections).
- A normal end raises no alarm, and the pump and controller end with the patient, in `mcps up` and in a case
  started by hand.
- `mcps up --listen ENDPOINT` is reached by `mcps cmd --connect ENDPOINT`; operator commands are no gaps (seq 0
  starts a publisher), a jump in any publisher's numbering is; nobody to receive a command is an error that says
  what to check.
- A standby puts only its mode changes; every controller event carries its latest sample's time.
- A start-up target outside the clinical range is refused; a case without a recording scores invalid BIS as such.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import Inbox, free_port, wait_alive, wait_for

from controller.node import END_LINGER_S, ControllerNode, ControllerNodeConfig, StartTargetError
from controller.operator import ClinicalLimits
from devices.monitor.model import disturbance_by_name
from mcps.app.sim import CaseConfig, run_case
from mcps.app.up import CaseError, CaseRunner, CaseSpec, hub_endpoint
from mcps.core import keys
from mcps.core.messages import (
    Alarm,
    BisMeasurement,
    CaseEvent,
    ControllerHistory,
    ControllerState,
    FaultInjection,
    OperatorCommand,
    PatientState,
    PumpAnswer,
    PumpCommand,
    PumpStatus,
    RecorderEvent,
    controller_history_chunks,
    encode,
    join_controller_history,
    now_us,
)
from mcps.core.net import Node, ZenohOptions, open_session, replies
from recorder.reading import load
from recorder.writer import Recorder, RecorderConfig

MCPS = [sys.executable, "-m", "mcps"]


def _events(rec, kind: str | None = None) -> list[CaseEvent]:
    return [d.msg for d in rec.typed(CaseEvent) if kind is None or d.msg.kind == kind]


def _raised(rec, condition: str) -> list[Alarm]:
    return [d.msg for d in rec.typed(Alarm) if d.msg.condition == condition and d.msg.active]


def _ends_by_itself(runner: CaseRunner, name: str) -> int:
    """The exit code of a child that ends without being told (within the linger and a margin)."""
    child = next(c for c in runner.children if c.name == name)
    wait_for(lambda: child.proc.poll() is not None, END_LINGER_S + 15.0, f"{name} to end with the case")
    return int(child.proc.returncode)


def test_a_lockstep_case_records_its_events_and_ends_without_alarms(tmp_path):
    """Patient 3 with the Struys profile: the model's target Ce sits at its 10 ug/mL cap from minute ~10.7 (as
    in process); the record says so with an event and an alarm, each raised when it gets there and cleared
    when it leaves, at the very steps the in-process run has it there."""
    minutes = 15.0
    r = CaseRunner(CaseSpec(out_dir=tmp_path, patient=3, duration_min=minutes, disturbance="struys"))
    try:
        r.start()
        r.wait_end(timeout_s=120)
        codes = {name: _ends_by_itself(r, name) for name in ("pump", "controller", "monitor")}
    finally:
        stopped = r.stop()
    assert codes == {"pump": 0, "controller": 0, "monitor": 0} and all(c == 0 for c in stopped), (codes, stopped)
    rec = load(r.mcap_path)
    ref = run_case(CaseConfig(patient_ids=(3,), duration_s=minutes * 60, disturbance="struys"))

    # the stimulation, as the monitor added it: simulation truth in every patient state
    states = {d.msg.step: d.msg for d in rec.typed(PatientState)}
    steps = np.arange(len(ref.t_s))
    np.testing.assert_array_equal([states[int(k)].stimulation_bis for k in steps],
                                  disturbance_by_name("struys").array(ref.t_s))

    # the cap: reached and left where the in-process run's target Ce reaches and leaves it
    at_cap = ref.target_ce_ug_per_ml[:, 0] >= 10.0
    changes = [int(k) for k in np.flatnonzero(np.diff(at_cap.astype(int))) + 1]
    assert changes, "patient 3 with the Struys profile reaches the cap"
    limits = _events(rec, "limit-reached") + _events(rec, "limit-cleared")
    assert sorted((e.step, e.kind) for e in limits) == [
        (k, "limit-reached" if at_cap[k] else "limit-cleared") for k in changes]
    assert all(e.detail == "target-ce-at-cap" and e.value == 10.0 and e.source == "controller1" for e in limits)
    alarms = [d.msg for d in rec.typed(Alarm) if d.msg.condition == "target-ce-at-cap"]
    assert [(a.active, a.priority) for a in alarms] == [(bool(at_cap[k]), "medium") for k in changes]

    # the case's start and end, and the mode the states carry, as events
    start, end = _events(rec, "case-start"), _events(rec, "case-end")
    assert [(e.source, e.step) for e in start] == [("patient1", 0)] and "patient 3" in start[0].text
    assert [(e.source, e.step) for e in end] == [("patient1", int(minutes * 60))]
    modes = [d.msg.mode for d in rec.typed(ControllerState)]
    changed = [m for i, m in enumerate(modes) if i == 0 or m != modes[i - 1]]
    assert [e.detail for e in _events(rec, "mode-change")] == changed

    # a normal end raises no alarm: not bis-absent, not pump-absent (the monitor and pump end with the case)
    after_end = [d.msg for d in rec.typed(Alarm) if d.msg.active and d.rec.log_time >= minutes * 60 * 1e9]
    assert after_end == [] and _raised(rec, "bis-absent") == [] and _raised(rec, "pump-absent") == []


@pytest.fixture
def interactive(tmp_path):
    """A wall-clock case at 10x started as `mcps up --listen ENDPOINT` does, with an electrode-off spell: 8 min
    (48 s of wall time) leave the test's four `mcps cmd` processes time on a loaded machine (seen: 4 min were too
    few, the case over before the last command)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    r = CaseRunner(CaseSpec(out_dir=tmp_path, room="or7", duration_min=8.0, clock="wall", speed=10.0),
                   net=ZenohOptions(listen=(endpoint,)))
    assert r.endpoint == endpoint
    yield r
    r.stop()


def _cmd(runner: CaseRunner, *args: str) -> subprocess.CompletedProcess:
    line = runner.operator_line().split(" ", 2)[2]  # the printed line without its executable and `cmd`
    return subprocess.run([*MCPS, "cmd", *line.split(), *args], capture_output=True, text=True, timeout=60)


def test_mcps_cmd_reaches_a_case_started_with_listen_and_commands_are_recorded_not_gaps(interactive):
    r = interactive
    r.start()
    watch = open_session(ZenohOptions(connect=(r.endpoint,)))  # a session of its own through the printed endpoint
    try:
        states = Inbox(watch, keys.controller_state("or7", "controller1"), ControllerState)
        states.wait(lambda s: s.mode == "closed-loop", timeout_s=60, what="the loop closed")
        n = len(states)
        done = _cmd(r, "set-target-bis", "45")
        assert done.returncode == 0, done.stderr
        states.wait(lambda s: s.target_bis == 45.0, since=n, timeout_s=30, what="the controller's target at 45")
        for onoff in ("on", "off"):
            n = len(states)
            fault = _cmd(r, "fault", "monitor/monitor1", "electrode-off", onoff)
            assert fault.returncode == 0, fault.stderr
            valid = onoff == "off"

            def acted_on(s: ControllerState, valid: bool = valid) -> bool:
                return s.input_bis_valid is valid and s.mode == ("closed-loop" if valid else "fallback")
            states.wait(acted_on, since=n, timeout_s=30, what=f"electrode-off {onoff} acted on")
        again = _cmd(r, "set-target-bis", "50")
        assert again.returncode == 0, again.stderr
        r.wait_end(timeout_s=120)
        assert _ends_by_itself(r, "pump") == 0 and _ends_by_itself(r, "controller") == 0
    finally:
        watch.close()
    assert all(c == 0 for c in r.stop())
    rec = load(r.mcap_path)
    ops = [d.msg for d in rec.typed(OperatorCommand)]
    assert [(o.action, o.value) for o in ops] == [("set-target-bis", 45.0), ("set-target-bis", 50.0)]
    gaps = [d.msg for d in rec.typed(RecorderEvent) if d.msg.kind == "gap"]
    assert [g for g in gaps if "/operator/" in g.key or "/fault" in g.key] == []  # each command its own publisher
    accepted = _events(rec, "operator-command")
    assert [(e.detail, e.value) for e in accepted] == [("set-target-bis", 45.0), ("set-target-bis", 50.0)]
    assert [(e.detail, e.value) for e in _events(rec, "target-change")] == [("target-bis", 45.0), ("target-bis", 50.0)]
    faults = _events(rec, "fault-injection")
    assert [(e.source, e.detail, e.value) for e in faults] == [("monitor1", "electrode-off", 1.0),
                                                               ("monitor1", "electrode-off", 0.0)]
    assert "fallback" in [e.detail for e in _events(rec, "mode-change")]
    assert _raised(rec, "bis-absent") == [] and _raised(rec, "pump-absent") == []


def test_a_command_nobody_receives_says_what_to_check(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    done = subprocess.run([*MCPS, "cmd", "--room", "or9", "--connect", endpoint, "set-target-bis", "45"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    err = " ".join(done.stderr.split())
    assert f"no controller seen in room 'or9' through {endpoint}" in err, err
    assert "Check the endpoint" in err and "the room (--room)" in err and "controller is running" in err, err


def test_hub_endpoint_is_what_the_children_can_connect_to():
    assert hub_endpoint("tcp/0.0.0.0:7447") == "tcp/127.0.0.1:7447"
    assert hub_endpoint("tcp/127.0.0.1:7450") == "tcp/127.0.0.1:7450"
    for bad in ("tcp/127.0.0.1:0", "tcp/127.0.0.1", "7447"):
        with pytest.raises(CaseError, match="give an endpoint with a port"):
            hub_endpoint(bad)


def test_a_hand_started_case_ends_pump_and_controller_with_the_patient(procs, hub):
    session = hub[1]
    alarms = Inbox(session, keys.alarm("or1", "*", "*"), Alarm)
    status = Inbox(session, keys.pump_status("or1", "pump1"), PumpStatus)
    for name in ("monitor", "pump", "controller"):
        procs.start(name, name, *(["--speed", "20", "-v"] if name == "pump" else []))
    for kind, dev in (("monitor", "monitor1"), ("pump", "pump1"), ("controller", "controller1")):
        wait_alive(session, keys.alive("or1", kind, dev), proc=procs.procs[kind])
    procs.start("patient", "patient", "--speed", "20", "--duration-min", "1.5")
    status.wait(lambda s: s.rate_ml_per_h > 0, timeout_s=60, what="the pump infusing")
    assert procs.procs["patient"].wait(60) == 0
    for name in ("monitor", "pump", "controller"):  # nobody tells them: the patient's end of case does
        proc = procs.procs[name]

        def exited(p: subprocess.Popen = proc) -> bool:
            return p.poll() is not None
        wait_for(exited, END_LINGER_S + 15.0, f"{name} to end")  # (the deadline is the bound on how long)
        assert proc.returncode == 0, procs.log(name)
    log = procs.log("pump")
    assert "case ended" in log and "infusion stopped" in log, log
    assert [a for a in alarms.items if a.active and a.condition in ("bis-absent", "pump-absent")] == []


def _case_end(session, dev: str, step: int) -> None:
    session.put(keys.case_events("or1", dev, "patient"), encode(CaseEvent(
        source=dev, seq=1, stamp_us=now_us(), t_s=float(step), step=step, kind="case-end", text="case ended",
        value=float(step), detail=dev)))


def _command(session, seq: int, step: int) -> None:
    session.put(keys.pump_command("or1", "pump1"), encode(PumpCommand(
        source="controller1", seq=seq, stamp_us=now_us(), controller_id="controller1", t_s=float(step), step=step,
        action="rate", rate_ml_per_h=600.0)))


def test_the_pump_stops_at_its_one_patients_end_of_case_and_refuses_what_comes_after(procs, hub):
    """The test plays patient and controller of a lockstep pump: a case end while two patients are in the room
    changes nothing; the room's one patient's ends the infusion, every later command is refused, and the
    pump exits by itself."""
    session = hub[1]
    answers = Inbox(session, keys.pump_answer("or1", "pump1"), PumpAnswer)
    status = Inbox(session, keys.pump_status("or1", "pump1"), PumpStatus)
    ctrl = session.liveliness().declare_token(keys.alive("or1", "controller", "controller1"))
    p1 = session.liveliness().declare_token(keys.alive("or1", "patient", "patient1"))
    p2 = session.liveliness().declare_token(keys.alive("or1", "patient", "patient2"))
    pump = procs.start("pump", "pump", "--clock", "sim", "-v")
    wait_alive(session, keys.alive("or1", "pump", "pump1"), proc=pump)
    try:
        _command(session, 0, 0)
        assert status.wait(lambda s: s.step == 0, what="step 0 delivered").rate_ml_per_h == 600.0
        _case_end(session, "patient2", 1)  # whose case? two patients: the pump cannot tell, and runs on
        _case_end(session, "patient1", 1)
        _command(session, 1, 1)
        first = answers.wait(lambda a: a.command_seq == 1, what="the answer to step 1")
        assert first.accepted and status.wait(lambda s: s.step == 1, what="step 1").rate_ml_per_h == 600.0
        wait_for(lambda: "not ending at the case end of patient1" in procs.log("pump"), what="the pump's refusal")
        p2.undeclare()  # now patient1 is the room's one patient: its end of case ends the pump's (sent until the
        # pump has seen patient2 leave)
        def ended() -> bool:
            _case_end(session, "patient1", 2)
            return "case ended" in procs.log("pump")
        wait_for(ended, what="the pump to take the case's end", interval_s=0.2)
        stopped = status.wait(lambda s: s.state == "stopped", what="the pump's last status: stopped")
        assert (stopped.step, stopped.rate_ml_per_h, stopped.delivered_mg_per_s) == (2, 0.0, 0.0)
        assert stopped.infused_ml > 0.0 and stopped.bolus_remaining_ml == 0.0
        n = len(status)
        _command(session, 2, 2)
        late = answers.wait(lambda a: a.command_seq == 2, what="the answer to a command after the end")
        assert not late.accepted and late.reason == "the case has ended: the pump has stopped"
        assert late.applied_rate_ml_per_h == 0.0 and len(status) == n  # nothing delivered any more
        assert [s.state for s in status.items].count("stopped") == 1  # said once, however often the end came
        assert pump.wait(END_LINGER_S + 15.0) == 0
    finally:
        for token in (ctrl, p1):
            token.undeclare()


def test_mcps_up_takes_the_pumps_and_monitors_options_with_their_defaults_and_hands_them_on():
    import typer

    from mcps.app.cli import app
    from mcps.app.up import pump_args
    commands = typer.main.get_command(app).commands  # type: ignore[attr-defined]

    def default(command: str, option: str) -> object:
        return next(p.default for p in commands[command].params if option in p.opts)

    spec = CaseSpec(target_bis=45.0)
    args = pump_args(spec)
    options = args[::2]
    from devices.pump.library import DRUG_LIBRARY
    entry = DRUG_LIBRARY[str(default("pump", "--drug"))]  # the pump's drug limits default to its --drug's entry
    limits = {"--max-rate-ml-per-h": entry.max_rate_ml_per_h, "--concentration-mg-per-ml": entry.concentration_mg_per_ml,
              "--max-bolus-ml": entry.max_bolus_ml, "--max-dose-mg-per-h": entry.max_dose_mg_per_h}
    for option, value in zip(options, args[1::2]):  # every pump option mcps up hands on, with the pump's default
        pump_default = limits[option] if option in limits else default("pump", option)
        assert default("up", option) == pump_default == float(value), option
    assert default("up", "--noise-std") == default("monitor", "--noise-std") == spec.noise_std_bis
    assert default("up", "--disturbance") == default("patient", "--disturbance") == spec.disturbance
    assert [p.opts[0] for p in commands["up"].params if not getattr(p, "help", "")] == []  # each says what it is


def _bis(seq: int, t_s: float, valid: bool = True) -> BisMeasurement:
    return BisMeasurement(source="monitor1", seq=seq, stamp_us=now_us(), t_s=t_s, step=-1, bis=95.0,
                          signal_quality_pct=95.0 if valid else 0.0, valid=valid)


def test_a_standby_puts_only_its_mode_changes_and_every_event_carries_the_latest_sample_s_time():
    """A controller (in process, real Zenoh sessions) whose law sits at its target-Ce cap of 1 ug/mL throughout:
    standing by, it puts its first mode (from none) at the sample's time, and no limit event, no cap alarm, no
    operator-command or target-change for a command it takes; once it holds the pump, each of these is put,
    stamped with its latest sample's case time and step, and its loop falls back on an invalid BIS."""
    port = free_port()
    hub = open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)))
    opts = ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), listen=("tcp/127.0.0.1:0",))
    room = "standbyev"
    events = Inbox(hub, keys.case_events(room, "controller1", "controller"), CaseEvent)
    alarms = Inbox(hub, keys.alarm(room, "controller", "controller1"), Alarm)
    devices = [Node("patient", "patient1", room, opts, detail={"age_yr": "38", "height_cm": "169", "weight_kg": "65",
                                                                 "sex": "F"}),
               Node("monitor", "monitor1", room, opts, detail={"patient": "patient1"}),
               Node("pump", "pump1", room, opts, fields=dict(drug="propofol", concentration_mg_per_ml=10.0,
                                                              max_rate_ml_per_h=1200.0))]
    for d in devices:
        d.announce()
    cn = ControllerNode(ControllerNodeConfig(room=room, net=opts, params={"ce_max_ug_per_ml": 1.0}))
    try:
        def found() -> bool:
            with cn.node.handling():
                cn.tick()
            return cn.loop is not None and "pump" in cn.discovery.selected
        wait_for(found, 30.0, "the controller to find its devices")

        def operator(target: float) -> None:
            hub.put(keys.operator_command(room, "operator1"), encode(OperatorCommand(
                source="operator1", seq=0, stamp_us=now_us(), action="set-target-bis", value=target)))
            wait_for(lambda: cn.ctrl is not None and cn.ctrl.target_bis == target, what=f"target {target} taken")

        with cn.node.handling():
            cn.lease.on_status("controller2")  # the pump names controller2 its lease holder: standing by
            cn._control(_bis(0, 120.0), 2.0)  # BIS 95 on 2 mg/s delivered: the law asks for more than its cap
        events.wait(lambda e: True, what="the standby's first mode")
        operator(45.0)  # a standby takes an operator's target (for a takeover) but puts no event for it
        with cn.node.handling():
            cn._control(_bis(1, 121.0), 2.0)
            cn.lease.on_status("")  # now it holds the pump
            cn._control(_bis(2, 122.0), 2.0)
        operator(48.0)
        with cn.node.handling():
            cn._control(_bis(3, 123.0, valid=False), 2.0)  # the loop it closed falls back like any other
        events.wait(lambda e: e.detail == "fallback", what="the fallback after the takeover")
        seen = [(e.kind, e.t_s, e.step, e.detail, e.value) for e in events.items]
        assert seen == [("mode-change", 120.0, -1, "standby", 0.0), ("mode-change", 122.0, -1, "closed-loop", 0.0),
                        ("limit-reached", 122.0, -1, "target-ce-at-cap", 1.0),
                        ("operator-command", 122.0, -1, "set-target-bis", 48.0),
                        ("target-change", 122.0, -1, "target-bis", 48.0),
                        ("mode-change", 123.0, -1, "fallback", 0.0)]
        assert events.items[0].text == "mode standby (model-based): its first state"
        assert events.items[1].text == "mode standby -> closed-loop (model-based)"
        assert alarms.wait(lambda a: a.condition == "bis-invalid", what="bis-invalid").active
        # its history (what `mcps up --no-record` scores) says which reading it found invalid
        h = join_controller_history(list(replies(hub, keys.controller_history(room, "controller1"), ControllerHistory,
                                                 5.0)))
        assert h is not None and (h.t_s, h.input_bis_valid) == ([120.0, 121.0, 122.0, 123.0], [True, True, True, False])
        cap = alarms.wait(lambda a: a.condition == "target-ce-at-cap", what="the cap alarm")
        assert (cap.active, cap.t_s) == (True, 122.0)
        assert [a for a in alarms.items if a.condition == "target-ce-at-cap"] == [cap]  # none while standing by
    finally:
        cn.node.close()
        for d in devices:
            d.close()
        hub.close()


def test_a_case_without_recording_scores_the_bis_the_controller_found_invalid_as_invalid(tmp_path):
    """`mcps up --no-record` computes its metrics on the controller's history, which carries each reading's
    validity: an electrode-off spell is signal lost, not BIS points (the runner's own hub, a history as the
    controller answers it)."""
    r = CaseRunner(CaseSpec(out_dir=tmp_path, record=False, duration_min=5.0))
    try:
        n = 300
        valid = [not 100 <= k < 160 for k in range(n + 1)]  # a minute of invalid readings
        bis = [40.0 if ok else 0.0 for ok in valid]  # (an invalid reading's value: none to score)
        rows = [(float(k), k, bis[k], valid[k], 0.1) for k in range(n + 1)]
        r.history = join_controller_history(controller_history_chunks("controller1", rows, (1, 2), 3))
        t, b, ok, rate = r.history_series()
        assert len(t) == n and list(ok) == valid[:n] and list(b) == bis[:n]  # the end-of-case reading left out
        m, basis = r.metrics()
        assert m is not None and m.signal_lost_s == 60.0, m
        assert m.nadir_bis == 40.0  # the zeros of the invalid spell are no BIS reading
        assert "invalid readings as such" in basis
    finally:
        r.stop()


def test_a_start_up_target_outside_the_clinical_range_is_refused_before_anything_runs(tmp_path):
    """What an operator may not set (`mcps cmd set-target-bis 35` is refused: 40-60), a case may not start with."""
    up = subprocess.run([*MCPS, "up", "--target-bis", "5", "--out", str(tmp_path)], capture_output=True, text=True,
                        timeout=120)
    assert up.returncode == 2, up.stdout + up.stderr
    err = " ".join(up.stderr.split())
    assert "start-up target BIS 5 outside the clinical range 40-60" in err, err
    assert list(tmp_path.iterdir()) == []  # no process started, no run folder
    ctrl = subprocess.run([*MCPS, "controller", "--target-bis", "35"], capture_output=True, text=True, timeout=120)
    assert ctrl.returncode == 2, ctrl.stdout + ctrl.stderr
    err = " ".join(ctrl.stderr.split())
    assert "start-up target BIS 35 outside the clinical range 40-60" in err and "--target-bis-min" in err, err
    tci = subprocess.run([*MCPS, "controller", "--algorithm", "tci", "--target-ce", "9"], capture_output=True,
                         text=True, timeout=120)
    assert tci.returncode == 2 and "start-up target Ce 9 ug/mL outside the clinical range 0.5-8 ug/mL" in " ".join(
        tci.stderr.split()), tci.stderr
    # a wider range lets the same target through: the node is built (and closed)
    ControllerNode(ControllerNodeConfig(params={"target_bis": 35.0}, limits=ClinicalLimits(target_bis_min=30.0),
                                        net=ZenohOptions(listen=("tcp/127.0.0.1:0",)))).node.close()
    with pytest.raises(StartTargetError, match="start-up target BIS 35"):
        ControllerNode(ControllerNodeConfig(params={"target_bis": 35.0}))


def test_seq_0_starts_a_new_publisher_and_a_jump_above_the_next_is_a_gap(hub, tmp_path):
    """Each `mcps cmd` numbers its one command 0, a restarted device counts from 0 again: neither is a gap nor a
    "restart" warning; a jump above the next expected number is a gap, for operator commands and fault
    injections as for any publisher (a real recorder writing a real file)."""
    out = tmp_path / "seq.mcap"
    op_key, fault_key, bis_key = (keys.operator_command("or1", "operator1"), keys.fault("or1", "monitor", "monitor1"),
                                  keys.bis("or1", "monitor1"))

    def op(seq: int) -> bytes:
        return encode(OperatorCommand(source="operator1", seq=seq, stamp_us=now_us(), action="set-target-bis",
                                      value=45.0))

    def fault(seq: int) -> bytes:
        return encode(FaultInjection(source="operator1", seq=seq, stamp_us=now_us(), fault="electrode-off",
                                     active=True))

    def bis(seq: int) -> bytes:
        return encode(BisMeasurement(source="monitor1", seq=seq, stamp_us=now_us(), t_s=float(seq), step=seq,
                                     bis=50.0, signal_quality_pct=95.0, valid=True))
    sent = [(op_key, op(0)), (op_key, op(0)), (op_key, op(0)), (op_key, op(3)),  # three commands; then 1, 2 lost
            (fault_key, fault(0)), (fault_key, fault(0)), (fault_key, fault(2)),  # two faults; then 1 lost
            (bis_key, bis(0)), (bis_key, bis(1)), (bis_key, bis(0)), (bis_key, bis(1)),  # the monitor restarted
            (bis_key, bis(5))]  # 2, 3, 4 lost
    with Recorder(RecorderConfig(out, room="or1", net=ZenohOptions(connect=(f"tcp/127.0.0.1:{hub[0]}",),
                                                                   listen=("tcp/127.0.0.1:0",)))) as r:
        for i, (key, data) in enumerate(sent):
            r._handle_msg(key, data, i + 1)
    rec = load(out)
    gaps = [(d.msg.key, d.msg.missing_from_seq, d.msg.missing_count) for d in rec.typed(RecorderEvent)
            if d.msg.kind == "gap"]
    assert gaps == [(op_key, 1, 2), (fault_key, 1, 1), (bis_key, 2, 3)]
    assert len(rec.typed(OperatorCommand)) == 4 and len(rec.typed(FaultInjection)) == 3  # every one recorded
