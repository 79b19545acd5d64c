"""The lockstep re-send answers of the patient and the BIS monitor at node level: real `mcps patient`
and `mcps monitor` processes on the sim clock, the test playing their neighbours over Zenoh.

README: "Lost or late messages are covered by re-sending the current step every 0.2 s; a re-sent step
gets the same answer (noise is drawn once per step)". Each node is checked against its pure core
stepped in process, bit for bit.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from conftest import Inbox, wait_alive

from devices.monitor.model import BandLimitedNoise, BisMonitor, disturbance_by_name, noise_rng
from devices.patient.model import PatientBatch, patient_by_id
from mcps.core import keys
from mcps.core.messages import BisMeasurement, Message, PatientState, PumpStatus, encode, now_us

ROOM = "or1"


def _fields(m: Message) -> dict[str, Any]:
    """A message's content apart from its numbering and stamp (what a re-send may change)."""
    return {f: getattr(m, f) for f in m.__struct_fields__ if f not in ("seq", "stamp_us")}


def _pump_status(step: int, delivered_mg_per_s: float, seq: int) -> bytes:
    return encode(PumpStatus(source="pump1", seq=seq, stamp_us=now_us(), t_s=float(step), step=step,
                             state="infusing", rate_ml_per_h=delivered_mg_per_s * 360.0,
                             delivered_mg_per_s=delivered_mg_per_s, infused_ml=0.0, infused_mg=0.0, remaining_ml=500.0,
                             bolus_remaining_ml=0.0, lease_holder="controller1", alarms=[],
                             drug="propofol", concentration_mg_per_ml=10.0))


def test_patient_re_sends_its_step_unchanged_and_steps_only_on_the_pumps_status(procs, hub):
    session = hub[1]
    states = Inbox(session, keys.patient_state(ROOM, "patient1"), PatientState)
    proc = procs.start("patient", "patient", "--clock", "sim", "--patient", "13", "--duration-min", "0.05")  # 3 steps
    wait_alive(session, keys.alive(ROOM, "patient", "patient1"), proc=proc)
    ref = PatientBatch((patient_by_id(13),), 1.0)

    def expect(step: int) -> dict[str, Any]:
        x = ref.x[0]
        return dict(source="patient1", t_s=float(step), step=step, cp_ug_per_ml=float(max(x[0], 0.0)), ce_ug_per_ml=float(max(x[3], 0.0)),
                    bis_true=float(ref.bis()[0]), stimulation_bis=disturbance_by_name("none").at(float(step)),
                    cp_remifentanil_ng_per_ml=0.0, ce_remifentanil_ng_per_ml=0.0,  # a propofol-only patient
                    simulation_truth=True, end_of_case=step >= 3)

    # waiting for the pump, the patient re-sends step 0 every 0.2 s: the same state each time
    states.wait(lambda s: True, since=2, what="step 0 sent three times")
    first = [s for s in states.items if s.step == 0]
    assert len(first) >= 3 and all(_fields(s) == _fields(first[0]) for s in first)
    assert [s.seq for s in first] == list(range(first[0].seq, first[0].seq + len(first)))  # numbered anew
    assert _fields(first[0]) == expect(0)

    put = lambda data: session.put(keys.pump_status(ROOM, "pump1"), data)  # noqa: E731
    put(_pump_status(0, 2.0, 0))
    ref.step(np.array([2.0]))
    s1 = states.wait(lambda s: s.step == 1, what="step 1")
    assert _fields(s1) == expect(1)
    put(_pump_status(0, 5.0, 1))  # the pump's status for step 0 again, late and different: already used
    put(_pump_status(1, 1.0, 2))
    ref.step(np.array([1.0]))
    s2 = states.wait(lambda s: s.step == 2, what="step 2")
    assert _fields(s2) == expect(2)  # stepped on 2.0 then 1.0 mg/s: the late status changed nothing
    n = len(states)
    states.wait(lambda s: s.step == 2, since=n, what="step 2 re-sent")
    assert all(_fields(s) == _fields(s2) for s in states.items[n:] if s.step == 2)
    put(_pump_status(2, 0.0, 3))
    ref.step(np.array([0.0]))
    last = states.wait(lambda s: s.step == 3, what="the last step")
    assert _fields(last) == expect(3) and last.end_of_case
    assert procs.procs["patient"].wait(30) == 0  # the case is over: the patient ends by itself
    states.close()


def test_monitor_answers_a_re_sent_state_with_the_same_measurement(procs, hub):
    session = hub[1]
    bis = Inbox(session, keys.bis(ROOM, "monitor1"), BisMeasurement)
    proc = procs.start("monitor", "monitor", "--clock", "sim", "--noise-seed", "1", "--noise-stream", "13")
    wait_alive(session, keys.alive(ROOM, "monitor", "monitor1"), proc=proc)
    ref = BisMonitor(BandLimitedNoise(noise_rng(1, 13), 1.0, 3.0))
    seq = iter(range(100))

    def state(step: int, bis_true: float, end: bool = False, stimulation_bis: float = 0.0) -> None:
        session.put(keys.patient_state(ROOM, "patient1"), encode(PatientState(
            source="patient1", seq=next(seq), stamp_us=now_us(), t_s=float(step), step=step, cp_ug_per_ml=1.0,
            ce_ug_per_ml=1.0, bis_true=bis_true, stimulation_bis=stimulation_bis, end_of_case=end)))

    def expect(step: int, bis_true: float, stimulation_bis: float = 0.0) -> dict[str, Any]:
        r = ref.measure(bis_true, stimulation_bis)
        return dict(source="monitor1", t_s=float(step), step=step, bis=r.bis, signal_quality_pct=r.signal_quality_pct, valid=r.valid, signature="")

    state(0, 90.0)
    m0 = bis.wait(lambda m: m.step == 0, what="the measurement of step 0")
    assert _fields(m0) == expect(0, 90.0)
    state(0, 90.0)  # re-sent: the same reading, noise not drawn again
    again = bis.wait(lambda m: m.seq > m0.seq, what="the answer to the re-sent state")
    assert _fields(again) == _fields(m0)
    state(1, 60.0, stimulation_bis=20.0)  # the patient's stimulation is added to its drug effect
    m1 = bis.wait(lambda m: m.step == 1, what="the measurement of step 1")
    assert _fields(m1) == expect(1, 60.0, 20.0)  # the next draw of the noise, as in process
    assert m1.bis != m0.bis
    n = len(bis)
    state(0, 90.0)  # an old step re-sent late: no answer
    state(1, 60.0, stimulation_bis=20.0)  # the current step re-sent: the same answer
    got = bis.wait(lambda m: True, since=n, what="the answer to the re-sent step 1")
    assert _fields(got) == _fields(m1)
    state(2, 70.0, end=True)
    m2 = bis.wait(lambda m: m.step == 2, what="the last measurement")
    assert _fields(m2) == expect(2, 70.0)
    assert procs.procs["monitor"].wait(30) == 0  # the patient's end of case ends the monitor
    assert [m.step for m in bis.items[n:]] == [1, 2]  # and the late step 0 was never answered
    bis.close()
