"""The message schemas as third-party JSON-Schema tools read them: Foxglove's datatype parser (its rules
mirrored below) and a Draft 2020-12 validator run on every message of a real recorded case."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema
import msgspec
import pytest
from mcap.reader import make_reader

from mcps.app.up import CaseRunner, CaseSpec
from mcps.core.errors import McpsError
from mcps.core.messages import (
    JSON_SCHEMA_DIALECT,
    MAX_INT,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    BisMeasurement,
    ControllerHistory,
    ControllerState,
    MessageError,
    PatientState,
    PumpStatus,
    decode,
    encode,
    json_schema,
    none_if_unset,
    now_us,
    schema_name,
    schema_versions,
    unset_if_none,
)
from mcps.core.schema_files import check_files, render

ROOT = Path(__file__).resolve().parents[1]
TYPES = {t.__name__: t for t in MESSAGE_TYPES}
SCHEMAS = {t.__name__: json_schema(t) for t in MESSAGE_TYPES}
JS_SAFE_INT = 2**53  # JavaScript's Number.MAX_SAFE_INTEGER + 1: JSON.parse rounds integers beyond it


# ----------------------------------------------------------------------------------------------
# Foxglove's JSON-Schema datatype parser, rule for rule.
# Read from foxglove/studio packages/mcap-support/src/parseJsonSchema.ts (commit 9abf6653, the last
# public version of the parser; the Lichtblick forks, lichtblick-suite/lichtblick and
# coscene-io/honeybee at the same path, keep the same rules and only tolerate a missing `properties`).
# parseChannel.ts calls it for every channel with message encoding "json" and schema encoding
# "jsonschema"; when it throws, the whole channel is unreadable. The rules:
# - every object schema, the root included, must have "type": "object" (exactly that string: a type
#   list such as ["object", "null"] throws "Expected "type": "object" ..."); `$ref` is never resolved,
#   so a root $ref throws;
# - its `properties` are iterated with Object.entries: the studio parser throws a TypeError when they
#   are missing (a map with only `additionalProperties`), so here every object must list them ({} is fine);
# - a property with a `oneOf` must have a numeric `const` in every alternative (an enum of numbers),
#   any other oneOf throws; `anyOf`, `allOf`, `enum` and `const` are ignored, so only `type` decides;
# - the property's `type` must be one of "boolean", "string" (contentEncoding absent or "base64"),
#   "number", "integer", "object" (parsed recursively as a nested type "<Parent>.<field>") or "array";
#   "null", a type list, or no type at all throws "Unsupported type ...";
# - an array needs `items` whose `type` is boolean, string (no contentEncoding), number, integer or
#   object (parsed recursively); anything else throws.
# Integers become JavaScript numbers (JSON.parse): beyond +-2^53 they are rounded (checked separately).
# ----------------------------------------------------------------------------------------------
class FoxgloveSchemaError(McpsError, ValueError):
    """A schema that Foxglove's JSON-Schema datatype parser refuses."""

    def __init__(self, where: str, reason: str) -> None:
        self.where, self.reason = where, reason
        super().__init__(f"Foxglove cannot parse {where}: {reason}")


_SCALARS = {"boolean": "bool", "string": "string", "number": "float64", "integer": "int"}


def foxglove_datatypes(schema: dict[str, Any], type_name: str) -> dict[str, list[tuple[str, str, bool]]]:
    """The datatypes Foxglove derives from a schema: {type name: [(field, datatype, is_array)]}; raises
    FoxgloveSchemaError where its parser throws."""
    out: dict[str, list[tuple[str, str, bool]]] = {}

    def add(node: dict[str, Any], name: str, path: list[str]) -> None:
        if node.get("type") != "object":
            raise FoxgloveSchemaError(name, f'expected "type": "object", got {json.dumps(node.get("type"))}')
        props = node.get("properties")
        if not isinstance(props, dict):
            raise FoxgloveSchemaError(name, "no `properties` (Object.entries of undefined)")
        fields: list[tuple[str, str, bool]] = []
        for field, fs in props.items():
            where = ".".join([*path, field]) or field
            if isinstance(fs.get("oneOf"), list):
                if not all(isinstance(a.get("const"), (int, float)) and not isinstance(a.get("const"), bool)
                           for a in fs["oneOf"]):
                    raise FoxgloveSchemaError(where, "oneOf alternatives must have number values")
                fields += [(str(a.get("title")), "uint32 constant", False) for a in fs["oneOf"]]
                fields.append((field, "uint32", False))
                continue
            ty = fs.get("type")
            if ty == "string" and fs.get("contentEncoding") not in (None, "base64"):
                raise FoxgloveSchemaError(where, f"unsupported contentEncoding {json.dumps(fs['contentEncoding'])}")
            if ty == "string" and fs.get("contentEncoding") == "base64":
                fields.append((field, "uint8", True))
            elif isinstance(ty, str) and ty in _SCALARS:
                fields.append((field, _SCALARS[ty], False))
            elif ty == "object":
                add(fs, f"{name}.{field}", [*path, field])
                fields.append((field, f"{name}.{field}", False))
            elif ty == "array":
                items = fs.get("items")
                if not isinstance(items, dict):
                    raise FoxgloveSchemaError(where, "array without `items` (TypeError)")
                ity = items.get("type")
                if ity == "string" and items.get("contentEncoding") is not None:
                    raise FoxgloveSchemaError(where, "contentEncoding on an array item")
                if isinstance(ity, str) and ity in _SCALARS:
                    fields.append((field, _SCALARS[ity], True))
                elif ity == "object":
                    add(items, f"{name}.{field}", [*path, field])
                    fields.append((field, f"{name}.{field}", True))
                else:
                    raise FoxgloveSchemaError(where, f"unsupported type {json.dumps(ity)} for an array item")
            else:
                raise FoxgloveSchemaError(where, f"unsupported type {json.dumps(ty)}")
        out[name] = fields

    add(schema, type_name, [])
    return out


def unparsable_fields(schema: dict[str, Any], type_name: str) -> set[str]:
    """Every top-level property that on its own makes Foxglove's parser throw (it stops at the first)."""
    bad = set()
    for field, fs in schema["properties"].items():
        try:
            foxglove_datatypes({"type": "object", "properties": {field: fs}}, type_name)
        except FoxgloveSchemaError:
            bad.add(field)
    return bad


def test_the_foxglove_checker_refuses_what_the_parser_throws_on():
    good: dict[str, Any] = {"type": "object", "properties": {
        "a": {"type": "boolean"}, "b": {"type": "string", "enum": ["x", "y"]}, "c": {"type": "number"},
        "d": {"type": "integer"}, "e": {"type": "array", "items": {"type": "number"}},
        "f": {"type": "object", "properties": {"g": {"type": "string"}}},
        "h": {"type": "array", "items": {"type": "object", "properties": {"i": {"type": "integer"}}}},
        "j": {"type": "object", "properties": {}, "additionalProperties": {"type": "integer"}},
        "k": {"oneOf": [{"title": "ONE", "const": 1}, {"title": "TWO", "const": 2}]}}}
    got = foxglove_datatypes(good, "T")
    assert set(got) == {"T", "T.f", "T.h", "T.j"}
    assert ("e", "float64", True) in got["T"] and ("h", "T.h", True) in got["T"] and got["T.h"] == [("i", "int", False)]
    assert ("k", "uint32", False) in got["T"]
    bad_roots: list[dict[str, Any]] = [{"$ref": "#/$defs/T", "$defs": {"T": good}}, {"type": ["object", "null"], "properties": {}},
                 {"type": "object"}]
    for root in bad_roots:
        with pytest.raises(FoxgloveSchemaError):
            foxglove_datatypes(root, "T")
    bad_props = {"untyped enum": {"enum": ["x", "y"]}, "anyOf": {"anyOf": [{"type": "number"}, {"type": "null"}]},
                 "type list": {"type": ["number", "null"]}, "null": {"type": "null"}, "ref": {"$ref": "#/$defs/U"},
                 "string oneOf": {"oneOf": [{"const": "x"}]}, "map without properties": {"type": "object"},
                 "array without items": {"type": "array"}, "array of lists": {"type": "array", "items": {"type": "array"}},
                 "hex": {"type": "string", "contentEncoding": "base16"}}
    for what, prop in bad_props.items():
        with pytest.raises(FoxgloveSchemaError):
            foxglove_datatypes({"type": "object", "properties": {"x": prop}}, "T")
        assert unparsable_fields({"type": "object", "properties": {"ok": {"type": "number"}, "x": prop}}, "T") == {"x"}, what


# Foxglove's parser accepts no nullable field (no type list, no "null"): the protocol has none. A value a
# sender does not have is an omitted property (ControllerState's target_bis, model signals, internal_state).
@pytest.mark.parametrize("name", sorted(SCHEMAS))
def test_every_schema_is_held_to_foxglove_s_parser(name):
    schema = SCHEMAS[name]
    assert unparsable_fields(schema, name) == set()
    types = foxglove_datatypes(schema, schema_name(TYPES[name]))
    top = {f for f, _, _ in types[schema_name(TYPES[name])]}
    assert top == set(schema["properties"]) == set(TYPES[name].__struct_fields__) | {"schema"}


def walk(node: Any, path: str = "$"):
    """(path, schema node) of every subschema, the root first."""
    if not isinstance(node, dict):
        return
    yield path, node
    for k in ("properties", "$defs"):
        for name, sub in (node.get(k) or {}).items():
            yield from walk(sub, f"{path}.{name}")
    for k in ("items", "additionalProperties"):
        if isinstance(node.get(k), dict):
            yield from walk(node[k], f"{path}[{k}]")
    for k in ("anyOf", "oneOf", "allOf"):
        for i, sub in enumerate(node.get(k) or []):
            yield from walk(sub, f"{path}.{k}[{i}]")


def is_object(node: dict[str, Any]) -> bool:
    ty = node.get("type")
    return ty == "object" or (isinstance(ty, list) and "object" in ty)


# Map fields: objects whose keys are free (the decoder reads them as dicts); every other object level is closed.
MAPS = {"DeviceInfo": {"$.schema_versions", "$.detail"}, "ControllerState": {"$.internal_state"}}


@pytest.mark.parametrize("name", sorted(SCHEMAS))
def test_every_schema_has_the_contract_s_shape(name):
    t, schema = TYPES[name], SCHEMAS[name]
    assert schema["$schema"] == JSON_SCHEMA_DIALECT == "https://json-schema.org/draft/2020-12/schema"
    assert schema["$id"] == schema_name(t) and schema["title"] == name and schema["type"] == "object"
    assert "Unknown properties are refused" in schema["description"]
    assert schema["properties"]["schema"]["type"] == "string"
    assert schema["properties"]["schema"]["const"] == schema_name(t) and "schema" in schema["required"]
    jsonschema.Draft202012Validator.check_schema(schema)
    maps = set()
    for path, node in walk(schema):
        assert "$ref" not in node and "anyOf" not in node and "oneOf" not in node, path
        assert path == "$" or "$defs" not in node, path
        if "enum" in node:
            assert node["type"] == "string" and all(isinstance(v, str) for v in node["enum"]), path
        assert not isinstance(node.get("type"), list) and node.get("type") != "null", path  # nothing nullable
        if is_object(node):
            assert isinstance(node.get("properties"), dict), path
            if node["additionalProperties"] is not False:
                maps.add(path)
    assert maps == MAPS.get(name, set())
    for path in maps:
        assert "map" in schema["description"] and path[2:] in schema["description"]
    assert "$defs" not in schema  # no nested message types: every property is inline


def constraints(node: Any, path: str = "$") -> set[tuple[str, str, str]]:
    """(path, keyword, value) of every range, length and pattern in a schema, msgspec's or ours."""
    keep = ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum", "minLength", "maxLength", "pattern",
            "maxItems", "minItems")
    out: set[tuple[str, str, str]] = set()
    if isinstance(node, dict):
        out |= {(path, k, json.dumps(node[k])) for k in keep if k in node}
        for name, sub in (node.get("properties") or {}).items():
            out |= constraints(sub, f"{path}.{name}")
        for k in ("items", "additionalProperties"):
            if isinstance(node.get(k), dict):
                out |= constraints(node[k], f"{path}[{k}]")
        for sub in node.get("anyOf") or []:  # msgspec's nullable: the ranges of its non-null branch
            out |= constraints(sub, path)
    return out


@pytest.mark.parametrize("name", sorted(SCHEMAS))
def test_ranges_patterns_and_enums_are_msgspec_s(name):
    raw = msgspec.json.schema(TYPES[name])
    struct = raw["$defs"][name]
    assert constraints(SCHEMAS[name]) == constraints(struct)
    assert SCHEMAS[name]["required"] == struct["required"]
    for field, fs in struct["properties"].items():
        if "enum" in fs and field != "schema":
            assert SCHEMAS[name]["properties"][field]["enum"] == fs["enum"]


def integer_bounds(schema: dict[str, Any], name: str) -> dict[str, tuple[Any, Any]]:
    """{"Type.field": (minimum, maximum)} of every integer-typed field (array items included)."""
    out = {}
    for path, node in walk(schema):
        ty = node.get("type")
        if ty == "integer" or (isinstance(ty, list) and "integer" in ty):
            field = path[2:].replace("[items]", "").replace("[additionalProperties]", "[]")
            out[f"{name}.{field}"] = (node.get("minimum"), node.get("maximum"))
    return out


# JavaScript's JSON.parse (Foxglove reads JSON messages with it) reads an integer exactly only within
# +-(2^53 - 1): every integer field, stamps and counters included, is declared within it.
STAMPS = {f"{t.__name__}.stamp_us" for t in MESSAGE_TYPES} | {
    "ControllerHistory.first_stamp_us", "ControllerHistory.last_stamp_us"}
COUNTERS = ({f"{t.__name__}.seq" for t in MESSAGE_TYPES}
            | {"PumpAnswer.command_seq", "Alarm.count", "DeviceInfo.schema_versions[]", "ControllerState.input_bis_seq",
               "ControllerState.loop_latency_us", "DeliveryHistory.first_step", "DeliveryHistory.total_steps",
               "ControllerHistory.first_index", "ControllerHistory.total_entries", "RecorderEvent.missing_from_seq",
               "RecorderEvent.missing_count"})


def test_every_integer_is_within_javascript_s_safe_range():
    bounds: dict[str, tuple[Any, Any]] = {}
    for name, schema in SCHEMAS.items():
        bounds |= integer_bounds(schema, name)
    assert "ControllerHistory.step" in bounds and bounds["PatientState.step"] == (-1, 2**40)
    outside = {f: b for f, b in bounds.items() if b[0] is None or b[1] is None
               or b[1] > JS_SAFE_INT - 1 or b[0] < -(JS_SAFE_INT - 1)}
    assert outside == {}
    assert {f for f, (_, hi) in bounds.items() if hi == JS_SAFE_INT - 1} == STAMPS | COUNTERS
    assert MAX_INT == JS_SAFE_INT - 1


def test_a_stamp_is_microseconds_and_exact_as_a_javascript_number():
    stamp = now_us()
    assert 1.7e15 < stamp < MAX_INT  # microseconds since the epoch (2023 ...), below 2^53 until the year 2255
    assert int(float(stamp)) == stamp  # what JSON.parse reads is the integer sent
    assert MAX_INT / 1e6 / 86400 / 365.25 + 1970 > 2255
    big = BisMeasurement(source="m", seq=MAX_INT, stamp_us=MAX_INT, t_s=0.0, step=0, bis=50.0,
                         signal_quality_pct=90.0, valid=True)
    assert decode(encode(big)) == big
    for field in ("seq", "stamp_us"):
        over = {**json.loads(encode(big)), field: MAX_INT + 1}
        with pytest.raises(MessageError, match=f"<= 9007199254740991 - at `\\$.{field}`"):
            decode(json.dumps(over).encode())


@pytest.mark.parametrize("name", sorted(SCHEMAS))
def test_an_older_version_of_each_type_is_refused_with_the_reason(name):
    t = TYPES[name]
    ours = schema_versions()[name]
    example = {"schema": f"mcps.{name}/{ours - 1}", "source": "old1", "seq": 0, "stamp_ns": 1_765_000_000 * 10**9}
    with pytest.raises(MessageError) as e:
        decode(json.dumps(example).encode(), None, "mcps/or1/x/old1/y")
    assert e.value.reason == (f"mcps.{name}/{ours - 1} is an older version of {name}: this system speaks "
                              f"{schema_name(t)} (PROTOCOL.md, Schema versions)")
    with pytest.raises(MessageError, match=f"mcps.{name}/{ours + 1} is a newer version of {name}: this system "
                                           f"speaks {schema_name(t)}"):
        decode(json.dumps({**example, "schema": f"mcps.{name}/{ours + 1}"}).encode(), t)
    with pytest.raises(MessageError, match="Invalid value"):  # a tag that names no version stays msgspec's reason
        decode(json.dumps({**example, "schema": f"mcps.{name}/v{ours}"}).encode(), t)


def test_versions_are_2_but_the_two_drug_states_4_and_pump_status_and_controller_history_3():
    later = {ControllerState: 4, PatientState: 4, ControllerHistory: 3, PumpStatus: 3}
    assert schema_versions() == {t.__name__: later.get(t, 2) for t in MESSAGE_TYPES}
    assert SCHEMA_VERSION == 2


def test_absent_values_are_omitted_and_null_is_refused():
    st = ControllerState(source="c1", seq=0, stamp_us=now_us(), t_s=0.0, step=0, algorithm="tci", mode="tci",
                         requested_rate_mg_per_s=0.1)
    raw = json.loads(encode(st))
    for field in ("target_bis", "target_ce_ug_per_ml", "model_ce_ug_per_ml", "innovation_ug_per_ml", "internal_state"):
        assert field not in raw
        assert none_if_unset(getattr(decode(encode(st)), field)) is None
        with pytest.raises(MessageError, match=f"got `null` - at `\\$.{field}`"):
            decode(json.dumps({**raw, field: None}).encode())
    jsonschema.validate(raw, SCHEMAS["ControllerState"])
    full = msgspec.structs.replace(st, target_bis=50.0, model_ce_ug_per_ml=2.5, internal_state={"x": 1})
    assert decode(encode(full)) == full and none_if_unset(full.target_bis) == 50.0
    assert unset_if_none(None) is msgspec.UNSET and unset_if_none(2.0) == 2.0


def test_mcps_schemas_writes_the_files_the_code_generates(tmp_path):
    from typer.testing import CliRunner

    from mcps.app.cli import app
    res = CliRunner().invoke(app, ["schemas", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert check_files(tmp_path) == [] and check_files(ROOT / "schemas") == []
    for t in MESSAGE_TYPES:
        assert json.loads((tmp_path / f"{t.__name__}.json").read_text()) == json_schema(t)
        assert (ROOT / "schemas" / f"{t.__name__}.json").read_text() == render(t)


# ----------------------------------------------------------------------------------------------
# Every message of a real recorded case against its channel's schema (the one stored in the file)
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim_recording(tmp_path_factory):
    r = CaseRunner(CaseSpec(out_dir=tmp_path_factory.mktemp("schema_case"), duration_min=1.0, clock="sim",
                            noise_seed=1))
    try:
        r.start()
        r.wait_end(timeout_s=120)
    finally:
        r.stop()
    return r.mcap_path


def recorded(path: Path) -> list[tuple[str, dict[str, Any], str, bytes]]:
    """(schema name, schema, topic, payload) of every message of a recording; no channel without a schema."""
    out = []
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            assert channel.message_encoding == "json", f"{channel.topic}: {channel.message_encoding}"
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            out.append((schema.name, json.loads(schema.data), channel.topic, msg.data))
    return out


def test_every_recorded_message_validates_against_its_channel_s_schema(sim_recording):
    messages = recorded(sim_recording)
    validators: dict[str, jsonschema.Draft202012Validator] = {}
    errors = []
    counts: dict[str, int] = {}
    for name, schema, topic, data in messages:
        v = validators.get(name)
        if v is None:
            type_name = name.removeprefix("mcps.").rsplit("/", 1)[0]
            assert schema == json_schema(TYPES[type_name]), f"{name}: the file holds another schema"
            v = validators[name] = jsonschema.Draft202012Validator(schema, format_checker=None)
        counts[name] = counts.get(name, 0) + 1
        errors += [f"{topic}: {e.message}" for e in v.iter_errors(json.loads(data))]
    assert errors == []
    seen = {n.removeprefix("mcps.").rsplit("/", 1)[0] for n in counts}
    assert {"PatientState", "BisMeasurement", "PumpCommand", "PumpAnswer", "PumpStatus", "ControllerState",
            "RecorderEvent", "CaseEvent"} <= seen, counts
    assert counts[schema_name(BisMeasurement)] >= 60  # one a second for the case's minute


def mutations(payload: dict[str, Any], name: str) -> dict[str, dict[str, Any]]:
    """Deliberately bad variants of a valid message: each must fail its schema (and the decoder)."""
    schema = SCHEMAS[name]
    out = {"unknown field": payload | {"colour": "red"}, "wrong schema tag": payload | {"schema": "mcps.Other/1"},
           "missing required": {k: v for k, v in payload.items() if k != "seq"},
           "negative seq": payload | {"seq": -1}, "seq as float": payload | {"seq": 1.5},
           "null where not nullable": payload | {"source": None}, "source with a space": payload | {"source": "a b"}}
    for field, fs in schema["properties"].items():
        if "enum" in fs:
            out[f"{field} off its enum"] = payload | {field: "not-" + fs["enum"][0]}
        if "maximum" in fs and fs.get("type") == "number":
            out[f"{field} above range"] = payload | {field: fs["maximum"] * 2 + 1}
    return out


def test_deliberately_bad_messages_fail_validation_and_decoding(sim_recording):
    firsts: dict[str, bytes] = {}
    for name, _, _, data in recorded(sim_recording):
        firsts.setdefault(name.removeprefix("mcps.").rsplit("/", 1)[0], data)
    assert {"PumpCommand", "PumpStatus", "ControllerState"} <= set(firsts)
    tried = set()
    for name, data in firsts.items():
        v = jsonschema.Draft202012Validator(SCHEMAS[name])
        good = json.loads(data)
        assert v.is_valid(good)
        for what, bad in mutations(good, name).items():
            assert not v.is_valid(bad), f"{name}: {what} passes the schema"
            with pytest.raises(MessageError):
                decode(json.dumps(bad).encode(), TYPES[name], "k")
            tried.add(what)
    assert {"action off its enum", "state off its enum", "mode off its enum", "rate_ml_per_h above range",
            "bis above range"} <= tried
