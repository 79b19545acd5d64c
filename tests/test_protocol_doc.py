"""PROTOCOL.md, the written contract, against the code: its generated sections (key table, field tables,
constants, example messages) must be what `mcps.core.protocol_doc` generates now, every key function and
every message type must be in it, and the numbers its prose states must be the code's."""
from __future__ import annotations

import inspect
import json
import re
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest

from controller.inputs import InputLimits
from controller.pairing import WINDOW_STEPS
from devices.patient.node import PatientNodeConfig
from devices.pump.model import DrugLibraryEntry
from devices.pump.safety import MAX_SEQ_STEP, SafetyConfig
from mcps.core import keys, messages, protocol_doc
from mcps.core.messages import MESSAGE_TYPES, Message, decode, encode, schema_name
from mcps.core.protocol_doc import ProtocolDocError

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "PROTOCOL.md"


@pytest.fixture(scope="module")
def text() -> str:
    return DOC.read_text(encoding="utf-8")


def _all_subclasses(t: type) -> set[type]:
    out: set[type] = set()
    subs: list[type] = type.__subclasses__(t)
    for s in subs:
        out |= {s, *_all_subclasses(s)}
    return out


def _message_classes() -> set[type]:
    """Every Message subclass the project defines (test modules' own ones aside)."""
    return {t for t in _all_subclasses(Message) if t.__module__.startswith(("mcps.", "devices.", "controller.",
                                                                             "recorder."))}


# -- drift ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("section", list(protocol_doc.SECTIONS))
def test_generated_section_is_what_the_code_generates(text: str, section: str) -> None:
    diff = protocol_doc.differences(text, str(DOC)).get(section)
    assert diff is None, (f"PROTOCOL.md's generated section {section!r} differs from the code; run "
                          f"`mcps protocol-doc` and review the change:\n{diff}")


def test_a_changed_table_is_found_and_shown_as_a_diff(text: str) -> None:
    bad = text.replace("| `pump_answer` | put |", "| `pump_answer` | queryable |", 1)
    assert bad != text
    diffs = protocol_doc.differences(bad)
    assert list(diffs) == ["keys"]
    assert "-| `mcps/<room>/pump/<id>/answer` | `pump_answer` | queryable |" in diffs["keys"]
    assert "+| `mcps/<room>/pump/<id>/answer` | `pump_answer` | put |" in diffs["keys"]
    assert protocol_doc.update(bad) == text  # and rewriting puts it right, touching nothing else


def test_update_keeps_the_prose_and_refuses_a_document_without_its_markers(text: str) -> None:
    prose = "\n\nA paragraph written by hand.\n"
    assert protocol_doc.update(text + prose) == text + prose
    with pytest.raises(ProtocolDocError, match="expected one generated section 'constants'"):
        protocol_doc.update(text.replace("<!-- end generated: constants -->", ""))


def test_cli_check_fails_on_a_stale_document_and_rewrite_fixes_it(tmp_path: Path, text: str) -> None:
    stale = tmp_path / "PROTOCOL.md"
    stale.write_text(text.replace("| DeviceInfo | `", "| DeviceInfo (old) | `", 1), encoding="utf-8")
    cmd = [sys.executable, "-m", "mcps.app.cli", "protocol-doc", "--path", str(stale)]
    r = subprocess.run([*cmd, "--check"], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "generated sections out of date: messages" in r.stderr
    assert "-| DeviceInfo (old) |" in r.stderr  # the diff is shown
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and stale.read_text(encoding="utf-8") == text
    r = subprocess.run([*cmd, "--check"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


# -- completeness ---------------------------------------------------------------------------------------
def test_every_key_function_is_in_the_key_table_or_listed_as_a_wildcard_or_helper(text: str) -> None:
    public = {n for n, f in inspect.getmembers(keys, inspect.isfunction) if not n.startswith("_")
              and f.__module__ == keys.__name__}
    covered = ({s.function for s in keys.KEY_TABLE} | {f for f, _, _ in protocol_doc.WILDCARDS}
               | {f for f, _ in protocol_doc.HELPERS})
    assert public - covered == set(), "a key function without an entry in keys.KEY_TABLE (or protocol_doc's lists)"
    assert covered - public == set(), "an entry naming no function of mcps.core.keys"
    for name in sorted(public):
        assert f"`{name}`" in text, f"keys.{name} is not in PROTOCOL.md"


def test_every_message_type_has_its_field_table(text: str) -> None:
    assert _message_classes() == set(MESSAGE_TYPES), "a Message subclass missing from messages.MESSAGE_TYPES"
    for t in MESSAGE_TYPES:
        assert f"\n### {t.__name__}\n\nSchema tag `{schema_name(t)}`" in text, f"{t.__name__} has no field table"
        for f in t.__struct_fields__:
            assert f"| `{f}` |" in text


def test_every_field_is_described() -> None:
    missing = [f"{t.__name__}.{row[0]}" for t in MESSAGE_TYPES for row in protocol_doc.fields(t) if not row[4]]
    assert missing == [], "fields without a description (add a Meta description or a protocol_doc.FIELD_NOTES entry)"


def test_field_notes_name_real_fields() -> None:
    names = {t.__name__: set(t.__struct_fields__) | {"schema"} for t in MESSAGE_TYPES}
    for msg, field in protocol_doc.FIELD_NOTES:
        assert field in (set().union(*names.values()) if msg == "*" else names[msg]), (msg, field)


def test_the_key_table_agrees_with_the_keys_the_code_builds() -> None:
    types = {t.__name__ for t in MESSAGE_TYPES}
    for s in keys.KEY_TABLE:
        assert s.declared_as in ("put", "queryable", "liveliness")
        assert set(s.kinds) <= set(keys.KINDS) and s.kinds
        assert (s.message in types) == (s.declared_as != "liveliness"), s
        assert s.reply == "" or any(r.function == s.reply for r in keys.KEY_TABLE)
        for kind in s.kinds:
            key = f"mcps/or1/{kind}/x1/{s.signal}"
            if s.declared_as == "queryable":
                assert s.signal in keys.QUERYABLES[kind]
                assert keys.queryable("or1", kind, "x1", s.signal) == key
            elif s.declared_as == "put":
                assert keys.message_type_name(key) == s.message, key
            fn = getattr(keys, s.function)
            params = list(inspect.signature(fn).parameters)
            args = {"room": "or1", "kind": kind, "dev": "x1", "pump": "x1", "name": s.signal}
            assert fn(*(args[p] for p in params)) == key
    served = {(k, q) for k, qs in keys.QUERYABLES.items() for q in qs}
    tabled = {(k, s.signal) for s in keys.KEY_TABLE if s.declared_as == "queryable" for k in s.kinds}
    assert served == tabled, "every queryable of keys.QUERYABLES has its row"


# -- the examples are genuine messages ------------------------------------------------------------------
def test_example_messages_decode_and_are_canonical(text: str) -> None:
    shown = re.findall(r"^(mcps/\S+)\n(\{.*\})$", text, flags=re.MULTILINE)
    expected = [*protocol_doc.lockstep_messages(), *protocol_doc.foreign_monitor_messages()]
    assert len(shown) == len(expected)
    for (key, payload), (want_key, want) in zip(shown, expected):
        assert key == want_key
        msg = decode(payload.encode(), key=key)
        assert msg == want and encode(msg) == payload.encode()  # re-encoding gives the very bytes: canonical
        assert keys.message_type_name(key) in (type(msg).__name__, None)
        assert json.loads(payload)["schema"] == schema_name(type(msg))


def test_the_example_monitor_passes_the_controllers_compatibility_check() -> None:
    from controller.discovery import LoopNeeds, check_compatible
    info = protocol_doc.foreign_monitor_messages()[0][1]
    assert isinstance(info, messages.DeviceInfo)
    check_compatible(info, LoopNeeds(clock="wall"))  # raises Incompatible otherwise


# -- the prose's numbers are the code's -----------------------------------------------------------------
def test_numbers_stated_in_the_prose_are_the_codes(text: str) -> None:
    s, d, lim = SafetyConfig(), DrugLibraryEntry(), InputLimits()
    stated = [
        f"`MAX_SEQ_STEP` = {MAX_SEQ_STEP}", f"below {MAX_SEQ_STEP}",
        f"`lease_s` {s.lease_s:g}, `watchdog_s` {s.watchdog_s:g}, `hold_s` {s.hold_s:g}, "
        f"fallback {s.fallback_rate_ml_per_h:g} mL/h, `takeover_grace_s` {s.takeover_grace_s:g}",
        f"{d.drug} {d.concentration_mg_per_ml:g} mg/mL, {d.max_rate_ml_per_h:g} mL/h, bolus {d.max_bolus_ml:g} mL, "
        f"{d.max_dose_mg_per_h:g} mg per hour",
        f"every {PatientNodeConfig.resend_s:g} s", f"more than {WINDOW_STEPS} steps ahead",
        f"one sample period + {lim.clock_skew_s:g} s", f"less {lim.tolerance:.0%}".replace("%", " %"),
        f"by more than {({2.0: 'two'}).get(lim.lead_slack_periods, lim.lead_slack_periods)} periods",
    ]
    flat = " ".join(text.split())
    for phrase in stated:
        assert " ".join(phrase.split()) in flat, f"PROTOCOL.md should state {phrase!r}"


def test_min_stamp_in_the_prose_is_the_gates() -> None:
    from devices.pump import safety
    min_stamp = getattr(safety, "MIN_STAMP_US", 10**15)
    assert min_stamp == 10**15, "PROTOCOL.md states 10^15 us as the least stamp_us a pump takes"


def test_canonical_encoding_rules_stated_hold() -> None:
    """Section 10 tells a vendor how the encoder writes floats and field order: hold it to that."""
    assert msgspec.json.encode([1.0, 0.00001, 1e22]) == b"[1.0,0.00001,1e22]"
    first = next(iter(json.loads(encode(protocol_doc.lockstep_messages()[2][1]))))
    assert first == "schema"


def test_the_gate_rules_are_listed_in_the_order_the_pump_applies_them(text: str) -> None:
    """Section 7's rules 3-12 quote the refusals in the order `CommandGate.check_command` tests them."""
    from devices.pump.safety import CommandGate
    code = inspect.getsource(CommandGate.check_command) + inspect.getsource(CommandGate._check)
    section = text[text.index("3. **Form**"):text.index("## 8.")]
    reasons = ["is not the command's controller_id", "is not microseconds since the Unix epoch",
               "command identity refused", "has no liveliness token", "unknown action", "control lease held by",
               "only the lease holder can release the lease", "s in the future", "stale command",
               "exceeds the drug library maximum", "not after", "maximum dose per hour reached"]
    for where, body in (("devices/pump/safety.py", code), ("PROTOCOL.md", section)):
        found = [(body.find(r), r) for r in reasons]
        assert all(i >= 0 for i, _ in found), f"{where} lacks {[r for i, r in found if i < 0]}"
        assert [r for _, r in sorted(found)] == reasons, f"{where} gives the refusals in another order"


def test_the_kinds_message_types_stated_are_the_controllers() -> None:
    from controller import discovery
    speaks = getattr(discovery, "SPEAKS", None)
    if speaks is None:
        pytest.skip("the controller does not require per-kind schema versions")
    stated = {"patient": ("PatientState",), "monitor": ("BisMeasurement",),
              "pump": ("PumpCommand", "PumpAnswer", "PumpStatus")}  # PROTOCOL.md section 8
    assert speaks == stated


def test_every_pump_alarm_condition_is_listed(text: str) -> None:
    from devices.pump.safety import PRIORITY
    section = text[text.index("## 11. Alarms"):text.index("## 12.")]
    missing = [c for c in PRIORITY if f"`{c}`" not in section]
    assert missing == [], "pump alarm conditions missing from PROTOCOL.md section 11"
