"""The review's findings in the controller and the node scaffold: what the network sends cannot crash the
controller, disable its feedback, grow its memory, flood its log or alarms, or move its target out of range."""
from __future__ import annotations

import json
import time
from typing import Any

import msgspec
import numpy as np
import pytest
from conftest import free_port, wait_for

from controller import modes
from controller.base import ControllerSetup, Observation, create, encode_state
from controller.discovery import DEFAULT_TRAITS, Incompatible, LoopNeeds, check_compatible
from controller.inputs import InputLimits, SampleGate, Verdict
from controller.node import ControllerNode, ControllerNodeConfig
from controller.pairing import WINDOW_STEPS, Arrival, LockstepPairing
from mcps.core import keys
from mcps.core.errors import McpsError
from mcps.core.messages import BisMeasurement, ControllerState, DeviceInfo, OperatorCommand, encode, now_us, schema_versions
from mcps.core.net import Node, ZenohOptions, open_session
from mcps.core.signing import SigningKey, Verifier

PATIENT = {"age_yr": "38", "height_cm": "169", "weight_kg": "65", "sex": "F"}


def info(kind: str, dev: str = "", **kw: Any) -> DeviceInfo:
    base: dict[str, Any] = dict(source=dev or f"{kind}1", seq=0, stamp_us=0, kind=kind, room="or1",
                                software_version="t", clock="wall", dt_s=1.0, schema_versions=schema_versions())
    if kind == "pump":
        base.update(drug="propofol", concentration_mg_per_ml=10.0, max_rate_ml_per_h=1200.0)
    if kind == "patient":
        base.update(detail=PATIENT)
    base.update(kw)
    return DeviceInfo(**base)


# -- 1: malformed device information is an incompatible device ---------------------------------------------------
@pytest.mark.parametrize("kind,change,reason", [
    ("patient", dict(detail={**PATIENT, "age_yr": "abc"}), "age_yr 'abc' in its information is not a number"),
    ("patient", dict(detail={**PATIENT, "height_cm": "nan"}), "height_cm 'nan'"),
    ("patient", dict(detail={**PATIENT, "weight_kg": "-5"}), "invalid patient demographics: weight_kg"),
    ("patient", dict(detail={**PATIENT, "weight_kg": "200", "height_cm": "100"}), "lean body mass"),
    ("monitor", dict(detail={"bis_min": "80", "bis_max": "20"}), "BIS range 80-20 is not an ordered range"),
    ("monitor", dict(detail={"bis_max": "x"}), "bis_max 'x'"),
    ("monitor", dict(detail={"baseline_bis": "0"}), "baseline BIS 0 outside"),
    ("monitor", dict(detail={"baseline_bis": "inf"}), "baseline_bis 'inf'"),
    ("monitor", dict(dt_s=float("nan")), "sample time nan s"),
    ("pump", dict(concentration_mg_per_ml=float("inf")), "no concentration or rate limit"),
])
def test_information_the_loop_cannot_be_built_from_refuses_the_device(kind, change, reason):
    with pytest.raises(Incompatible, match=reason) as e:
        check_compatible(info(kind, **change), LoopNeeds())
    assert isinstance(e.value, McpsError)


def test_well_formed_information_is_compatible():
    for kind, detail in (("patient", PATIENT), ("monitor", {"bis_min": "0", "bis_max": "100", "baseline_bis": "95"})):
        check_compatible(info(kind, detail=detail), LoopNeeds())
    check_compatible(info("pump"), LoopNeeds())


# -- 2: no single sample can take the gate's references ------------------------------------------------------------
def bis(t_s: float, stamp_us: int, value: float = 50.0) -> BisMeasurement:
    return BisMeasurement(source="monitor1", seq=int(t_s), stamp_us=stamp_us, t_s=t_s, step=-1, bis=value,
                          signal_quality_pct=95.0, valid=True)


def test_a_sample_stamped_far_ahead_of_its_receipt_is_refused_and_moves_nothing():
    g, now = SampleGate(InputLimits()), 1_000_000_000
    g.on_pump_clock(10.0)
    assert g.judge(bis(10.0, now), now).verdict is Verdict.ACCEPT
    g.on_pump_clock(11.0)
    j = g.judge(bis(11.0, (1 << 53) - 1), now + 10**6)
    assert j.verdict is Verdict.AHEAD and not j.verdict.steps and g.alarms.implausible
    assert g.last_stamp_us == now and g.last_t_s == 10.0
    assert g.judge(bis(11.0, now + 10**6), now + 10**6).verdict is Verdict.ACCEPT  # the genuine one is taken
    # a stamp within one period plus the clock-skew allowance is not refused
    g.on_pump_clock(12.0)
    assert g.judge(bis(12.0, now + 3 * 10**6 + 4 * 10**5), now + 2 * 10**6).verdict is Verdict.ACCEPT


def test_a_huge_case_time_is_refused_also_while_the_lead_is_taken_afresh():
    g, ns = SampleGate(InputLimits()), 10**12
    g.on_pump_clock(100.0)
    assert g.judge(bis(40.0, ns), ns).verdict is Verdict.ACCEPT  # the lead: -60 s
    g.on_pump_clock(110.0)  # nothing stepped for more than reanchor_periods: the lead is taken afresh
    j = g.judge(bis(9e8, ns + 1), ns + 1)
    assert j.verdict is Verdict.AHEAD and g.last_t_s == 40.0 and g.lead_s == -60.0
    assert g.judge(bis(50.0, ns + 2), ns + 2).verdict is Verdict.ACCEPT  # the genuine monitor goes on


def test_a_huge_case_time_taken_as_the_first_anchor_holds_genuine_samples_off_only_until_the_reanchor():
    g, ns = SampleGate(InputLimits()), 10**12
    g.on_pump_clock(100.0)
    assert g.judge(bis(9e8, ns), ns).verdict.steps  # the spoofer came first: nothing to compare it with
    verdicts = []
    for k in range(1, 12):
        g.on_pump_clock(100.0 + k)
        verdicts.append(g.judge(bis(40.0 + k, ns + k), ns + k).verdict)
    assert Verdict.ACCEPT in verdicts  # (before the fix every later genuine sample was BACKWARDS)
    first = verdicts.index(Verdict.ACCEPT)
    assert first <= InputLimits().reanchor_periods + 1 and all(v is Verdict.ACCEPT for v in verdicts[first:])


# -- 5: lockstep pairing keeps a window of steps -------------------------------------------------------------------
def test_pairing_keeps_only_steps_within_its_window():
    p = LockstepPairing()
    far = BisMeasurement(source="monitor1", seq=1, stamp_us=1, t_s=0.0, step=1 << 40, bis=50.0,
                         signal_quality_pct=95.0, valid=True)
    assert p.on_bis(far) is Arrival.AHEAD and p.bis_wait == {}
    assert p.on_delivery(1 << 40, 0.1) is Arrival.AHEAD and p.delivered == {}
    edge = msgspec_replace(far, step=WINDOW_STEPS)
    assert p.on_bis(edge) is Arrival.NEW and list(p.bis_wait) == [WINDOW_STEPS]
    for k in range(200):  # a flood of the steps within the window: bounded maps
        p.on_bis(msgspec_replace(far, step=k % (WINDOW_STEPS + 5)))
        p.on_delivery(k, 0.1)
    assert len(p.bis_wait) <= WINDOW_STEPS + 1 and len(p.delivered) <= WINDOW_STEPS + 2
    p.k_next = 50
    assert p.on_delivery(48, 0.1) is Arrival.STALE and p.on_delivery(49, 0.1) is Arrival.NEW


def msgspec_replace(m: BisMeasurement, **kw: Any) -> BisMeasurement:
    return msgspec.structs.replace(m, **kw)


# -- 3: latched alarms -----------------------------------------------------------------------------------------------
def test_a_latch_raises_once_counts_and_clears_after_a_quiet_period():
    latch = modes.Latch()
    assert latch.occur(0.0) and not latch.occur(1.0) and not latch.occur(5.0) and latch.count == 3
    assert not latch.quiet(14.0, 10.0)  # 9 s after the last one
    assert latch.quiet(15.0, 10.0) and not latch.active and not latch.quiet(30.0, 10.0)
    assert latch.occur(31.0)  # a new condition: raised again


# -- in-process nodes on a real Zenoh network ----------------------------------------------------------------------
@pytest.fixture
def net():
    """A hub listening on a free port, and the options of a peer connecting to it."""
    port = free_port()
    hub = open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)))
    yield hub, ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), listen=("tcp/127.0.0.1:0",))  # peers meet directly
    hub.close()


def alarms_of(hub: Any, room: str, kind: str, dev: str) -> tuple[list[dict], Any]:
    got: list[dict] = []
    sub = hub.declare_subscriber(keys.alarm(room, kind, dev), lambda s: got.append(json.loads(s.payload.to_bytes())))
    return got, sub


def raise_until_seen(node: Node, got: list[dict], alarm_id: str) -> None:
    """Raise the alarm until the hub has it (the sessions connect and learn each other's interests
    asynchronously); `got` is emptied."""
    def go() -> bool:
        with node.handling():
            node.raise_alarm(alarm_id, "medium", "c", "t", 1.0)
        return bool(got)
    wait_for(go, what="the alarm", interval_s=0.1)
    time.sleep(0.2)  # (let the repeated raises in flight arrive before the count starts)
    got.clear()


def ack(source: str, alarm_id: str, seq: int, signer: SigningKey | None = None) -> bytes:
    op = OperatorCommand(source=source, seq=seq, stamp_us=now_us(), action="ack-alarm", alarm_id=alarm_id)
    return encode(signer.sign(op) if signer is not None else op)


def test_an_ack_is_taken_once_and_only_from_a_configured_operator(net):
    hub, opts = net
    room = "acks"
    got, sub = alarms_of(hub, room, "pump", "pump1")
    with Node("pump", "pump1", room, opts, operators=("anna",)) as node:
        raise_until_seen(node, got, "pump1.x")
        for k in range(50):  # a flood of acks from a non-operator, and from anna on mallory's key
            hub.put(keys.operator_command(room, "mallory"), ack("mallory", "pump1.x", k))
            hub.put(keys.operator_command(room, "mallory"), ack("anna", "pump1.x", k))
        for k in range(20):  # anna's own ack, repeated
            hub.put(keys.operator_command(room, "anna"), ack("anna", "pump1.x", 100 + k))
        wait_for(lambda: any(a["acknowledged"] for a in got), what="the acknowledgement")
        wait_for(lambda: node.refusals.count("ack refused") == 100, what="every foreign ack counted")
        time.sleep(0.3)  # (the assertion is on a count: late duplicates would show here)
        assert sum(a["acknowledged"] for a in got) == 1 and node.refusals.lines <= 2
        sub.undeclare()


def test_with_a_verifier_an_ack_must_be_signed_by_the_operator(net, tmp_path):
    hub, opts = net
    room = "signedacks"
    anna = SigningKey.generate("operator1")
    got, sub = alarms_of(hub, room, "pump", "pump1")
    with Node("pump", "pump1", room, opts, verifier=Verifier({"operator1": anna.public})) as node:
        raise_until_seen(node, got, "pump1.x")
        hub.put(keys.operator_command(room, "operator1"), ack("operator1", "pump1.x", 1))  # unsigned
        wait_for(lambda: node.refusals.count("ack refused") == 1, what="the unsigned ack refused")
        hub.put(keys.operator_command(room, "operator1"), ack("operator1", "pump1.x", 2, anna))
        wait_for(lambda: any(a["acknowledged"] for a in got), what="the signed acknowledgement")
        sub.undeclare()


def devices(room: str, opts: ZenohOptions, patient: dict[str, str] | None = None) -> list[Node]:
    nodes = [Node("patient", "patient1", room, opts, detail=patient or PATIENT),
             Node("monitor", "monitor1", room, opts, detail={"patient": "patient1"}),
             Node("pump", "pump1", room, opts, fields=dict(drug="propofol", concentration_mg_per_ml=10.0,
                                                            max_rate_ml_per_h=1200.0))]
    for n in nodes:
        n.announce()
    return nodes


def discover(cn: ControllerNode, until: Any, timeout_s: float = 30.0) -> None:
    def step() -> bool:
        with cn.node.handling():
            cn.tick()
        return bool(until())
    wait_for(step, what="discovery", timeout_s=timeout_s)


def test_operator_refusals_are_latched_and_cleared_after_a_quiet_period(net):
    hub, opts = net
    room = "oprefused"
    got, sub = alarms_of(hub, room, "controller", "controller1")
    cn = ControllerNode(ControllerNodeConfig(room=room, net=opts, operator_quiet_s=0.5))
    try:
        wait_for(lambda: list(hub.liveliness().get(keys.any_alive(room), timeout=1.0)), what="controller up")
        for k in range(200):  # a flood of commands from a non-operator
            op = OperatorCommand(source="mallory", seq=k, stamp_us=now_us(), action="set-target-bis", value=45.0)
            hub.put(keys.operator_command(room, "mallory"), encode(op))
        wait_for(lambda: cn.refused_ops.count == 200, what="every refusal counted")
        raised = [a for a in got if a["condition"] == "operator-command-refused"]
        assert len(raised) == 1 and raised[0]["active"] and "'mallory' is not an operator" in raised[0]["text"]
        discover(cn, lambda: any(not a["active"] for a in got if a["condition"] == "operator-command-refused"))
        cleared = [a for a in got if a["condition"] == "operator-command-refused"]
        assert len(cleared) == 2 and cleared[1]["count"] == 200
        assert cn.say.count("operator set-target-bis refused (not an operator)") == 200 and cn.say.lines <= 3
        sub.undeclare()
    finally:
        cn.node.close()


def test_a_malformed_record_refuses_the_patient_with_an_alarm_cleared_when_it_leaves(net):
    hub, opts = net
    room = "badrecord"
    nodes = devices(room, opts, patient={**PATIENT, "age_yr": "abc"})
    got, sub = alarms_of(hub, room, "controller", "controller1")
    cn = ControllerNode(ControllerNodeConfig(room=room, net=opts))
    try:
        discover(cn, lambda: any(a["condition"] == "incompatible-device" for a in got))
        assert not cn.node.stop.is_set() and cn.loop is None  # refused, not crashed
        assert "age_yr 'abc'" in got[0]["text"]
        nodes[0].close()  # the refused patient leaves: the alarm clears
        discover(cn, lambda: any(a["condition"] == "incompatible-device" and not a["active"] for a in got))
        good = Node("patient", "patient1", room, opts, detail=PATIENT)
        good.announce()
        nodes[0] = good
        discover(cn, lambda: cn.loop is not None)
        assert len([a for a in got if a["condition"] == "incompatible-device"]) == 2
        sub.undeclare()
    finally:
        cn.node.close()
        for n in nodes:
            n.close()


def test_a_standby_does_not_take_the_holders_target_outside_the_clinical_range(net):
    hub, opts = net
    room = "peertarget"
    nodes = devices(room, opts)
    got, sub = alarms_of(hub, room, "controller", "controller1")
    cn = ControllerNode(ControllerNodeConfig(room=room, net=opts))
    try:
        discover(cn, lambda: cn.loop is not None)
        assert cn.ctrl is not None and cn.ctrl.target_bis == 50.0
        with cn.node.handling():
            cn.lease.on_status("controller2")  # the pump says controller2 holds its lease: standing by
        peer = create("model-based", ControllerSetup((DEFAULT_TRAITS,), 1.0, 10.0 * 1200.0 / 3600.0))
        peer.step(Observation(0.0, np.array([95.0]), np.array([True]), np.array([0.0])))
        exported = peer.export_state()
        assert exported is not None
        state, schema = encode_state(exported)

        def put(target: float, seq: int) -> None:
            hub.put(keys.controller_state(room, "controller2"), encode(ControllerState(
                source="controller2", seq=seq, stamp_us=now_us(), t_s=float(seq), step=-1,
                algorithm="model-based", mode="closed-loop", target_bis=target, requested_rate_mg_per_s=0.0,
                internal_state=state, state_schema=schema)))
        for k in range(20):
            put(5.0, k)
        wait_for(lambda: cn.refused_target.count == 20, what="the out-of-range targets refused")
        assert cn.ctrl.target_bis == 50.0 and cn.params.get("target_bis") is None
        refused = [a for a in got if a["condition"] == "peer-target-refused"]
        assert len(refused) == 1 and refused[0]["active"] and "BIS target 5" in refused[0]["text"]
        put(45.0, 100)  # in range: taken, and the alarm clears
        wait_for(lambda: cn.ctrl is not None and cn.ctrl.target_bis == 45.0, what="the in-range target taken")
        wait_for(lambda: any(not a["active"] for a in got if a["condition"] == "peer-target-refused"), what="cleared")
        sub.undeclare()
    finally:
        cn.node.close()
        for n in nodes:
            n.close()

