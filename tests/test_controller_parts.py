"""Unit tests of the controller process's pure parts: discovery, lockstep pairing, modes, lease, operator."""
from __future__ import annotations

from typing import Any

import pytest

from controller import modes
from controller import operator as ops
from controller.discovery import Discovery, Incompatible, LoopNeeds, check_compatible, traits_from_record
from controller.lease import Lease
from controller.pairing import Arrival, LockstepPairing
from mcps.core.errors import McpsError
from mcps.core.messages import BisMeasurement, DeviceInfo, Modes, OperatorCommand, schema_versions

PATIENT_DETAIL = {"age_yr": "38", "height_cm": "169", "weight_kg": "65", "sex": "F", "patient": "13"}


def info(kind: str, dev: str, **kw: Any) -> DeviceInfo:
    base: dict[str, Any] = dict(source=dev, seq=0, stamp_us=0, kind=kind, room="or1", software_version="t", clock="wall", dt_s=1.0,
                schema_versions=schema_versions())
    if kind == "pump":
        base.update(drug="propofol", concentration_mg_per_ml=10.0, max_rate_ml_per_h=1200.0)
    if kind == "patient":
        base.update(detail=PATIENT_DETAIL)
    base.update(kw)
    return DeviceInfo(**base)


def bis(step: int, value: float = 60.0, valid: bool = True) -> BisMeasurement:
    return BisMeasurement(source="monitor1", seq=step, stamp_us=0, t_s=float(step), step=step, bis=value,
                          signal_quality_pct=90.0, valid=valid)


# -- discovery ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind,change,reason", [
    ("pump", dict(drug="remifentanil"), "drug 'remifentanil', controller doses 'propofol'"),
    ("pump", dict(concentration_mg_per_ml=0.0), "no concentration or rate limit"),
    ("pump", dict(dt_s=0.5), "sample time 0.5 s, controller needs 1.0 s"),
    ("monitor", dict(clock="sim"), "clock sim, controller runs wall"),
    ("monitor", dict(schema_versions={"BisMeasurement": 3}), "schema BisMeasurement v3, controller speaks v2"),
    ("monitor", dict(schema_versions={}), "no schema versions in its information"),
    ("monitor", dict(schema_versions={"Alarm": 1}), "its schema versions do not list BisMeasurement"),
    ("pump", dict(schema_versions={"PumpStatus": 1}), "do not list PumpCommand, PumpAnswer"),
    ("patient", dict(detail={"age_yr": "38"}), "record lacks height_cm"),
    ("patient", dict(detail={**PATIENT_DETAIL, "sex": "x"}), "sex 'x' in its record"),
])
def test_incompatible_devices_are_refused_with_the_reason(kind, change, reason):
    with pytest.raises(Incompatible, match=reason) as e:
        check_compatible(info(kind, f"{kind}1", **change), LoopNeeds())
    assert isinstance(e.value, McpsError) and str(e.value).startswith(f"{kind} {kind}1: ")


def test_discovery_selects_compatible_devices_and_remembers_refusals_until_they_leave():
    d = Discovery(LoopNeeds())
    for kind in ("patient", "monitor", "pump"):
        d.presence(kind, f"{kind}1", f"mcps/or1/{kind}/{kind}1/alive", True)
    d.presence("pump", "pump0", "mcps/or1/pump/pump0/alive", True)
    assert d.candidates()[:1] == [("patient", "patient1")] and ("pump", "pump0") in d.candidates()
    c = d.choose("pump", [info("pump", "pump0", drug="ketamine")])
    assert c.selected is None and len(c.refused) == 1 and "ketamine" in str(c.refused[0].refusal)
    assert ("pump", "pump0") not in d.candidates()  # not asked again while it stays
    assert d.refusal() == ("closed loop refused: missing patient, monitor, pump "
                           "(incompatible: pump pump0: drug 'ketamine', controller doses 'propofol')")
    assert d.refusal() is None  # said once until it changes
    assert d.choose("patient", [info("patient", "patient1")]).selected is not None
    monitor = info("monitor", "monitor1", detail={"patient": "patient1"})  # it announces the patient it measures
    assert d.choose("monitor", [monitor]).selected == monitor
    assert d.choose("pump", [info("pump", "pump1")]).selected is not None
    assert d.complete and d.source("pump") == "pump1" and d.candidates() == []
    assert traits_from_record(d.selected["patient"]).weight_kg == 65.0
    # a pump that comes back with another concentration is refused mid-case
    assert d.presence("pump", "pump1", "k", False) and d.missing() == ["pump"]
    d.presence("pump", "pump1", "k", True)
    again = d.choose("pump", [info("pump", "pump1", concentration_mg_per_ml=20.0)], concentration_in_use_mg_per_ml=10.0)
    assert again.selected is None and "concentration changed mid-case" in str(again.refused[0].refusal)
    assert not d.presence("pump", "pump0", "k", False)  # a refused device leaving: nothing was selected
    assert ("pump", "pump0") not in d.candidates()


# -- lockstep pairing -----------------------------------------------------------------------------------------------
def test_pairing_decides_each_step_once_in_order_on_its_bis_and_the_delivery_before():
    p = LockstepPairing()
    assert p.on_bis(bis(1)) is Arrival.NEW
    assert list(p.ready()) == []  # step 0 first
    assert p.on_bis(bis(0)) is Arrival.NEW
    got = list(p.ready())
    assert [(m.step, d) for m, d in got] == [(0, 0.0)]  # step 1 waits for the delivery of step 0
    p.on_delivery(0, 0.25)
    assert [(m.step, d) for m, d in p.ready()] == [(1, 0.25)]
    assert p.k_next == 2 and p.bis_wait == {} and p.delivered == {}


def test_pairing_tells_a_resent_sample_from_a_stale_one():
    p = LockstepPairing()
    for k in range(3):
        p.on_bis(bis(k))
        p.on_delivery(k, 0.1)
        list(p.ready())
    assert p.k_next == 3
    assert p.on_bis(bis(2)) is Arrival.RESENT  # the step just decided: answer it again
    assert p.on_bis(bis(1)) is Arrival.STALE
    assert p.bis_wait == {}


# -- modes ----------------------------------------------------------------------------------------------------------
def test_invalid_bis_enters_fallback_with_an_alarm_and_valid_bis_leaves_it():
    d = modes.on_sample(Modes.CLOSED_LOOP, Modes.FALLBACK, False, False, False, "model-based")
    assert d.loop_mode == Modes.FALLBACK and d.published == Modes.FALLBACK
    assert [(a.condition, a.priority, a.active) for a in d.alarms] == [("bis-invalid", "medium", True)]
    d = modes.on_sample(Modes.FALLBACK, Modes.FALLBACK, False, False, False, "model-based")
    assert d.loop_mode == Modes.FALLBACK and d.alarms == ()  # raised once
    d = modes.on_sample(Modes.FALLBACK, Modes.CLOSED_LOOP, True, False, False, "model-based")
    assert d.loop_mode == Modes.CLOSED_LOOP and [a.active for a in d.alarms] == [False]


def test_published_mode_is_the_algorithms_overridden_by_fallback_pause_and_standby():
    assert modes.on_sample(Modes.CLOSED_LOOP, Modes.TCI, True, False, False, "tci").published == Modes.TCI
    assert modes.on_sample(Modes.CLOSED_LOOP, Modes.HOLD_LAST_RATE, False, False, False, "pid").published \
        == Modes.FALLBACK
    assert modes.on_sample(Modes.FALLBACK, Modes.FALLBACK, False, True, False, "x").published == Modes.PAUSED
    assert modes.on_sample(Modes.CLOSED_LOOP, Modes.CLOSED_LOOP, True, True, True, "x").published == Modes.STANDBY
    assert modes.on_ready(Modes.WAITING_FOR_DEVICES) == Modes.CLOSED_LOOP
    assert modes.on_ready(Modes.WAITING_FOR_DEVICES, standby=True) == Modes.STANDBY  # never closed loop first
    assert modes.on_ready(Modes.FALLBACK) == Modes.FALLBACK


def test_device_absence_alarms_are_raised_and_cleared_under_one_id():
    assert modes.device_left("monitor", "m1", loop_built=False) is None
    for kind, prio in (("pump", "high"), ("monitor", "medium")):
        left, back = modes.device_left(kind, "d1", True), modes.device_back(kind, "d1", True)
        assert left is not None and back is not None
        assert (left.suffix, left.condition, left.priority, left.active) == (back.suffix, back.condition, prio, True)
        assert back.active is False
    assert modes.device_left("patient", "p1", True) is None


# -- lease ----------------------------------------------------------------------------------------------------------
def test_standby_while_another_live_controller_holds_the_lease_and_take_over_when_it_goes():
    ls = Lease("controller2")
    assert not ls.status_seen  # (the node commands only once the pump has named its holder)
    ls.on_status("controller1")
    assert ls.status_seen and ls.standby  # the pump's holder counts before its liveliness token reaches us
    ls.presence("controller1", True)
    ls.on_status("controller1")
    assert ls.standby and ls.tracks("controller1", "model-based", "model-based")
    assert not ls.tracks("controller1", "pid", "model-based") and not ls.tracks("controller3", "model-based",
                                                                                 "model-based")
    assert ls.presence("controller1", False) is True and not ls.standby and ls.holder == ""
    ls.on_status("controller1")
    assert not ls.standby  # the pump has not noticed yet: a holder whose token went does not count
    ls.presence("controller1", True)
    ls.on_status("controller1")
    assert ls.standby  # it came back
    ls.on_status("controller2")
    assert not ls.standby  # we hold it ourselves


# -- operator -------------------------------------------------------------------------------------------------------
SIT = ops.Situation(built=True, ready=True, standby=False, concentration_mg_per_ml=10.0, last_rate_ml_per_h=360.0,
                    algorithms=("model-based", "pid", "tci"))


def op(action: Any, value: float = 0.0, algorithm: str = "") -> OperatorCommand:
    return OperatorCommand(source="operator1", seq=0, stamp_us=0, action=action, value=value, algorithm=algorithm)


def test_operator_commands_become_actions():
    assert ops.decide(op("set-target-bis", 45.0), SIT) == ops.SetTargetBis(45.0)
    assert ops.decide(op("set-target-ce", 3.0), SIT) == ops.SetTargetCe(3.0)
    assert ops.decide(op("pause"), SIT) == ops.Pause(1.0)  # 360 mL/h of 10 mg/mL held: 1 mg/s
    assert ops.decide(op("resume"), SIT) == ops.Resume()
    assert ops.decide(op("bolus", 20.0), SIT) == ops.Bolus(2.0)  # 20 mg of 10 mg/mL
    assert ops.decide(op("switch-algorithm", algorithm="pid"), SIT) == ops.Switch("pid")
    assert ops.decide(op("ack-alarm"), SIT) == ops.Ignore()


def test_operator_commands_are_refused_with_reasons():
    unknown = ops.decide(op("switch-algorithm", algorithm="bang-bang"), SIT)
    assert isinstance(unknown, ops.Refused) and "unknown algorithm 'bang-bang'" in unknown.reason
    waiting = ops.Situation(False, False, False, 0.0, 0.0, SIT.algorithms)
    for action in ("set-target-bis", "pause", "bolus"):
        r = ops.decide(op(action, 45.0), waiting)
        assert isinstance(r, ops.Refused) and "waiting for its devices" in r.reason
    standby = ops.decide(op("bolus", 20.0), ops.Situation(True, True, True, 10.0, 0.0, SIT.algorithms))
    assert isinstance(standby, ops.Refused) and "standing by" in standby.reason
    no_pump = ops.decide(op("bolus", 20.0), ops.Situation(True, False, False, 10.0, 0.0, SIT.algorithms))
    assert isinstance(no_pump, ops.Refused) and "no pump" in no_pump.reason
    assert ops.decide(op("switch-algorithm", algorithm="pid"), waiting) == ops.Switch("pid")  # before the build too
