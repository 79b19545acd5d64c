"""The review's findings in devices/ and recorder/, each pinned by a test that failed before its fix.

Pump: a controller's numbering survives its liveliness token re-appearing (a restart only from below
MAX_SEQ_STEP); in lockstep a forged or lease-less command never uses up a step and every command gets an
answer; a lease takeover's alarm ends with the death of the controller that took over; one latch built
from the safety configuration. Patient: it follows one pump and keeps only a window of future steps.
Monitor: only its patient's own, in-sequence end of case ends it. Recorder: every file it writes is within
what its reader accepts (channels, metadata records), and its per-stream state is bounded.
"""
from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from conftest import Inbox, wait_alive, wait_for

from devices.patient.model import PatientBatch, patient_by_id
from devices.patient.node import DELIVERED_WINDOW_STEPS, PatientNode, PatientNodeConfig
from devices.pump.model import DrugLibraryEntry
from devices.pump.node import PumpNode, PumpNodeConfig
from devices.pump.safety import MAX_SEQ_STEP, PRIORITY, CommandGate, SafetyConfig, Watchdog
from mcps.core import keys
from mcps.core.messages import (
    MAX_RECORDING_CHANNELS,
    BisMeasurement,
    PatientState,
    PumpAnswer,
    PumpCommand,
    PumpStatus,
    encode,
    now_us,
)
from mcps.core.net import ZenohOptions
from mcps.core.signing import SigningKey
from recorder import writer
from recorder.reading import DEFAULT_LIMITS, load
from recorder.writer import MAX_METADATA_RECORDS, McapSession, Recorder, RecorderConfig

ROOM, PUMP, CTL = "or1", "pump1", "ctl1"
CFG = SafetyConfig(lease_s=5.0, watchdog_s=3.0, hold_s=10.0, standby_controllers=("ctl2",), takeover_grace_s=10.0,
                   alarm_clear_s=2.5)


def _cmd(seq: int, controller: str = CTL, step: int = -1, rate: float = 100.0, action: str = "rate") -> PumpCommand:
    return PumpCommand(source=controller, seq=seq, stamp_us=now_us(), controller_id=controller, t_s=0.0,
                       step=step, action=action, rate_ml_per_h=rate)  # type: ignore[arg-type]


def _send(g: CommandGate, seq: int, now_s: float, controller: str = CTL) -> Any:
    return g.check_command(_cmd(seq, controller), age_s=0.0, now_s=now_s)


def _at_step(step: int) -> Callable[[Any], bool]:
    return lambda m: bool(m.step == step)


def _net(port: int) -> ZenohOptions:
    return ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), listen=("tcp/127.0.0.1:0",))


# -- 1. the holder's numbering across a token re-announce ---------------------------------------
def test_a_re_announced_holder_keeps_its_numbering_and_a_restart_needs_a_low_number():
    g = CommandGate(DrugLibraryEntry(), CFG)
    for i, seq in enumerate((1, 900, 1800, 2500)):  # a long-running holder: far beyond MAX_SEQ_STEP
        assert _send(g, seq, 0.1 * i).accepted
    g.new_incarnation(CTL)  # its token re-appeared (a link flap, or anyone declaring a token with its id)
    d = _send(g, 2501, 1.0)
    assert d.accepted and g.last_seq[CTL] == 2501 and g.lease_holder == CTL  # the holder just goes on
    assert not _send(g, 3, 1.1).accepted  # and the flap did not open a restart for later commands
    g.new_incarnation(CTL)
    assert _send(g, 0, 2.0).accepted and g.last_seq[CTL] == 0  # a genuine restart numbers from 0 again
    g.new_incarnation(CTL)
    d = _send(g, 0 + MAX_SEQ_STEP + 5, 3.0)  # neither a restart nor within a step of the old numbering
    assert not d.accepted and d.alarm == "command-sequence-jump" and g.last_seq[CTL] == 0


def test_the_pump_node_obeys_its_holder_after_the_holders_token_flaps(hub):
    port, session = hub
    answers = Inbox(session, keys.pump_answer(ROOM, PUMP), PumpAnswer)
    token = session.liveliness().declare_token(keys.alive(ROOM, "controller", CTL))
    with PumpNode(PumpNodeConfig(room=ROOM, dev_id=PUMP, clock="sim", net=_net(port))) as pump:
        wait_for(lambda: CTL in pump.alive_controllers, what="the pump seeing the controller's token")
        step = itertools.count()

        def command(seq: int) -> PumpAnswer:
            n = len(answers)
            session.put(keys.pump_command(ROOM, PUMP), encode(_cmd(seq, step=pump.k)))
            a: PumpAnswer = answers.wait(lambda m: bool(m.command_seq == seq), since=n, what=f"the answer to {seq}")
            next(step)
            return a
        for seq in (1, 900, 1800):
            assert command(seq).accepted
        token.undeclare()  # the link flaps: the token goes and comes back
        wait_for(lambda: CTL not in pump.alive_controllers, what="the token gone")
        token = session.liveliness().declare_token(keys.alive(ROOM, "controller", CTL))
        wait_for(lambda: CTL in pump.alive_controllers, what="the token back")
        a = command(1801)
        assert a.accepted, a.reason  # before the fix: "too high for the first command", for ever
        assert pump.k == 4 and pump.gate.lease_holder == CTL
    token.undeclare()
    answers.close()


# -- 3. lockstep: forged commands use up no step, every command is answered ----------------------
def test_a_forged_command_does_not_step_an_unleased_pump_and_stale_steps_are_answered(procs, hub, tmp_path):
    session = hub[1]
    key = SigningKey.generate(CTL)
    key.save_pair(tmp_path / "trust")
    answers = Inbox(session, keys.pump_answer(ROOM, PUMP), PumpAnswer)
    status = Inbox(session, keys.pump_status(ROOM, PUMP), PumpStatus)
    proc = procs.start("pump", "pump", "--clock", "sim", "--keys", str(tmp_path / "trust"))
    wait_alive(session, keys.alive(ROOM, "pump", PUMP), proc=proc)

    token = session.liveliness().declare_token(keys.alive(ROOM, "controller", CTL))  # the controller's presence

    def put(c: PumpCommand) -> None:
        session.put(keys.pump_command(ROOM, PUMP), encode(c))
    forged = _cmd(1, step=0, rate=1200.0)  # unsigned, claiming the controller's id: refused on identity
    put(forged)
    a = answers.wait(lambda a: a.command_seq == 1, what="the answer to the forged command")
    assert not a.accepted and "identity" in a.reason
    genuine = key.sign(_cmd(1, step=0, rate=360.0))
    put(genuine)
    a = answers.wait(lambda a: a.command_seq == 1 and a.accepted, what="the genuine command accepted")
    s0 = status.wait(lambda s: s.step == 0, what="step 0 delivered")
    assert s0.delivered_mg_per_s == pytest.approx(1.0)  # its rate, not a re-send of a step the forgery used up
    assert [s.step for s in status.items] == [0]  # the forged command delivered nothing
    for k in (1, 2):
        put(key.sign(_cmd(k + 1, step=k, rate=360.0)))
        status.wait(_at_step(k), what=f"step {k}")
    n = len(answers)
    put(key.sign(_cmd(10, step=0)))  # a command for a step long delivered
    stale = answers.wait(lambda a: a.command_seq == 10, since=n, what="the answer to a stale step")
    assert not stale.accepted and "step 0 already delivered" in stale.reason and stale.step == 0
    token.undeclare()
    answers.close()
    status.close()


# -- 6, 7. the takeover alarm, one latch from the configuration ------------------------------------
def test_the_takeover_alarm_ends_when_the_controller_that_took_over_dies():
    g = CommandGate(DrugLibraryEntry(), CFG)
    assert _send(g, 0, 0.0).accepted
    g.expire(now_s=1.0)  # the holder died
    assert _send(g, 0, 12.0, controller="ctl3").accepted  # not its standby: after the grace, with the alarm
    assert g.alarms.is_active("lease-takeover")
    g.expire(now_s=13.0)  # the one that took over dies in turn
    assert not g.alarms.is_active("lease-takeover")
    changes = [(c.condition, c.active) for c in g.alarms.drain()]
    assert changes[-1] == ("lease-takeover", False)


def test_gate_and_watchdog_share_one_latch_built_from_the_configuration():
    g = CommandGate(DrugLibraryEntry(), CFG)
    w = Watchdog(CFG, alarms=g.alarms)
    assert w.alarms is g.alarms and g.alarms.clear_s == CFG.alarm_clear_s
    assert PRIORITY["occlusion"] == PRIORITY["syringe-empty"] == "high"  # the device's faults in the one table


# -- 4. the patient follows one pump, within a window -----------------------------------------------
def _status(pump: str, step: int, mg_per_s: float, seq: int, source: str | None = None) -> bytes:
    return encode(PumpStatus(source=source or pump, seq=seq, stamp_us=now_us(), t_s=float(step), step=step,
                             state="infusing", rate_ml_per_h=mg_per_s * 360.0, delivered_mg_per_s=mg_per_s,
                             infused_ml=0.0, infused_mg=0.0, remaining_ml=500.0, bolus_remaining_ml=0.0,
                             lease_holder=CTL, alarms=[], drug="propofol", concentration_mg_per_ml=10.0))


def test_the_patient_steps_only_on_its_own_pumps_status(procs, hub):
    session = hub[1]
    states = Inbox(session, keys.patient_state(ROOM, "patient1"), PatientState)
    proc = procs.start("patient", "patient", "--clock", "sim", "--patient", "13", "--duration-min", "0.05",
                       "--pump", PUMP)
    wait_alive(session, keys.alive(ROOM, "patient", "patient1"), proc=proc)
    states.wait(lambda s: s.step == 0, what="step 0")
    session.put(keys.pump_status(ROOM, "pump2"), _status("pump2", 0, 3.0, 0))  # another pump in the room
    session.put(keys.pump_status(ROOM, PUMP), _status(PUMP, 0, 3.0, 0, source="pump2"))  # its key, not its source
    session.put(keys.pump_status(ROOM, PUMP), _status(PUMP, 0, 0.5, 0))
    ref = PatientBatch((patient_by_id(13),), 1.0)
    ref.step(np.array([0.5]))
    s1 = states.wait(lambda s: s.step == 1, what="step 1")
    assert s1.cp_ug_per_ml == float(max(ref.x[0][0], 0.0))  # stepped on its own pump's 0.5 mg/s alone
    assert "ignoring the status of pump2" in procs.log("patient")
    states.close()


def test_the_patient_keeps_no_status_beyond_its_window(hub):
    port, session = hub
    with PatientNode(PatientNodeConfig(patient_by_id(13), room=ROOM, clock="sim", net=_net(port))) as patient:
        # its token follows its subscriptions on the same link: once the hub sees it, nothing put is lost
        wait_alive(session, keys.alive(ROOM, "patient", patient.cfg.dev_id))
        seq = itertools.count()
        far = [DELIVERED_WINDOW_STEPS, 2**40, 10**6]
        for step in far:
            session.put(keys.pump_status(ROOM, PUMP), _status(PUMP, step, 1.0, next(seq)))
        session.put(keys.pump_status(ROOM, PUMP), _status(PUMP, 1, 1.0, next(seq)))  # within the window
        session.put(keys.pump_status(ROOM, PUMP), _status(PUMP, 0, 1.0, next(seq)))
        wait_for(lambda: patient.k == 2, what="the patient stepping over steps 0 and 1")
        with patient.node.lock:
            assert patient.delivered == {}  # before the fix: every far step kept, for ever


# -- 5. the monitor ends only on its patient's own, in-sequence end of case --------------------------
def test_the_monitor_ignores_a_forged_or_out_of_sequence_end_of_case(procs, hub):
    session = hub[1]
    bis = Inbox(session, keys.bis(ROOM, "monitor1"), BisMeasurement)
    proc = procs.start("monitor", "monitor", "--clock", "sim", "--patient", "patient1")
    wait_alive(session, keys.alive(ROOM, "monitor", "monitor1"), proc=proc)
    seq = itertools.count()

    def state(step: int, end: bool = False, source: str = "patient1", dev: str = "patient1") -> None:
        session.put(keys.patient_state(ROOM, dev), encode(PatientState(
            source=source, seq=next(seq), stamp_us=now_us(), t_s=float(step), step=step, cp_ug_per_ml=1.0,
            ce_ug_per_ml=1.0, bis_true=80.0, end_of_case=end)))

    state(0)
    bis.wait(lambda m: m.step == 0, what="step 0 measured")
    state(1, end=True, source="intruder")  # on the patient's key, not from the patient
    state(0, end=True)  # the latest step again, now claiming the end
    state(0)  # its re-send: measured again, so the claim above has been handled by now
    bis.wait(lambda m: m.step == 0, since=1, what="step 0 re-sent")
    state(0, end=True)  # an old step
    state(40, end=True)  # far ahead of the case
    bis.wait(lambda m: m.step == 40, what="step 40 measured")
    state(41)
    bis.wait(lambda m: m.step == 41, what="step 41 measured: the monitor is still running")
    assert proc.poll() is None
    assert all(m.step != 1 for m in bis.items)  # the intruder's state was not measured
    state(42, end=True)  # the next step of its patient, ending the case
    bis.wait(lambda m: m.step == 42, what="the last measurement")
    assert proc.wait(30) == 0
    bis.close()


# -- 2. the recorder writes only what its reader reads; bounded state ---------------------------------
def test_a_file_with_more_announced_keys_than_the_reader_accepts_is_kept_readable(tmp_path):
    out = tmp_path / "many.mcap"
    m = McapSession(RecorderConfig(out, compression="none"))
    n_keys = MAX_RECORDING_CHANNELS + 500  # e.g. thousands of valid fake tokens, each with its keys
    data = encode(BisMeasurement(source="m", seq=0, stamp_us=1, t_s=0.0, step=-1, bis=50.0,
                                 signal_quality_pct=99.0, valid=True))
    own = sum(m.write(f"mcps/{ROOM}/monitor/m{i}/bis", "BisMeasurement", True, data, i + 1, i + 1, 0, announced=True)
              for i in range(n_keys))
    m.finish()
    rec = load(out)  # before the fix: refused, "more than 16384 channels"
    assert len({(msg.topic, msg.encoding) for msg in rec.messages}) <= MAX_RECORDING_CHANNELS
    assert MAX_RECORDING_CHANNELS == DEFAULT_LIMITS.max_channels
    assert own == MAX_RECORDING_CHANNELS - writer.CATCH_ALL_ENCODINGS
    assert len(rec.messages) == n_keys  # the rest on the catch-all channel, key kept
    catch_all = [msg for msg in rec.messages if msg.topic.startswith(writer.CATCH_ALL_TOPIC)]
    assert len(catch_all) == n_keys - own
    assert writer.split_catch_all(catch_all[-1].data, True)[0] == f"mcps/{ROOM}/monitor/m{n_keys - 1}/bis"


def test_metadata_records_are_capped_counted_and_the_file_stays_readable(tmp_path):
    out = tmp_path / "meta.mcap"
    m = McapSession(RecorderConfig(out, compression="none"))
    n = DEFAULT_LIMITS.max_metadata_records + 10  # a DeviceInfo flood on a config key, one record each
    kept = sum(m.add_metadata(f"config/mcps/{ROOM}/controller/c1/config/{i}", {"i": str(i)}) for i in range(n))
    m.finish()
    rec = load(out)  # before the fix: refused, "more than 65536 metadata records"
    assert kept == MAX_METADATA_RECORDS and m.meta_not_kept == n - MAX_METADATA_RECORDS
    assert len(m.meta) == MAX_METADATA_RECORDS
    assert len([name for name, _ in rec.metadata if name.startswith("config/")]) == MAX_METADATA_RECORDS


def test_sequence_tracking_is_bounded_and_what_it_does_not_track_is_counted(hub, tmp_path, monkeypatch):
    monkeypatch.setattr(writer, "MAX_SEQ_STREAMS", 50)
    out = tmp_path / "seq.mcap"
    with Recorder(RecorderConfig(out, room=ROOM, net=_net(hub[0]))) as r:
        key = keys.bis(ROOM, "m1")
        for i in range(200):  # one key, a new source in every message
            r._handle_msg(key, encode(BisMeasurement(source=f"src{i}", seq=0, stamp_us=1, t_s=0.0, step=-1,
                                                     bis=50.0, signal_quality_pct=99.0, valid=True)), i + 1)
        assert len(r.next_seq) == 50  # before the fix: 200, one entry per source for ever
        assert r.counts["seq-streams-untracked"] == 150
    acct = load(out).meta("recorder")
    assert acct["seq_streams_untracked"] == "150" and acct["metadata_not_kept"] == "0"
