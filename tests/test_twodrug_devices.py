"""Two drugs at the devices: a remifentanil pump under its own drug-library entry and a two-drug patient
following a propofol and a remifentanil pump, on real processes (`mcps pump`, `mcps patient`) on the lockstep
clock, the test playing the controller over Zenoh (tcp/127.0.0.1, multicast off: the conftest hub).

The two-drug patient is checked against its pure core, `mcps.core.twodrug.TwoDrugBatch`, stepped in process on
the rates the pumps reported as delivered (remifentanil ug/s = mg/s x 1000), bit for bit. A patient without a
remifentanil pump is today's patient: tests/test_device_lockstep.py and tests/test_network.py hold it to
`PatientBatch` and the in-process runner.
"""
from __future__ import annotations

import itertools
import subprocess
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from conftest import Inbox, wait_alive

from devices.patient.model import TruthError, patient_by_id, two_drug_truth
from devices.patient.node import ANY_PUMP, PatientNode, PatientNodeConfig, PumpRoles
from devices.pump.library import DRUG_LIBRARY, UnknownDrugError, drug_entry
from devices.pump.model import DrugLibraryEntry
from mcps.core import keys
from mcps.core.messages import (
    PROPOFOL,
    REMIFENTANIL,
    DeviceInfo,
    PatientState,
    PumpAnswer,
    PumpCommand,
    PumpStatus,
    encode,
    history_chunks,
    now_us,
)
from mcps.core.net import ZenohOptions, replies
from mcps.core.twodrug import TwoDrugBatch

ROOM, CTL = "or1", "ctl1"
REMI = DRUG_LIBRARY[REMIFENTANIL]


# -- pure parts: the library and the pump roles -----------------------------------------------------------
def test_the_library_holds_propofol_unchanged_and_remifentanil_at_50_ug_per_ml():
    assert DRUG_LIBRARY[PROPOFOL] == DrugLibraryEntry()
    assert (REMI.drug, REMI.concentration_mg_per_ml) == (REMIFENTANIL, 0.05)
    assert REMI.max_rate_mg_per_s * 1000.0 == pytest.approx(16.67, abs=0.01)  # ug/s: the MISO PID's limit
    assert (REMI.max_bolus_ml * REMI.concentration_mg_per_ml, REMI.max_dose_mg_per_h) == (0.1, 12.0)
    with pytest.raises(UnknownDrugError, match=r"drug 'ketamine' is not in .* \(known: propofol, remifentanil\)"):
        drug_entry("ketamine")


def test_pump_roles_tell_the_pumps_apart_by_the_drug_their_statuses_name():
    one = PumpRoles()  # propofol-only: the room's single pump is taken on its presence, a guess
    assert one.presence("pump2", True) == "pump2"
    assert one.role("pump2", REMIFENTANIL)[:2] == ("", "wrong drug")  # it was a remifentanil pump: guess dropped
    assert one.role("pump1", PROPOFOL) == (PROPOFOL, "", "") and one.bound == {PROPOFOL: "pump1"}
    r = PumpRoles(remifentanil=ANY_PUMP)  # two drugs: bound by the drugs the statuses name, never on presence
    assert r.presence("pump2", True) == "" and r.presence("pump1", True) == ""
    assert r.role("pump1", PROPOFOL) == (PROPOFOL, "", "")
    assert r.role("pump2", REMIFENTANIL) == (REMIFENTANIL, "", "")
    assert r.bound == {REMIFENTANIL: "pump2", PROPOFOL: "pump1"}
    drug, reason, why = r.role("pump1", REMIFENTANIL)  # a status of the propofol pump naming remifentanil
    assert (drug, reason) == ("", "wrong drug") and "followed as the propofol pump" in why
    assert r.role("pump3", PROPOFOL)[:2] == ("", "other pump")  # a second propofol pump does not take over
    assert r.bound == {REMIFENTANIL: "pump2", PROPOFOL: "pump1"}


def test_configured_roles_follow_their_pumps_only_and_a_propofol_only_patient_takes_no_remifentanil():
    r = PumpRoles("pump1", "pump2")
    assert r.role("pump1", PROPOFOL)[0] == PROPOFOL and r.role("pump2", REMIFENTANIL)[0] == REMIFENTANIL
    assert r.role("pump2", PROPOFOL)[1] == "wrong drug" and r.role("pump1", REMIFENTANIL)[1] == "wrong drug"
    one = PumpRoles()
    assert one.drugs == (PROPOFOL,)
    assert one.role("pump2", REMIFENTANIL) == ("", "wrong drug", "it names 'remifentanil', a drug this patient "
                                                                 "does not take")
    assert one.role("pump1", PROPOFOL)[0] == PROPOFOL


def test_a_two_drug_patient_refuses_the_eleveld_truth():
    with pytest.raises(TruthError, match="'eleveld' splits its Hill slope at Ce50 and has no two-drug"):
        two_drug_truth(patient_by_id(13), "eleveld")
    assert two_drug_truth(patient_by_id(13), "schnider-bouillon").truth == "schnider-bouillon"


def test_the_commands_refuse_an_unknown_drug_and_a_two_drug_eleveld_patient():
    for args, message in ((["pump", "--drug", "ketamine"], "error: --drug 'ketamine' is not in the pump's drug "
                                                           "library: choose one of propofol, remifentanil"),
                          (["patient", "--remifentanil-pump", "pump2", "--truth", "eleveld"],
                           "'eleveld' splits its Hill slope at Ce50 and has no two-drug response surface")):
        res = subprocess.run([sys.executable, "-m", "mcps", *args], capture_output=True, text=True, timeout=120,
                             stdin=subprocess.DEVNULL)
        assert res.returncode == 2, res.stderr
        assert message in res.stderr and "Traceback" not in res.stderr


# -- real processes -------------------------------------------------------------------------------------
class Pump:
    """The test's side of one lockstep pump: commands for its current step, its answers and statuses."""

    def __init__(self, procs: Any, session: Any, dev: str, *args: str, drug: str = PROPOFOL) -> None:
        self.session, self.dev, self.drug = session, dev, drug
        self.answers = Inbox(session, keys.pump_answer(ROOM, dev), PumpAnswer)
        self.status = Inbox(session, keys.pump_status(ROOM, dev), PumpStatus)
        self.seq = itertools.count(1)
        self.k = 0
        proc = procs.start(dev, "pump", "--clock", "sim", "--id", dev, "--drug", drug, *args)
        wait_alive(session, keys.alive(ROOM, "pump", dev), proc=proc)

    def step(self, rate_ml_per_h: float) -> tuple[PumpAnswer, PumpStatus]:
        """Command a rate for the pump's current step; its answer and its status for that step."""
        n_a, n_s, seq, k = len(self.answers), len(self.status), next(self.seq), self.k
        self.session.put(keys.pump_command(ROOM, self.dev), encode(PumpCommand(
            source=CTL, seq=seq, stamp_us=now_us(), controller_id=CTL, t_s=float(k), step=k, action="rate",
            rate_ml_per_h=rate_ml_per_h)))
        answer = self.answers.wait(lambda a: a.command_seq == seq, since=n_a, what=f"{self.dev}'s answer {seq}")
        status = self.status.wait(lambda s: s.step == k and s.drug == self.drug, since=n_s,  # not a forged one
                                  what=f"{self.dev}'s status of step {k}")
        self.k += 1
        return answer, status


@pytest.fixture
def controller_token(hub):
    token = hub[1].liveliness().declare_token(keys.alive(ROOM, "controller", CTL))  # the pumps' lease holder
    yield
    token.undeclare()


def test_a_remifentanil_pump_names_its_drug_and_keeps_its_own_library_limits(procs, hub, controller_token):
    session = hub[1]
    pump = Pump(procs, session, "pump2", "--dt", "60", drug=REMIFENTANIL)
    info = next(replies(session, keys.info(ROOM, "pump", "pump2"), DeviceInfo, 5.0))
    assert (info.drug, info.concentration_mg_per_ml, info.max_rate_ml_per_h, info.max_bolus_ml) == (
        REMIFENTANIL, 0.05, REMI.max_rate_ml_per_h, REMI.max_bolus_ml)
    refused, s0 = pump.step(1300.0)  # over remifentanil's 1200 mL/h
    assert not refused.accepted and "exceeds the drug library maximum 1200.0 mL/h" in refused.reason
    assert (s0.drug, s0.concentration_mg_per_ml, s0.delivered_mg_per_s) == (REMIFENTANIL, 0.05, 0.0)
    statuses = []
    for _ in range(14):  # one-minute steps of 1200 mL/h: 20 mL = 1 mg each, the limit 12 mg in any hour
        answer, s = pump.step(1200.0)
        statuses.append(s)
        assert s.drug == REMIFENTANIL and s.concentration_mg_per_ml == 0.05
        if "dose-limit" in s.alarms:
            break
        assert answer.accepted and s.delivered_mg_per_s == pytest.approx(1200.0 * 0.05 / 3600.0)
    hit = statuses[-1]
    assert "dose-limit" in hit.alarms and hit.infused_mg == pytest.approx(12.0, rel=1e-6)  # remifentanil's own
    assert len(statuses) == 12  # propofol's 3000 mg an hour would not have stopped it


def _state_of(core: TwoDrugBatch, k: int) -> dict[str, Any]:
    x, xr = core.x[0], core.xr[0]
    return dict(t_s=float(k), step=k, cp_ug_per_ml=float(max(x[0], 0.0)), ce_ug_per_ml=float(max(x[3], 0.0)),
                bis_true=float(core.bis()[0]), stimulation_bis=0.0,
                cp_remifentanil_ng_per_ml=float(max(xr[0], 0.0)), ce_remifentanil_ng_per_ml=float(max(xr[3], 0.0)))


def _at(k: int) -> Callable[[PatientState], bool]:
    return lambda s: s.step == k


def _fields(s: PatientState) -> dict[str, Any]:
    return {f: getattr(s, f) for f in ("t_s", "step", "cp_ug_per_ml", "ce_ug_per_ml", "bis_true", "stimulation_bis",
                                       "cp_remifentanil_ng_per_ml", "ce_remifentanil_ng_per_ml")}


@pytest.mark.parametrize("patient_args", [("--pump", "pump1", "--remifentanil-pump", "pump2"),
                                          ("--remifentanil-pump", "any")], ids=["named", "by-drug"])
def test_a_two_drug_patient_in_lockstep_equals_its_core_on_what_both_pumps_delivered(procs, hub, controller_token,
                                                                                      patient_args):
    session = hub[1]
    states = Inbox(session, keys.patient_state(ROOM, "patient1"), PatientState)
    propofol = Pump(procs, session, "pump1")
    remi = Pump(procs, session, "pump2", drug=REMIFENTANIL)
    steps = 6
    proc = procs.start("patient", "patient", "--clock", "sim", "--patient", "13", "--duration-min", str(steps / 60),
                       *patient_args)
    wait_alive(session, keys.alive(ROOM, "patient", "patient1"), proc=proc)
    ref = TwoDrugBatch((patient_by_id(13),), 1.0)
    # propofol and remifentanil mL/h per step (remifentanil 300 mL/h = 4.17 ug/s), remifentanil's pump first
    # from step 3 on: the order the two statuses arrive in changes nothing
    plan = [(240.0, 300.0), (240.0, 0.0), (120.0, 600.0), (0.0, 150.0), (60.0, 60.0), (0.0, 0.0)]
    for k, (p_rate, r_rate) in enumerate(plan):
        s = states.wait(_at(k), what=f"the patient's step {k}")
        assert _fields(s) == _state_of(ref, k)
        first, second = ((propofol, p_rate), (remi, r_rate)) if k < 3 else ((remi, r_rate), (propofol, p_rate))
        a1, st1 = first[0].step(first[1])
        n = len(states)
        # one pump has reported step k: the patient re-sends step k (twice, 0.2 s apart) and does not step
        states.wait(_at(k), since=n, what=f"step {k} re-sent")
        states.wait(_at(k), since=len(states), what=f"step {k} re-sent again")
        assert all(s.step <= k for s in states.items)
        if k == 1:  # a status on the remifentanil pump's key naming propofol: ignored, never stepped on
            session.put(keys.pump_status(ROOM, "pump2"), encode(PumpStatus(
                source="pump2", seq=999, stamp_us=now_us(), t_s=1.0, step=1, state="infusing",
                rate_ml_per_h=1200.0, delivered_mg_per_s=3.3, infused_ml=0.0, infused_mg=0.0, remaining_ml=500.0,
                bolus_remaining_ml=0.0, lease_holder=CTL, alarms=[], drug=PROPOFOL, concentration_mg_per_ml=10.0)))
        a2, st2 = second[0].step(second[1])
        assert a1.accepted and a2.accepted
        by_drug = {st.drug: st.delivered_mg_per_s for st in (st1, st2)}
        assert set(by_drug) == {PROPOFOL, REMIFENTANIL}
        ref.step(np.array([by_drug[PROPOFOL]]), np.array([by_drug[REMIFENTANIL] * 1000.0]))
        if k + 1 < steps:
            s = states.wait(_at(k + 1), what=f"the patient's step {k + 1}")
            assert _fields(s) == _state_of(ref, k + 1)
    assert ref.xr[0, 0] > 1.0 and ref.xr[0, 3] > 0.0 and ref.x[0, 3] > 0.0  # ng/mL, ug/mL: both drugs given
    last = states.wait(lambda s: s.end_of_case, what="the end-of-case state")
    assert _fields(last) == _state_of(ref, steps)  # the end-of-case state: after both pumps stopped
    assert proc.wait(30) == 0
    log = procs.log("patient")
    assert "ignoring the status of pump2" in log and "it names 'propofol' and is followed as the remifentanil" in log
    assert "no stopped status from pump" not in log  # it waited for both pumps to stop, and both did
    for pump in (propofol, remi):
        assert pump.status.wait(lambda s: s.state == "stopped", what=f"{pump.dev} stopped").rate_ml_per_h == 0.0
    states.close()


# -- a restarted two-drug patient -----------------------------------------------------------------------
def _serve_history(session: Any, dev: str, rates: list[float]) -> Any:
    """Answer history queries on `dev`'s key as a pump does, with these delivered mg/s."""
    chunks = history_chunks(dev, 1.0, rates, "wall", float(len(rates)), now_us())
    return session.declare_queryable(keys.pump_history(ROOM, dev),
                                     lambda q: [q.reply(q.key_expr, encode(c)) for c in chunks])


@pytest.mark.parametrize("remifentanil_pump", ["pump2", ANY_PUMP])
def test_a_restarted_two_drug_patient_resumes_from_both_pumps_histories_when_both_are_named(hub, remifentanil_pump):
    port, session = hub
    propofol = [2.0] * 30 + [0.5] * 90  # mg/s per second: 120 s of the case so far
    remi = [0.01] * 60 + [0.004] * 59  # mg/s (10 and 4 ug/s); one step shorter (its pump's tick not yet come)
    serving = [_serve_history(session, "pump1", propofol), _serve_history(session, "pump2", remi)]
    tokens = [session.liveliness().declare_token(keys.alive(ROOM, "pump", p)) for p in ("pump1", "pump2")]
    cfg = PatientNodeConfig(patient_by_id(13), room=ROOM, clock="wall", pump_id="pump1",
                            remifentanil_pump=remifentanil_pump,
                            net=ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), listen=("tcp/127.0.0.1:0",)))
    try:
        with PatientNode(cfg) as patient:
            assert patient.two is not None
            if remifentanil_pump == ANY_PUMP:  # a history does not name its drug: no resume without both ids
                assert patient.k == 0 and not patient.two.x.any() and not patient.two.xr.any()
                return
            ref = TwoDrugBatch((patient_by_id(13),), 1.0)
            for i, p in enumerate(propofol):
                ref.step(np.array([p]), np.array([(remi[i] if i < len(remi) else 0.0) * 1000.0]))
            assert patient.k == patient.k0 == len(propofol)
            assert np.array_equal(patient.two.x, ref.x) and np.array_equal(patient.two.xr, ref.xr)
            assert patient.two.xr[0, 3] > 1.0  # ng/mL: the remifentanil given so far is in its state
    finally:
        for t in tokens:
            t.undeclare()
        for q in serving:
            q.undeclare()
