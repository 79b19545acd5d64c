"""The generated parts of PROTOCOL.md: the key table, one field table per message type, the constants.

Pure: it reads `mcps.core.keys` (KEY_TABLE) and `mcps.core.messages` (the message structs, through
msgspec's type inspection) and renders Markdown. PROTOCOL.md holds each generated part between
`<!-- generated: NAME -->` and `<!-- end generated: NAME -->`; `update` rewrites those parts in place and
`differences` says which differ from what the code generates (`mcps protocol-doc [--check]`,
tests/test_protocol_doc.py). Everything outside the markers is prose written by hand.
"""
from __future__ import annotations

import difflib
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import msgspec.inspect as mi

from mcps.core import keys, messages, net
from mcps.core.errors import McpsError
from mcps.core.messages import MESSAGE_TYPES, Message, schema_name

DOC_NAME = "PROTOCOL.md"

# Subscriber-side wildcard builders of mcps.core.keys: (function, pattern, who uses it)
WILDCARDS: tuple[tuple[str, str, str], ...] = (
    ("any_alive", "mcps/<room>/*/*/alive", "every token of a room (controller, recorder, live viewer, `mcps up`)"),
    ("room_all", "mcps/<room>/**", "everything put in a room (recorder, live viewer)"),
    ("any_of", "mcps/<room>/<kind>/*/<signal>", "one signal of every device of a kind (e.g. every pump's status)"),
)
# Functions of mcps.core.keys that build no key of their own: (function, what it does)
HELPERS: tuple[tuple[str, str], ...] = (
    ("parse", "(room, kind, id, signal) of a concrete key; refuses anything else"),
    ("device_key", "the same, or None: what a node checks every key from the network with before acting on it"),
    ("message_type_name", "the message type carried on a concrete key"),
    ("with_room", "the same key in another room (replay)"),
)

# Units by field-name suffix (units are in the names): longest suffix first
UNITS: tuple[tuple[str, str], ...] = (
    ("_mg_per_ml", "mg/mL"), ("_ng_per_ml", "ng/mL (= ug/L)"), ("_ug_per_ml", "ug/mL (= mg/L)"), ("_ml_per_h", "mL/h"), ("_mg_per_s", "mg/s"),
    ("_mg_per_h", "mg/h"), ("_pct", "%"), ("_ns", "ns"), ("_us", "us"), ("_ml", "mL"), ("_mg", "mg"), ("_s", "s"),
)

# Descriptions of fields whose type carries none (or only a generic one, such as "identifier"), by
# (message type or "*", field). A field without any description fails tests/test_protocol_doc.py.
FIELD_NOTES: dict[tuple[str, str], str] = {
    ("*", "schema"): "the message type and its version: exactly this string (the decoder dispatches on it)",
    ("*", "source"): "id of the sender: the `<id>` segment of the key it publishes on",
    ("DeviceInfo", "kind"): "the device kind; must equal the `<kind>` segment of its key",
    ("DeviceInfo", "room"): "the room it joined (the `<room>` segment of its key)",
    ("DeviceInfo", "software_version"): "the sender's software version (free text)",
    ("DeviceInfo", "clock"): "`wall`: real time, paced by --speed; `sim`: lockstep. Must equal the controller's",
    ("DeviceInfo", "schema_versions"): "message type name -> the version it speaks, e.g. {\"PumpCommand\": 1}",
    ("DeviceInfo", "drug"): "pump: the drug of its library entry (the controller refuses another drug)",
    ("DeviceInfo", "concentration_mg_per_ml"): "pump: the drug concentration",
    ("DeviceInfo", "max_rate_ml_per_h"): "pump: the drug library's maximum rate",
    ("DeviceInfo", "max_bolus_ml"): "pump: the drug library's maximum bolus",
    ("DeviceInfo", "detail"): "free key/value strings (string values only); see 'DeviceInfo details'",
    ("PatientState", "simulation_truth"): "always true: simulation truth, not a measurement",
    ("PatientState", "end_of_case"): "true on the case's last step",
    ("BisMeasurement", "signal_quality_pct"): "signal quality index",
    ("BisMeasurement", "valid"): "false on electrode-off or artefact (signal quality < 50 %)",
    ("PumpCommand", "controller_id"): "the commanding controller; must equal `source`; the lease and sequence "
                                      "numbering are per controller_id",
    ("PumpCommand", "action"): "`rate`: set rate_ml_per_h; `bolus`: give bolus_ml; `stop`: rate 0 and no "
                               "pending bolus; `release`: hand the lease back (stops the infusion)",
    ("PumpAnswer", "command_source"): "the answered command's controller_id",
    ("PumpAnswer", "command_seq"): "the answered command's seq",
    ("PumpAnswer", "accepted"): "true: applied; false: refused, nothing changed (see reason)",
    ("PumpAnswer", "applied_rate_ml_per_h"): "the rate the pump runs at after this command",
    ("PumpAnswer", "reason"): "why it was refused (empty when accepted)",
    ("PumpStatus", "state"): "`idle`, `infusing`, `safe-hold` (watchdog: last rate held), `fallback`, "
                             "`stopped`, `alarm` (occlusion, syringe empty, dose limit)",
    ("PumpStatus", "rate_ml_per_h"): "the set rate at the end of the step",
    ("PumpStatus", "delivered_mg_per_s"): "average drug rate actually delivered over the step",
    ("PumpStatus", "infused_ml"): "volume infused since start",
    ("PumpStatus", "infused_mg"): "drug infused since start",
    ("PumpStatus", "remaining_ml"): "volume left in the syringe",
    ("PumpStatus", "bolus_remaining_ml"): "bolus volume still to give",
    ("PumpStatus", "lease_holder"): "the controller holding a valid lease (empty: none)",
    ("PumpStatus", "alarms"): "the pump's active alarm conditions, sorted",
    ("PumpStatus", "drug"): "the drug of the pump's library entry, as in its DeviceInfo (`propofol`, "
                            "`remifentanil`): a two-drug patient tells its pumps apart by it",
    ("PumpStatus", "concentration_mg_per_ml"): "the syringe's concentration (propofol 10, remifentanil 50 ug/mL "
                                               "= 0.05); delivered_mg_per_s is rate_ml_per_h x this / 3600",
    ("ControllerState", "algorithm"): "the control algorithm's registered name",
    ("ControllerState", "mode"): "the loop's mode",
    ("ControllerState", "requested_rate_mg_per_s"): "the rate this decision asks of the pump",
    ("ControllerState", "input_bis"): "the BIS sample this decision acted on",
    ("ControllerState", "input_bis_valid"): "that sample's validity as acted on (false when judged implausible)",
    ("ControllerState", "input_bis_seq"): "that sample's seq (-1: none)",
    ("ControllerState", "input_delivered_mg_per_s"): "the pump's delivery over the step before, as acted on",
    ("Alarm", "alarm_id"): "`<device id>.<condition>`: one id per condition and device",
    ("Alarm", "priority"): "IEC 60601-1-8 priority",
    ("Alarm", "condition"): "the alarm condition (e.g. `controller-silent`, `stale-command`)",
    ("Alarm", "text"): "what happened, for a person",
    ("Alarm", "active"): "false: the condition ended",
    ("Alarm", "acknowledged"): "true: an operator acknowledged it (`ack-alarm`)",
    ("OperatorCommand", "action"): "what the operator asks",
    ("OperatorCommand", "value"): "the target BIS, the bolus in mg or the target Ce in ug/mL, by action",
    ("OperatorCommand", "algorithm"): "`switch-algorithm`: the algorithm to switch to",
    ("OperatorCommand", "alarm_id"): "`ack-alarm`: the alarm to acknowledge",
    ("FaultInjection", "fault"): "the simulated fault (electrode-off, artefact: monitor; occlusion, "
                                 "syringe-empty: pump)",
    ("FaultInjection", "active"): "true: fault on; false: off",
    ("DeliveryHistory", "dt_s"): "the pump's step, s",
    ("DeliveryHistory", "first_step"): "the step of this chunk's first rate",
    ("DeliveryHistory", "delivered_mg_per_s"): "average delivered rate per step, from first_step on",
    ("DeliveryHistory", "clock"): "the pump's clock",
    ("DeliveryHistory", "total_steps"): "steps in the whole history (-1: not given), so a lost last chunk shows",
    ("ControllerHistory", "first_index"): "the index of this chunk's first entry",
    ("ControllerHistory", "t_s"): "case time of each decision",
    ("ControllerHistory", "step"): "step of each decision",
    ("ControllerHistory", "input_bis"): "BIS acted on at each decision",
    ("ControllerHistory", "input_bis_valid"): "whether that BIS was valid (an invalid one: a step on the model alone)",
    ("ControllerHistory", "input_delivered_mg_per_s"): "delivery over the step before each decision",
    ("ControllerHistory", "total_entries"): "entries in the whole history",
    ("ControllerHistory", "first_stamp_us"): "wall-clock stamp of the first decision",
    ("ControllerHistory", "last_stamp_us"): "wall-clock stamp of the last decision",
    ("RecorderEvent", "kind"): "what the recorder saw",
    ("RecorderEvent", "key"): "the key it concerns",
    ("RecorderEvent", "detail"): "free text",
    ("RecorderEvent", "missing_from_seq"): "gap: the first missing seq (-1: not a gap)",
    ("RecorderEvent", "missing_count"): "gap: how many messages are missing",
}


class ProtocolDocError(McpsError, ValueError):
    """A PROTOCOL.md whose generated sections cannot be found or rewritten."""

    def __init__(self, path: str, problem: str) -> None:
        self.path, self.problem = path, problem
        super().__init__(f"{path}: {problem}")


# -- rendering of types -----------------------------------------------------------------------------
def _unwrap(t: Any) -> tuple[Any, str]:
    """The type under any Metadata layers, and the innermost-first description found on the way out."""
    desc = ""
    while isinstance(t, mi.Metadata):
        desc = str((t.extra_json_schema or {}).get("description", "")) or desc
        t = t.type
    return t, desc


def _outer_description(t: Any) -> str:
    """The description of the outermost Metadata (a field's own), else of the type under it."""
    if isinstance(t, mi.Metadata):
        own = str((t.extra_json_schema or {}).get("description", ""))
        return own or _outer_description(t.type)
    return ""


def _num(v: float | int) -> str:
    if isinstance(v, int) and abs(v) >= 1 << 20:
        for p in range(20, 64):
            if v == 1 << p:
                return f"2^{p}"
            if v == (1 << p) - 1:
                return f"2^{p}-1"
    return f"{v:g}" if isinstance(v, float) else str(v)


def _range(t: Any) -> str:
    """`lo <= x <= hi` (or `<`) of a number type, "" without bounds."""
    lo = f"{_num(t.ge)} <= " if t.ge is not None else f"{_num(t.gt)} < " if t.gt is not None else ""
    hi = f" <= {_num(t.le)}" if t.le is not None else f" < {_num(t.lt)}" if t.lt is not None else ""
    return f"{lo}x{hi}" if lo or hi else ""


def type_text(t: Any) -> str:
    """The JSON type of a field, with its constraints (ranges go to `range_text`)."""
    t, _ = _unwrap(t)
    if isinstance(t, mi.UnionType):
        return " or ".join(type_text(u) for u in t.types)
    if isinstance(t, mi.NoneType):
        return "null"
    if isinstance(t, mi.BoolType):
        return "boolean"
    if isinstance(t, mi.IntType):
        return "integer"
    if isinstance(t, mi.FloatType):
        return "number"
    if isinstance(t, mi.StrType):
        bits = [f"{t.min_length}-{t.max_length} chars" if t.min_length else
                f"<= {t.max_length} chars" if t.max_length is not None else ""]
        if t.pattern:
            bits.append(f"`{t.pattern}`")
        extra = ", ".join(b for b in bits if b)
        return f"string ({extra})" if extra else "string"
    if isinstance(t, mi.LiteralType):
        return "one of " + ", ".join(f"`{v}`" for v in t.values)
    if isinstance(t, mi.ListType):
        n = f", <= {t.max_length} items" if t.max_length is not None else ""
        return f"array of {type_text(t.item_type)}{n}"
    if isinstance(t, mi.DictType):
        return f"object ({type_text(t.key_type)} -> {type_text(t.value_type)})"
    if isinstance(t, mi.AnyType):
        return "any JSON"
    raise ProtocolDocError(DOC_NAME, f"no rendering for field type {t!r}")


def range_text(t: Any) -> str:
    """The numeric range of a field (of its items, for an array), "" when there is none."""
    t, _ = _unwrap(t)
    if isinstance(t, (mi.IntType, mi.FloatType)):
        return _range(t)
    if isinstance(t, mi.UnionType):
        return "; ".join(r for r in (range_text(u) for u in t.types) if r)
    if isinstance(t, mi.ListType):
        r = range_text(t.item_type)
        return f"each {r}" if r else ""
    return ""


def unit_text(name: str) -> str:
    for suffix, unit in UNITS:
        if name.endswith(suffix):
            return unit
    return ""


def description(msg: type[Message], name: str, t: Any) -> str:
    """The field's note (FIELD_NOTES), else its type's own description; "" when there is none."""
    return (FIELD_NOTES.get((msg.__name__, name)) or FIELD_NOTES.get(("*", name)) or _outer_description(t)
            or _unwrap(t)[1])


def _default_text(f: Any) -> str:
    if f.required:
        return "required"
    if f.default is not msgspec.NODEFAULT:
        value = f.default
    elif f.default_factory is not msgspec.NODEFAULT:
        value = f.default_factory()
    else:  # pragma: no cover - msgspec gives every optional field one of the two
        return "optional"
    return f"default `{msgspec.json.encode(value).decode()}`"


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


# -- the generated sections ---------------------------------------------------------------------------
def fields(msg: type[Message]) -> list[tuple[str, str, str, str, str]]:
    """(field, type, unit/range, required/default, description) of every field of `msg`, its tag first."""
    info = mi.type_info(msg)
    assert isinstance(info, mi.StructType)
    rows = [(str(info.tag_field), "string", f"`{info.tag}`", "required", description(msg, "schema", None))]
    for f in info.fields:
        unit, rng = unit_text(f.name), range_text(f.type)
        rows.append((f.name, type_text(f.type), "; ".join(x for x in (unit, rng) if x), _default_text(f),
                     description(msg, f.name, f.type)))
    return rows


def message_table(msg: type[Message]) -> str:
    head = f"### {msg.__name__}\n\nSchema tag `{schema_name(msg)}`; file `schemas/{msg.__name__}.json`. " \
           f"{' '.join((msg.__doc__ or '').split())}\n\n"
    lines = ["| field | type | unit / range | required / default | description |", "|---|---|---|---|---|"]
    lines += ["| " + " | ".join(_cell(c) if i else f"`{c}`" for i, c in enumerate(row)) + " |" for row in fields(msg)]
    return head + "\n".join(lines) + "\n"


def _pattern(kinds: tuple[str, ...], signal: str) -> str:
    kind = kinds[0] if len(kinds) == 1 else "<kind>"
    return f"mcps/<room>/{kind}/<id>/{signal}"


def keys_section() -> str:
    lines = ["| key | function (`mcps.core.keys`) | declared as | message | published / served by | "
             "subscribed / queried by | answer |", "|---|---|---|---|---|---|---|"]
    for s in keys.KEY_TABLE:
        kinds = "" if len(s.kinds) == 1 else f" (`<kind>`: {', '.join(s.kinds)})"
        reply = next((f"`{_pattern(r.kinds, r.signal)}`" for r in keys.KEY_TABLE if r.function == s.reply), "")
        if s.declared_as == "queryable":
            reply = "on the same key"
        message = f"`{s.message}`" if s.message else "(token)"
        lines.append(f"| `{_pattern(s.kinds, s.signal)}`{kinds} | `{s.function}` | {s.declared_as} | {message} | "
                     f"{_cell(s.publisher)} | {_cell(s.subscribers)} | {reply} |")
    lines += ["", "Queryables each kind serves (`keys.QUERYABLES`; a node serves no other): " +
              "; ".join(f"{k}: {', '.join(v)}" for k, v in keys.QUERYABLES.items()) + ".", "",
              "Wildcards (subscribers only; nobody puts on a wildcard):", ""]
    lines += [f"- `{p}` (`{f}`): {u}" for f, p, u in WILDCARDS]
    lines += ["", "Helpers of `mcps.core.keys` that build no key: " +
              "; ".join(f"`{f}`: {what}" for f, what in HELPERS) + ".",
              "", f"Kinds: {', '.join(f'`{k}`' for k in keys.KINDS)}. Room and id: 1-64 of `A-Z a-z 0-9 _ . -`. "
              f"Default room `{keys.DEFAULT_ROOM}`."]
    return "\n".join(lines) + "\n"


def messages_section() -> str:
    versions = messages.schema_versions()
    table = ["| message | schema tag | version |", "|---|---|---|"]
    table += [f"| {t.__name__} | `{schema_name(t)}` | {versions[t.__name__]} |" for t in MESSAGE_TYPES]
    return "\n".join(table) + "\n\n" + "\n".join(message_table(t) for t in MESSAGE_TYPES)


def constants_section() -> str:
    rows = [
        ("largest message payload", f"{messages.MAX_PAYLOAD_BYTES} bytes", "mcps.core.messages.MAX_PAYLOAD_BYTES"),
        ("largest message Zenoh reassembles", f"{net.MAX_MESSAGE_BYTES} bytes ({net.MAX_MESSAGE_KEY})",
         "mcps.core.net.MAX_MESSAGE_BYTES"),
        ("default command time-to-live", f"{messages.DEFAULT_TTL_S:g} s", "mcps.core.messages.DEFAULT_TTL_S"),
        ("default sample period", f"{net.DEFAULT_DT_S:g} s", "mcps.core.net.DEFAULT_DT_S"),
        ("delivery history chunk", f"{messages.HISTORY_CHUNK_STEPS} steps", "mcps.core.messages.HISTORY_CHUNK_STEPS"),
        ("controller history chunk", f"{messages.CONTROLLER_HISTORY_CHUNK_STEPS} entries",
         "mcps.core.messages.CONTROLLER_HISTORY_CHUNK_STEPS"),
        ("default loopback port", f"tcp/127.0.0.1:{net.DEFAULT_PORT}", "mcps.core.net.DEFAULT_PORT"),
        ("router ingress limit (secured template)", f"{net.DEFAULT_INGRESS_LIMIT_HZ:g} puts/s per client and signal",
         "mcps.core.net.DEFAULT_INGRESS_LIMIT_HZ"),
    ]
    lines = ["| constant | value | defined in |", "|---|---|---|"]
    lines += [f"| {a} | {b} | `{c}` |" for a, b, c in rows]
    return "\n".join(lines) + "\n"


EXAMPLE_STAMP_US = 1_765_000_000_000_000  # 2025-12-06 05:46:40 UTC: a fixed stamp for the examples


def _json(key: str, msg: Message) -> str:
    return f"{key}\n{messages.encode(msg).decode()}"


def lockstep_messages(step: int = 12) -> list[tuple[str, Message]]:
    """(key, message) of one lockstep step, in the order they travel (room or1, dt 1 s, the default ids)."""
    t, us = float(step), EXAMPLE_STAMP_US
    return [
        (keys.patient_state("or1", "patient1"), messages.PatientState(
            source="patient1", seq=step, stamp_us=us, t_s=t, step=step, cp_ug_per_ml=3.2, ce_ug_per_ml=2.9,
            bis_true=51.3)),
        (keys.bis("or1", "monitor1"), messages.BisMeasurement(
            source="monitor1", seq=step, stamp_us=us + 150, t_s=t, step=step, bis=52.1, signal_quality_pct=95.0,
            valid=True)),
        (keys.pump_command("or1", "pump1"), messages.PumpCommand(
            source="controller1", seq=step, stamp_us=us + 300, controller_id="controller1", t_s=t, step=step,
            action="rate", rate_ml_per_h=412.5, ttl_s=messages.DEFAULT_TTL_S)),
        (keys.pump_status("or1", "pump1"), messages.PumpStatus(
            source="pump1", seq=step, stamp_us=us + 450, t_s=t, step=step, state="infusing", rate_ml_per_h=412.5,
            delivered_mg_per_s=1.1458333333333333, infused_ml=61.0, infused_mg=610.0, remaining_ml=439.0,
            bolus_remaining_ml=0.0, lease_holder="controller1", alarms=[], drug="propofol", concentration_mg_per_ml=10.0)),
        (keys.pump_answer("or1", "pump1"), messages.PumpAnswer(
            source="pump1", seq=step, stamp_us=us + 460, command_source="controller1", command_seq=step, t_s=t,
            step=step, accepted=True, applied_rate_ml_per_h=412.5)),
    ]


def foreign_monitor_messages() -> list[tuple[str, Message]]:
    """(key, message) a foreign wall-clock monitor `acme1` answers and puts as it joins room or1."""
    return [
        (keys.info("or1", "monitor", "acme1"), messages.DeviceInfo(
            source="acme1", seq=0, stamp_us=EXAMPLE_STAMP_US, kind="monitor", room="or1",
            software_version="acme-bis 2.1", clock="wall", dt_s=1.0, schema_versions=messages.schema_versions(),
            detail={"patient": "patient1", "bis_min": "0", "bis_max": "100"})),
        (keys.bis("or1", "acme1"), messages.BisMeasurement(
            source="acme1", seq=0, stamp_us=EXAMPLE_STAMP_US + 1_000_000, t_s=0.0, step=0, bis=97.4,
            signal_quality_pct=98.0, valid=True)),
    ]


def examples_section() -> str:
    """The worked examples' messages exactly as they travel (key, then the JSON payload)."""
    lock = "\n\n".join(_json(k, m) for k, m in lockstep_messages())
    foreign = "\n\n".join(_json(k, m) for k, m in foreign_monitor_messages())
    return (f"One lockstep step (step 12), in the order the messages travel:\n\n```text\n{lock}\n```\n\n"
            f"A foreign monitor joining: its info reply, then its first sample:\n\n```text\n{foreign}\n```\n")


SECTIONS: dict[str, Callable[[], str]] = {"keys": keys_section, "messages": messages_section,
                                          "constants": constants_section, "examples": examples_section}


def _marker(name: str) -> re.Pattern[str]:
    return re.compile(rf"(<!-- generated: {re.escape(name)} -->\n)(.*?)(<!-- end generated: {re.escape(name)} -->)",
                      re.DOTALL)


def generated(name: str) -> str:
    """What the code generates for section `name`, as it stands between the markers."""
    return "\n" + SECTIONS[name]() + "\n"


def current(text: str, name: str, path: str = DOC_NAME) -> str:
    """The text between the markers of section `name` in `text`."""
    found = _marker(name).findall(text)
    if len(found) != 1:
        raise ProtocolDocError(path, f"expected one generated section {name!r} "
                                     f"(<!-- generated: {name} --> ... <!-- end generated: {name} -->), found {len(found)}")
    return str(found[0][1])


def _replacer(body: str) -> Callable[[re.Match[str]], str]:
    return lambda m: m.group(1) + body + m.group(3)


def update(text: str, path: str = DOC_NAME) -> str:
    """`text` with every generated section replaced by what the code generates."""
    for name in SECTIONS:
        current(text, name, path)  # exactly one of each
        text = _marker(name).sub(_replacer(generated(name)), text)
    return text


def differences(text: str, path: str = DOC_NAME) -> dict[str, str]:
    """Section name -> unified diff (document -> code) of every generated section that differs."""
    out = {}
    for name in SECTIONS:
        have, want = current(text, name, path), generated(name)
        if have != want:
            out[name] = "".join(difflib.unified_diff(have.splitlines(True), want.splitlines(True),
                                                     f"{path} ({name})", f"generated ({name})"))
    return out


def check_file(path: str | Path) -> dict[str, str]:
    """`differences` of the file at `path`; ProtocolDocError when it is missing."""
    p = Path(path)
    if not p.exists():
        raise ProtocolDocError(str(p), "not found")
    return differences(p.read_text(encoding="utf-8"), str(p))


def write_file(path: str | Path) -> bool:
    """Rewrite the generated sections of the file at `path` in place; True when anything changed."""
    p = Path(path)
    if not p.exists():
        raise ProtocolDocError(str(p), "not found")
    old = p.read_text(encoding="utf-8")
    new = update(old, str(p))
    if new != old:
        p.write_text(new, encoding="utf-8")
    return new != old
