"""The whole two-drug case on real processes (patient on both pumps, monitor, pump1 propofol, pump2 remifentanil,
the MISO controller node, recorder): lockstep equals the in-process run bit for bit; kill -9 of either pump falls
back as the MISO law says (alarm recorded); a pump of the wrong drug or concentration is refused with an alarm."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import Inbox, wait_alive, wait_for

from mcps.app.twodrug_sim import TwoDrugCase, run_twodrug_case
from mcps.app.up import CaseRunner, CaseSpec
from mcps.core import keys
from mcps.core.messages import (
    CASE_ENDED_REASON,
    Alarm,
    BisMeasurement,
    ControllerState,
    PatientState,
    PumpAnswer,
    PumpCommand,
    PumpStatus,
    encode,
    now_us,
)
from recorder.reading import load

ROOM = keys.DEFAULT_ROOM
PATIENT = 13


def by_step(rec, msg_type, source: str | None = None) -> dict:
    """The first recorded message of each step (a re-send repeats it), per type and (optionally) source."""
    out: dict = {}
    for d in rec.typed(msg_type):
        if (source is None or d.msg.source == source) and d.msg.step >= 0:
            out.setdefault(d.msg.step, d.msg)
    return out


@pytest.mark.parametrize("law", ["miso-pid", "miso-mpc"])
def test_lockstep_two_drug_case_equals_the_in_process_run_bit_for_bit(tmp_path, law):
    minutes, seed = 4.0, 3
    r = CaseRunner(CaseSpec(out_dir=tmp_path, patient=PATIENT, miso=law, duration_min=minutes,
                            noise_seed=seed, disturbance="step"))
    try:
        r.start()
        r.wait_end(timeout_s=240)
    finally:
        codes = r.stop()
    assert all(c == 0 for c in codes), f"exit codes {codes}"
    rec = load(r.mcap_path)
    ref = run_twodrug_case(TwoDrugCase((PATIENT,), minutes * 60.0, noise_seed=seed, disturbance="step", pumps=True,
                                       controller=law))
    n = len(ref.t_s)
    p1, p2 = by_step(rec, PumpStatus, "pump1"), by_step(rec, PumpStatus, "pump2")
    assert {p1[0].drug, p2[0].drug} == {"propofol", "remifentanil"} and p2[0].concentration_mg_per_ml == 0.05
    propofol = np.array([p1[k].delivered_mg_per_s for k in range(n)])
    remifentanil_ug = np.array([p2[k].delivered_mg_per_s for k in range(n)]) * 1000.0
    np.testing.assert_array_equal(propofol, ref.propofol_mg_per_s[:, 0])
    np.testing.assert_array_equal(remifentanil_ug, ref.remifentanil_ug_per_s[:, 0])
    assert propofol.max() > 0 and remifentanil_ug.max() > 0
    bis = by_step(rec, BisMeasurement)
    np.testing.assert_array_equal([bis[k].bis for k in range(n)], ref.bis_measured[:, 0])
    pat = by_step(rec, PatientState)
    for field, col in (("cp_ug_per_ml", ref.cp_ug_per_ml), ("ce_ug_per_ml", ref.ce_ug_per_ml),
                       ("cp_remifentanil_ng_per_ml", ref.cp_remifentanil_ng_per_ml),
                       ("ce_remifentanil_ng_per_ml", ref.ce_remifentanil_ng_per_ml)):
        np.testing.assert_array_equal([getattr(pat[k], field) for k in range(n)], col[:, 0], err_msg=field)
    # the controller's states carry both requests and both deliveries it acted on (what audit re-runs)
    st = by_step(rec, ControllerState, "controller1")
    assert all(st[k].algorithm == law for k in range(n))
    for k in range(1, n):
        assert st[k].input_delivered_mg_per_s == propofol[k - 1]
        assert st[k].input_remifentanil_delivered_mg_per_s == p2[k - 1].delivered_mg_per_s
    assert max(st[k].requested_remifentanil_rate_mg_per_s for k in range(n)) > 0


# -- losing a pump (real processes, lockstep and wall clock) ------------------------------------------------
def _start_case(procs, hub_session, tmp_path: Path, clock: str, pump2: tuple[str, ...] = ()) -> dict:
    """Recorder, monitor, both pumps, the MISO controller and the patient in `clock` (wall: x10, 10 min; sim:
    120 min, long enough to kill a pump mid-case); inboxes of the room's alarms, controller states and pump
    statuses."""
    wall = ("--clock", clock)
    speed = ("--speed", "10") if clock == "wall" else ()
    minutes = 10.0 if clock == "wall" else 120.0
    inbox = {"alarm": Inbox(hub_session, keys.any_of(ROOM, "*", "alarm"), Alarm),
             "state": Inbox(hub_session, keys.controller_state(ROOM, "controller1"), ControllerState),
             "status": Inbox(hub_session, keys.any_of(ROOM, "pump", "status"), PumpStatus)}
    procs.start("recorder", "record", *wall, "--out", str(tmp_path / "case.mcap"))
    wait_alive(hub_session, keys.alive(ROOM, "recorder", "*"), proc=procs.procs["recorder"])
    procs.start("monitor", "monitor", *wall, "--patient", "patient1")
    procs.start("pump1", "pump", *wall, *speed, "--id", "pump1")
    procs.start("pump2", "pump", *wall, *speed, "--id", "pump2", *(pump2 or ("--drug", "remifentanil")))
    procs.start("controller", "controller", *wall, "--algorithm", "miso-pid", "--patient", "patient1",
                "--monitor", "monitor1", "--pump", "pump1", "--remifentanil-pump", "pump2", "-v")
    for kind, dev in (("monitor", "monitor1"), ("pump", "pump1"), ("pump", "pump2"), ("controller", "controller1")):
        wait_alive(hub_session, keys.alive(ROOM, kind, dev), proc=procs.procs[kind if kind != "pump" else dev])
    procs.start("patient", "patient", *wall, *speed, "--patient", str(PATIENT), "--duration-min",
                str(minutes), "--pump", "pump1", "--remifentanil-pump", "pump2")
    return inbox


def _recorded_alarms(procs, tmp_path: Path) -> list[Alarm]:
    """Stop the case (the recorder last) and read the alarms it recorded."""
    for name, p in procs.procs.items():
        if name != "recorder" and p.poll() is None:
            procs.stop(name)
    procs.stop("recorder")
    return [d.msg for d in load(tmp_path / "case.mcap").typed(Alarm)]


def test_kill9_of_the_remifentanil_pump_leaves_propofol_alone_with_an_alarm(procs, hub, tmp_path):
    # wall clock: in lockstep the patient is the case's clock and waits for every pump it follows (a killed pump
    # halts the case there: devices.patient.node), so a pump's loss is a wall-clock story
    inbox = _start_case(procs, hub[1], tmp_path, "wall")
    before = inbox["state"].wait(lambda s: s.t_s > 60 and (s.requested_remifentanil_rate_mg_per_s or 0) > 0,
                                 timeout_s=150, what="both drugs given for a minute")
    procs.kill9("pump2")
    alarm = inbox["alarm"].wait(lambda a: a.alarm_id == "controller1.pump-absent-remifentanil" and a.active,
                                timeout_s=30, what="the remifentanil pump's absence alarm")
    assert alarm.priority == "medium" and "pump2" in alarm.text and "propofol alone" in alarm.text
    # propofol goes on alone: its requests keep coming (case time goes on), remifentanil asked for no more
    since = len(inbox["state"])
    after = inbox["state"].wait(lambda s: s.t_s > before.t_s + 30, since=since, timeout_s=60,
                                what="30 s more of the loop after the kill")
    later = inbox["state"].items[since:]
    assert all(s.requested_remifentanil_rate_mg_per_s == 0.0 for s in later[1:])
    assert any(s.requested_rate_mg_per_s > 0 for s in later) and after.mode == "closed-loop"
    n = len(inbox["status"])
    inbox["status"].wait(lambda s: s.source == "pump1" and s.t_s > before.t_s + 30, since=n, timeout_s=30,
                         what="the propofol pump still delivering")
    recorded = _recorded_alarms(procs, tmp_path)
    assert any(a.alarm_id == "controller1.pump-absent-remifentanil" and a.active for a in recorded)


def test_kill9_of_the_propofol_pump_stops_remifentanil_with_a_high_alarm(procs, hub, tmp_path):
    inbox = _start_case(procs, hub[1], tmp_path, "wall")
    before = inbox["state"].wait(lambda s: s.t_s > 60 and (s.requested_remifentanil_rate_mg_per_s or 0) > 0,
                                 timeout_s=150, what="both drugs given for a minute")
    procs.kill9("pump1")
    alarm = inbox["alarm"].wait(lambda a: a.alarm_id == "controller1.pump-absent-propofol" and a.active,
                                timeout_s=30, what="the propofol pump's absence alarm")
    assert alarm.priority == "high" and "pump1" in alarm.text and "remifentanil stopped" in alarm.text
    since = len(inbox["state"])
    inbox["state"].wait(lambda s: s.t_s > before.t_s + 20, since=since, timeout_s=60, what="20 s more of decisions")
    later = inbox["state"].items[since + 1:]
    assert later and all(s.requested_rate_mg_per_s == 0.0 and s.requested_remifentanil_rate_mg_per_s == 0.0
                         for s in later)
    assert all(s.mode == "waiting-for-devices" for s in later)
    n = len(inbox["status"])
    inbox["status"].wait(lambda s: s.source == "pump2" and s.rate_ml_per_h == 0.0 and s.delivered_mg_per_s == 0.0,
                         since=n, timeout_s=30, what="the remifentanil pump at 0")
    recorded = _recorded_alarms(procs, tmp_path)
    assert any(a.alarm_id == "controller1.pump-absent-propofol" and a.active and a.priority == "high"
               for a in recorded)


@pytest.mark.parametrize("pump2, words", [
    (("--drug", "remifentanil", "--concentration-mg-per-ml", "0.5"),
     ("pump2", "remifentanil at 0.5 mg/mL", "expects remifentanil at 0.05 mg/mL")),
    ((), ("pump2", "configured as the remifentanil pump but announces 'propofol'")),
], ids=["wrong-concentration", "wrong-drug"])
def test_a_pump_of_the_wrong_drug_or_concentration_is_refused_with_an_alarm(procs, hub, pump2, words):
    session = hub[1]
    alarms = Inbox(session, keys.any_of(ROOM, "controller", "alarm"), Alarm)
    commands = Inbox(session, keys.pump_command(ROOM, "pump2"), PumpCommand)
    sim = ("--clock", "sim")
    procs.start("pump1", "pump", *sim, "--id", "pump1")
    procs.start("pump2", "pump", *sim, "--id", "pump2", *(pump2 or ("--drug", "propofol")))
    procs.start("controller", "controller", *sim, "--algorithm", "miso-pid", "--pump", "pump1",
                "--remifentanil-pump", "pump2")
    a = alarms.wait(lambda a: a.condition == "incompatible-device" and a.active, timeout_s=30,
                    what="the incompatible-device alarm")
    assert all(w in a.text for w in words), a.text
    assert "refusing pump pump2" in procs.log("controller")
    assert len(commands) == 0  # never commanded


def test_wall_clock_two_drug_case_runs_both_signed_pumps_to_its_end(tmp_path):
    r = CaseRunner(CaseSpec(out_dir=tmp_path, patient=PATIENT, miso="miso-pid", clock="wall", speed=10.0,
                            duration_min=1.5))
    try:
        r.start()
        wait_for(lambda: r.step >= 10, timeout_s=60, what="ten decisions")
        # an unsigned BIS 100 on the monitor's key (the case's monitor signs its samples): ignored, with an alarm
        r.hub.put(keys.bis(ROOM, "monitor1"), encode(BisMeasurement(
            source="monitor1", seq=10**6, stamp_us=now_us(), t_s=float(r.step + 1), step=-1, bis=100.0,
            signal_quality_pct=100.0, valid=True)))
        r.wait_end(timeout_s=120)
    finally:
        codes = r.stop()
    assert all(c == 0 for c in codes), f"exit codes {codes}"
    rec = load(r.mcap_path)
    answers = [d.msg for d in rec.typed(PumpAnswer) if d.msg.command_source == "controller1"]
    for pump in ("pump1", "pump2"):
        mine = [a for a in answers if a.source == pump]
        assert len(mine) > 60, pump
        # every command signed and accepted until the case's end stopped the pumps
        assert all(a.accepted for a in mine if a.reason != CASE_ENDED_REASON), [a.reason for a in mine][:3]
        assert any(d.msg.delivered_mg_per_s > 0 for d in rec.typed(PumpStatus) if d.msg.source == pump)
    assert any(d.msg.condition == "bis-unauthenticated" and d.msg.active for d in rec.typed(Alarm))
    assert all(d.msg.input_bis != 100.0 for d in rec.typed(ControllerState))
    doses = r.doses_mg()
    assert list(doses) == ["propofol", "remifentanil"] and all(v > 0 for v in doses.values())


def test_mcps_up_with_a_two_drug_controller_shows_both_doses(tmp_path):
    out = subprocess.run([sys.executable, "-m", "mcps", "up", "--controller", "miso-pid", "--duration-min", "1",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stdout + out.stderr
    assert re.search(r"doses: propofol [0-9.]+ mg; remifentanil [0-9]+ ug", out.stdout), out.stdout
    bad = subprocess.run([sys.executable, "-m", "mcps", "up", "--controller", "pid", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode != 0 and "known two-drug controllers" in bad.stdout + bad.stderr


def test_a_hung_remifentanil_pump_is_taken_out_of_the_loop_and_back_when_it_answers_again(procs, hub, tmp_path):
    inbox = _start_case(procs, hub[1], tmp_path, "wall")
    inbox["state"].wait(lambda s: s.t_s > 30 and (s.requested_remifentanil_rate_mg_per_s or 0) > 0, timeout_s=150,
                        what="both drugs given")
    os.killpg(procs.procs["pump2"].pid, signal.SIGSTOP)  # alive to Zenoh for its lease, silent to the loop
    try:
        out = inbox["alarm"].wait(lambda a: a.alarm_id == "controller1.pump-absent-remifentanil" and a.active,
                                  timeout_s=30, what="the silent pump's alarm")
        assert "silent" in out.text and "propofol alone" in out.text
        since = len(inbox["state"])
        inbox["state"].wait(lambda s: s.requested_remifentanil_rate_mg_per_s == 0.0, since=since, timeout_s=10,
                            what="remifentanil no more asked for")
    finally:
        os.killpg(procs.procs["pump2"].pid, signal.SIGCONT)
    back = inbox["alarm"].wait(lambda a: a.alarm_id == "controller1.pump-absent-remifentanil" and not a.active,
                               timeout_s=30, what="the alarm cleared when the pump reports again")
    assert "pump2 back" in back.text
    since = len(inbox["state"])
    inbox["state"].wait(lambda s: (s.requested_remifentanil_rate_mg_per_s or 0) > 0, since=since, timeout_s=30,
                        what="remifentanil asked for again")


def test_operator_sets_the_two_drug_target_and_a_bolus_is_refused_with_an_alarm(procs, hub, tmp_path):
    inbox = _start_case(procs, hub[1], tmp_path, "wall")
    inbox["state"].wait(lambda s: s.t_s > 10, timeout_s=150, what="the loop running")
    net = ["--connect", f"tcp/127.0.0.1:{hub[0]}"]
    for args in (["set-target-bis", "45"], ["bolus", "10"]):
        done = subprocess.run([sys.executable, "-m", "mcps", "cmd", *args, *net], capture_output=True, text=True,
                              timeout=60)
        assert done.returncode == 0, done.stdout + done.stderr
    since = len(inbox["state"])
    inbox["state"].wait(lambda s: s.target_bis == 45.0, since=max(0, since - 5), timeout_s=30, what="target 45")
    refused = inbox["alarm"].wait(lambda a: a.condition == "operator-command-refused" and a.active, timeout_s=30,
                                  what="the bolus refused")
    assert "bolus" in refused.text and "set-target-bis only" in refused.text


def test_kill9_of_the_two_drug_controller_sends_each_pump_to_its_own_safe_state(procs, hub, tmp_path):
    inbox = _start_case(procs, hub[1], tmp_path, "wall")
    inbox["state"].wait(lambda s: s.t_s > 20 and (s.requested_remifentanil_rate_mg_per_s or 0) > 0, timeout_s=150,
                        what="both drugs given")
    since = len(inbox["status"])
    procs.kill9("controller")
    for pump in ("pump1", "pump2"):  # each pump's watchdog, whatever its drug: the lease holder gone
        inbox["status"].wait(lambda s, p=pump: s.source == p and s.state in ("safe-hold", "fallback"), since=since,
                             timeout_s=30, what=f"{pump} in its safe state")
