"""The controller contract (controller.base): parameters round-trip, typed targets, versioned state, the
bumpless handover, and `mcps audit` rebuilding controllers through it alone."""
from __future__ import annotations

import json
from pathlib import Path

import msgspec
import numpy as np
import pytest
from example_controller import ProportionalState
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.base import (
    Controller,
    ControllerError,
    ControllerSetup,
    Observation,
    StateMismatch,
    UnknownParameter,
    Unsupported,
    available,
    create,
    decode_state,
    encode_state,
    switch_algorithm,
)
from controller.model_based import ModelBasedState
from devices.patient.model import PatientBatch, patient_by_id
from mcps.app.audit import audit
from mcps.core import keys
from mcps.core.errors import McpsError
from mcps.core.messages import (
    BisMeasurement,
    ControllerState,
    DeviceInfo,
    Modes,
    PumpCommand,
    PumpStatus,
    encode,
    schema_name,
    schema_versions,
    unset_if_none,
)
from mcps.core.pkpd import mg_per_s_to_ml_per_h
from recorder.reading import Rec, Recording

SETUP = ControllerSetup((patient_by_id(13),), 1.0)

pos = st.floats(0.5, 100.0, allow_nan=False)
OPTIONS = {
    "model-based": st.fixed_dictionaries({}, optional={
        "target_bis": st.floats(30.0, 70.0), "tf1_s": st.floats(0.0, 5.0), "tf2_s": st.floats(0.5, 30.0),
        "tf2_induction_s": st.none() | pos, "induction_band_bis": st.floats(0.0, 10.0),
        "ce_max_ug_per_ml": st.floats(1.0, 20.0)}),
    "pid": st.fixed_dictionaries({}, optional={
        "target_bis": st.floats(30.0, 70.0), "kp_mg_per_s_per_bis": st.floats(0.0, 0.2), "ti_s": pos,
        "td_s": st.floats(0.0, 30.0), "derivative_filter_n": pos, "tt_s": st.none() | pos,
        "ref_tau_s": st.floats(0.0, 120.0)}),
    "tci": st.fixed_dictionaries({}, optional={"target_ce_ug_per_ml": st.floats(0.0, 15.0)}),
    "proportional": st.fixed_dictionaries({}, optional={"target_bis": st.floats(30.0, 70.0),
                                                        "gain_mg_per_s_per_bis": st.floats(0.0, 0.1)}),
}


def observations(n: int = 240, seed: int = 0):
    """A closed-loop-like input sequence: a real patient model driven by a fixed infusion, noisy BIS, a spell of
    invalid samples."""
    pts = PatientBatch((patient_by_id(13),), 1.0)
    rng = np.random.default_rng(seed)
    delivered = np.zeros(1)
    for k in range(n):
        valid = np.array([not (100 <= k < 110)])
        yield Observation(float(k), np.clip(pts.bis() + rng.normal(0, 2, 1), 0, 100), valid, delivered)
        delivered = np.array([1.0 if k < 60 else 0.15])
        pts.step(delivered)


SIGNALS = ("rate_mg_per_s", "target_ce_ug_per_ml", "model_ce_ug_per_ml", "innovation_ug_per_ml")


def same_run(a: Controller, b: Controller, obs, signals: tuple[str, ...] = SIGNALS) -> None:
    for o in obs:
        x, y = a.step(o), b.step(o)
        for f in signals:
            np.testing.assert_array_equal(getattr(x, f), getattr(y, f), err_msg=f"{f} at t={o.t_s}")
        assert x.mode == y.mode and x.mode in Modes.ALL


def test_every_registered_controller_keeps_the_contract():
    assert {"model-based", "pid", "tci", "proportional"} <= set(available())
    for name in available():
        c = create(name, SETUP)
        assert isinstance(c, Controller) and c.name == name
        assert create(name, SETUP, **c.parameters()).parameters() == c.parameters()  # exactly its keyword arguments


@pytest.mark.parametrize("name", sorted(OPTIONS))
@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_parameters_round_trip_rebuilds_an_equal_controller(name, data):
    params = data.draw(OPTIONS[name])
    try:
        c = create(name, SETUP, **params)
    except ControllerError:
        return  # an invalid combination (e.g. tf2_s = 0 with an induction F2): refused when built, nothing to rebuild
    p = c.parameters()
    assert set(params) <= set(p) and all(p[k] == float(v) if v is not None else p[k] is None for k, v in params.items())
    rebuilt = create(name, SETUP, **json.loads(json.dumps(p)))  # as recorded: through JSON
    assert rebuilt.parameters() == p
    same_run(c, rebuilt, observations(150))


def test_model_based_without_induction_schedule_round_trips_none():
    c = create("model-based", SETUP, tf2_induction_s=None)
    assert c.parameters()["tf2_induction_s"] is None
    assert create("model-based", SETUP, **c.parameters()).parameters() == c.parameters()


def test_unknown_parameters_and_targets_an_algorithm_lacks_are_clear_errors():
    with pytest.raises(UnknownParameter, match="no parameter 'gamma'.*takes: target_bis"):
        create("model-based", SETUP, gamma=2.0)
    tci = create("tci", SETUP)
    assert tci.target_bis is None
    with pytest.raises(Unsupported, match="tci: a BIS target is not supported") as e:
        tci.set_target_bis(50.0)
    assert isinstance(e.value, ControllerError) and isinstance(e.value, McpsError)
    with pytest.raises(Unsupported, match="effect-site target"):
        create("model-based", SETUP).set_target_ce(3.0)
    with pytest.raises(Unsupported):
        create("pid", SETUP).set_target_ce(3.0)


@pytest.mark.parametrize("name", sorted(OPTIONS))
def test_state_travels_as_a_named_object_and_a_standby_continues_identically(name):
    active, standby = create(name, SETUP), create(name, SETUP)
    obs = list(observations(200))
    for o in obs[:150]:
        active.step(o)
    state = active.export_state()
    assert state is not None
    obj, schema = encode_state(state)
    assert schema == f"{name}/1" and obj["schema"] == schema
    msg = json.loads(json.dumps(obj))  # as ControllerState.internal_state carries it
    standby.import_state(standby.decode_state(schema, msg))
    # the example plug-in's one-field state carries its rate only (its display model is its own)
    same_run(active, standby, obs[150:], SIGNALS if name != "proportional" else ("rate_mg_per_s",))


def test_a_state_of_another_schema_or_version_is_refused():
    c = create("model-based", SETUP)
    for o in observations(20):
        c.step(o)
    state = c.export_state()
    assert isinstance(state, ModelBasedState) and state.e0_bis is not None
    obj, _ = encode_state(state)
    with pytest.raises(StateMismatch, match="'model-based/2' refused: expected 'model-based/1'"):
        c.decode_state("model-based/2", obj)
    with pytest.raises(StateMismatch, match="expected 'pid/1'"):
        create("pid", SETUP).decode_state("model-based/1", obj)
    with pytest.raises(StateMismatch, match="f1_x1"):
        decode_state(ModelBasedState, "model-based/1", {k: v for k, v in obj.items() if k != "f1_x1"})
    with pytest.raises(StateMismatch):
        c.import_state(ProportionalState(0.5))
    with pytest.raises(StateMismatch):  # a state with a wrong field type
        decode_state(ProportionalState, "proportional/1", {"schema": "proportional/1", "last_rate_mg_per_s": "x"})


def test_model_based_takeover_gives_the_same_numbers_as_the_controller_it_replaced():
    obs = list(observations(400, seed=3))
    old, ref = create("model-based", SETUP), create("model-based", SETUP)
    for o in obs[:250]:
        old.step(o)
        ref.step(o)
    new = switch_algorithm(old, "model-based", SETUP)
    same_run(ref, new, obs[250:])


def test_switches_between_algorithms_are_bumpless_and_keep_the_bis_target():
    obs = list(observations(300))
    for a, b in (("model-based", "pid"), ("pid", "model-based"), ("model-based", "tci"), ("proportional", "pid")):
        old = create(a, SETUP)
        old.set_target_bis(45.0) if a != "tci" else None
        for o in obs[:250]:
            last = old.step(o)
        new = switch_algorithm(old, b, SETUP)
        h = old.handover()
        np.testing.assert_array_equal(new.handover().model_x_ug_per_ml, h.model_x_ug_per_ml)
        assert new.target_bis == (45.0 if b != "tci" else None)
        first = new.step(obs[250])
        if b == "pid":  # its integrator starts at the old last rate (the seed law re-plans on its own model)
            assert abs(first.rate_mg_per_s[0] - last.rate_mg_per_s[0]) <= 0.25 * last.rate_mg_per_s[0] + 0.01, a


# -- audit through the contract ---------------------------------------------------------------------------------------
ROOM, CID = "or1", "controller1"


def rec(key: str, msg, t_ns: int) -> Rec:
    return Rec(topic=key, encoding="json", schema_name=schema_name(type(msg)), log_time=t_ns, publish_time=t_ns,
               sequence=msg.seq, data=encode(msg), channel_metadata={"type": type(msg).__name__})


def session(name: str = "model-based", params: dict | None = None, pause: tuple[int, int] | None = None,
            detail_override: dict | None = None) -> Recording:
    """What a controller process records for a short lockstep case: its configuration, every BIS sample and pump
    report, and per step its state and command (held at the pause's rate while paused)."""
    ctrl = create(name, SETUP, **(params or {}))
    detail = {"algorithm": name, "parameters": json.dumps(ctrl.parameters()), "dt_s": "1.0",
              "patient": json.dumps({f: getattr(patient_by_id(13), f) for f in ("age_yr", "height_cm", "weight_kg", "sex",
                                     "ce50_ug_per_ml", "gamma", "e0_bis", "emax_bis")}),
              "max_rate_mg_per_s": repr(SETUP.max_rate_mg_per_s), "concentration_mg_per_ml": "10.0",
              "pump": "pump1", "monitor": "monitor1", **(detail_override or {})}
    out = [rec(keys.device_config(ROOM, "controller", CID), DeviceInfo(
        source=CID, seq=0, stamp_us=1, kind="controller", room=ROOM, software_version="t", clock="sim", dt_s=1.0,
        schema_versions=schema_versions(), detail=detail), 1)]
    held = None
    for k, o in enumerate(observations(120)):
        t = 10 + 10 * k
        b = BisMeasurement(source="monitor1", seq=k, stamp_us=t, t_s=o.t_s, step=k, bis=float(o.bis[0]),
                           signal_quality_pct=90.0, valid=bool(o.bis_valid[0]))
        cmd = ctrl.step(o)
        rate = float(cmd.rate_mg_per_s[0])
        paused = pause is not None and pause[0] <= k < pause[1]
        if paused and held is None:
            held = rate
        if not paused:
            held = None
        sent = held if paused and held is not None else rate
        mode = Modes.PAUSED if paused else cmd.mode
        out += [rec(keys.bis(ROOM, "monitor1"), b, t),
                rec(keys.controller_state(ROOM, CID), ControllerState(
                    source=CID, seq=k, stamp_us=t + 1, t_s=o.t_s, step=k, algorithm=name, mode=mode,
                    target_bis=unset_if_none(ctrl.target_bis), requested_rate_mg_per_s=sent, input_bis=b.bis,
                    input_bis_valid=b.valid,
                    input_bis_seq=k, input_delivered_mg_per_s=float(o.delivered_mg_per_s[0])), t + 1),
                rec(keys.pump_command(ROOM, "pump1"), PumpCommand(
                    source=CID, seq=k, stamp_us=t + 1, controller_id=CID, t_s=o.t_s, step=k, action="rate",
                    rate_ml_per_h=float(mg_per_s_to_ml_per_h(sent, 10.0))), t + 1),
                rec(keys.pump_status(ROOM, "pump1"), PumpStatus(
                    source="pump1", seq=k, stamp_us=t + 2, t_s=o.t_s, step=k, state="infusing", rate_ml_per_h=0.0,
                    delivered_mg_per_s=1.0 if k < 60 else 0.15, infused_ml=0.0, infused_mg=0.0,
                    remaining_ml=50.0, bolus_remaining_ml=0.0, lease_holder=CID, alarms=[],
                    drug="propofol", concentration_mg_per_ml=10.0), t + 2)]
    return Recording(path=Path("synthetic.mcap"), messages=out, metadata=[], attachments=[],
                     complete=True)


def test_audit_verifies_a_session_with_a_paused_span():
    r = audit(session(pause=(40, 70)))
    assert r.verified and r.samples == 120, r.first_divergence
    states = [msgspec.json.decode(m.data) for m in session(pause=(40, 70)).of_type("ControllerState")]
    assert sum(s["mode"] == Modes.PAUSED for s in states) == 30


def test_audit_rebuilds_none_parameters_and_catches_a_changed_command():
    assert audit(session(params={"tf2_induction_s": None})).verified
    bad = session()
    i = next(i for i, m in enumerate(bad.messages) if m.channel_metadata["type"] == "PumpCommand" and m.sequence == 30)
    d = json.loads(bad.messages[i].data)
    d["rate_ml_per_h"] += 1.0
    bad.messages[i] = Rec(**{**bad.messages[i].__dict__, "data": json.dumps(d).encode()})
    r = audit(bad)
    assert not r.verified and r.samples == 30 and "re-computed" in r.first_divergence


@pytest.mark.parametrize("override,why", [
    ({"algorithm": "bang-bang"}, "unknown controller 'bang-bang'"),
    ({"parameters": json.dumps({"algorithm": "model-based", "gamma": 2.69})}, "no parameter"),
    ({"parameters": json.dumps({"target_bis": 120.0})}, "target BIS must be in"),
    ({"patient": "{}"}, "cannot be rebuilt"),
])
def test_audit_of_an_unbuildable_configuration_is_not_verified_with_the_reason(override, why):
    r = audit(session(detail_override=override))
    assert not r.verified and r.samples == 0
    assert "the recorded controller configuration cannot be rebuilt" in r.first_divergence and why in r.first_divergence
