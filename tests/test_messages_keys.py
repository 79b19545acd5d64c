"""Key expressions (one module, set relations as zenoh's keyexpr tests check them) and the schema files."""
from __future__ import annotations

import json
import os
from pathlib import Path

import jsonschema
import pytest
import zenoh

from mcps.core import keys
from mcps.core.messages import (
    MESSAGE_TYPES,
    BisMeasurement,
    ControllerHistory,
    ControllerState,
    PatientState,
    PumpCommand,
    PumpStatus,
    decode,
    encode,
    schema_name,
    schema_versions,
)
from mcps.core.schema_files import check_files

ROOT = Path(__file__).resolve().parents[1]


def test_schema_files_are_generated_from_the_code_and_current():
    assert check_files(ROOT / "schemas") == []
    assert {p.stem for p in (ROOT / "schemas").glob("*.json")} == {t.__name__ for t in MESSAGE_TYPES}


def test_schema_files_validate_what_the_code_encodes_and_refuse_what_it_refuses():
    schema = json.loads((ROOT / "schemas" / "BisMeasurement.json").read_text())
    v = jsonschema.Draft202012Validator(schema)
    msg = BisMeasurement(source="monitor1", seq=3, stamp_us=1, t_s=2.0, step=2, bis=47.5, signal_quality_pct=95.0, valid=True)
    v.validate(json.loads(encode(msg)))
    bad = json.loads(encode(msg)) | {"bis": 120.0}
    assert not v.is_valid(bad)
    with pytest.raises(ValueError, match="refused message on k"):
        decode(json.dumps(bad).encode(), BisMeasurement, "k")


def test_every_message_carries_its_schema_name_and_version():
    for t in MESSAGE_TYPES:
        name = schema_name(t)
        assert name == f"mcps.{t.__name__}/{schema_versions()[t.__name__]}"
        want = {ControllerState: 4, PatientState: 4, PumpStatus: 3, ControllerHistory: 3}.get(t, 2)
        assert schema_versions()[t.__name__] == want
        assert json.loads((ROOT / "schemas" / f"{t.__name__}.json").read_text())["$id"] == name


def test_a_message_of_another_type_is_refused_on_a_typed_key():
    cmd = PumpCommand(source="c", seq=0, stamp_us=0, controller_id="c", t_s=0.0, step=0, action="rate")
    with pytest.raises(ValueError, match="expected mcps.BisMeasurement/2"):
        decode(encode(cmd), BisMeasurement, "k")


def test_key_shape_and_subscriber_wildcards():
    k = keys.bis("or1", "monitor1")
    assert k == "mcps/or1/monitor/monitor1/bis"
    assert keys.parse(k) == ("or1", "monitor", "monitor1", "bis")
    assert zenoh.KeyExpr(keys.any_of("or1", "monitor", "bis")).includes(zenoh.KeyExpr(k))
    assert zenoh.KeyExpr(keys.room_all("or1")).includes(zenoh.KeyExpr(keys.pump_command("or1", "pump1")))
    assert zenoh.KeyExpr(keys.room_all("*")).includes(zenoh.KeyExpr(keys.pump_command("or9", "pump1")))
    assert zenoh.KeyExpr(keys.any_alive("or1")).includes(zenoh.KeyExpr(keys.alive("or1", "pump", "pump1")))


def test_rooms_do_not_intersect():
    for sub in (keys.room_all("or1"), keys.any_of("or1", "pump", "command"), keys.any_alive("or1")):
        for other in (keys.pump_command("or2", "pump1"), keys.bis("or2", "monitor1"), keys.alive("or2", "pump", "p")):
            assert not zenoh.KeyExpr(sub).intersects(zenoh.KeyExpr(other))


def test_data_keys_map_to_their_message_types():
    assert keys.message_type_name(keys.bis("or1", "m")) == "BisMeasurement"
    assert keys.message_type_name(keys.patient_state("or1", "p")) == "PatientState"
    assert keys.message_type_name(keys.controller_state("or1", "c")) == "ControllerState"
    assert keys.message_type_name(keys.alarm("or1", "pump", "p")) == "Alarm"
    assert keys.message_type_name("mcps/or1/pump/p/nonsense") is None
    assert keys.with_room(keys.bis("or1", "m"), "replay1") == "mcps/replay1/monitor/m/bis"


def test_case_event_keys_are_each_devices_own_and_one_wildcard_takes_them_all():
    mine = keys.case_events("or1", "controller1", "controller")
    assert mine == "mcps/or1/controller/controller1/case-event"
    assert keys.message_type_name(mine) == "CaseEvent"
    assert keys.message_type_name(keys.case_events("or1", "patient1", "patient")) == "CaseEvent"
    assert keys.message_type_name("mcps/or1/recorder/recorder1/case-event") is None  # the recorder puts none
    every = zenoh.KeyExpr(keys.case_events("or1", "*"))
    for kind in keys.CASE_EVENT_KINDS:
        assert every.includes(zenoh.KeyExpr(keys.case_events("or1", f"{kind}1", kind)))
    assert zenoh.KeyExpr(keys.case_events("or1", "*", "patient")).includes(
        zenoh.KeyExpr(keys.case_events("or1", "patient1", "patient")))
    assert not zenoh.KeyExpr(keys.case_events("or1", "*", "patient")).intersects(zenoh.KeyExpr(mine))
    assert not every.intersects(zenoh.KeyExpr(keys.case_events("or2", "controller1", "controller")))
    with pytest.raises(keys.InvalidKey):
        keys.case_events("or1", "bad:id", "controller")


def test_queryable_keys_come_from_the_one_table():
    assert set(keys.QUERYABLES) == set(keys.KINDS)
    assert all(names[0] == "info" for names in keys.QUERYABLES.values())  # every process answers who it is
    assert keys.pump_history("or1", "p") == keys.queryable("or1", "pump", "p", "history") == "mcps/or1/pump/p/history"
    assert keys.controller_history("or1", "c") == "mcps/or1/controller/c/history"
    assert keys.queryable("or1", "controller", "c", "state") == keys.controller_state("or1", "c")
    assert keys.info("or1", "*", "*") == "mcps/or1/*/*/info"  # a wildcard kind is for asking, not serving
    with pytest.raises(keys.InvalidKey, match="a monitor serves no 'history' queryable"):
        keys.queryable("or1", "monitor", "m", "history")
    with pytest.raises(keys.InvalidKey, match="unknown device kind"):
        keys.queryable("or1", "toaster", "t", "info")


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "p\n", "x" * 65, "ü"])
def test_invalid_segments_are_refused(bad):
    with pytest.raises(keys.InvalidKey):
        keys.pump_command("or1", bad)
    with pytest.raises(keys.InvalidKey):
        keys.bis(bad, "m")



@pytest.mark.parametrize("bad", ["", "a/b", "a*", "p\n", "x" * 65, "ü"])
def test_remembered_keys_are_refused_and_accepted_as_the_first_time(bad):
    """Keys are remembered once built or checked: asking again answers what the first asking did, refusals
    included, and a flood of new keys keeps the tables bounded."""
    for _ in range(2):
        with pytest.raises(keys.InvalidKey):
            keys.pump_command("or1", bad)
        assert keys.device_key(f"mcps/or1/pump/{bad}/command") is None
        assert keys.pump_command("or1", "p1") == "mcps/or1/pump/p1/command"
        assert keys.device_key("mcps/or1/pump/p1/command") == ("or1", "pump", "p1", "command")
        assert keys.parse("mcps/or1/pump/p1/command") == ("or1", "pump", "p1", "command")
        assert keys.parse("mcps/or:1/pump/p1/command") == ("or:1", "pump", "p1", "command")  # parse checks less
        assert keys.device_key("mcps/or:1/pump/p1/command") is None
        assert keys.device_key("mcps/or1/pump/*/command") is None  # a wildcard is not a concrete key of ours
    for i in range(keys.MEMO_MAX + 10):
        assert keys.device_key(f"mcps/or1/monitor/m{i}/bis") == ("or1", "monitor", f"m{i}", "bis")
        assert keys.bis("or1", f"m{i}") == f"mcps/or1/monitor/m{i}/bis"
    assert len(keys._checked) <= keys.MEMO_MAX and len(keys._built) <= keys.MEMO_MAX
    long_key = "mcps/or1/monitor/" + "m" * 100_000 + "/bis"  # a peer's: refused, and not kept
    assert keys.device_key(long_key) is None and long_key not in keys._checked
    with pytest.raises(keys.InvalidKey):
        keys.parse("mcps/or1/toaster/t/state")

@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="CPU placement is Linux-only")
def test_cpu_lists_and_loop_placement():
    from mcps.app.cli import parse_cpus
    from mcps.app.up import CaseSpec, loop_cpus
    cpus = sorted(os.sched_getaffinity(0))
    assert parse_cpus(str(cpus[0])) == {cpus[0]} and parse_cpus(f"{cpus[0]}-{cpus[-1]}") == set(cpus)
    for bad in ("", "x", "-1", "2-x", "3-1", str(cpus[-1] + 1)):  # malformed, a reversed range, a CPU not here
        with pytest.raises(ValueError):
            parse_cpus(bad)
    placed = loop_cpus(CaseSpec())
    if len(cpus) > 1:
        assert placed == (str(cpus[-1]), ",".join(map(str, cpus[:-1])))  # loop on one CPU, recorder on the rest
    else:
        assert placed == (None, None)
    assert loop_cpus(CaseSpec(clock="sim", cpus="none")) == (None, None)
    assert loop_cpus(CaseSpec(clock="sim", cpus="0")) == ("0", None)
