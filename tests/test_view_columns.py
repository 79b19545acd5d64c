"""The Rerun view's rows without a viewer: entity paths, the per-type column functions, and the offline
converter and the live view agreeing on the same messages (real MCAP files for the converter)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import cast

import numpy as np
import pytest

from mcps.core import keys
from mcps.core.messages import (
    Alarm,
    BisMeasurement,
    ControllerState,
    Message,
    Mode,
    Modes,
    PatientState,
    PumpAnswer,
    PumpStatus,
    RecorderEvent,
    encode,
)
from recorder.reading import load
from recorder.view import CaseClock, Device, LiveRows, build, entity_path
from recorder.view.columns import Batch
from recorder.writer import McapSession, RecorderConfig

T0_NS = 1_800_000_000_000_000_000
STEP_NS = 10_000_000  # lockstep: 1 s of case time in 10 ms


def pump_status(t: int, rate: float) -> PumpStatus:
    return PumpStatus(source="pump1", seq=t, stamp_us=(T0_NS + t * STEP_NS) // 1000, t_s=float(t), step=t, state="infusing",
                      rate_ml_per_h=rate, delivered_mg_per_s=rate / 360.0, infused_ml=t * rate / 3600.0,
                      infused_mg=t * rate / 360.0, remaining_ml=50.0, bolus_remaining_ml=0.0, lease_holder="controller1",
                      alarms=[])


def case(room: str, rate0: float, n: int = 6) -> list[tuple[str, Message, int]]:
    """(key, message, receive ns) of a short case in `room`: patient, monitor (sample 2 invalid), pump
    (rates rate0, rate0 + 1, ...), controller (fallback at sample 3), one refused command, one alarm."""
    out: list[tuple[str, Message, int]] = []
    for t in range(n):
        recv = T0_NS + t * STEP_NS
        out.append((keys.patient_state(room, "patient1"), PatientState(
            source="patient1", seq=t, stamp_us=recv // 1000, t_s=float(t), step=t, cp_ug_per_ml=0.5 * t, ce_ug_per_ml=0.2 * t,
            bis_true=95.0 - t), recv))
        out.append((keys.bis(room, "monitor1"), BisMeasurement(
            source="monitor1", seq=t, stamp_us=recv // 1000, t_s=float(t), step=t, bis=94.0 - t, signal_quality_pct=95.0,
            valid=t != 2), recv + 1000))
        out.append((keys.pump_status(room, "pump1"), pump_status(t, rate0 + t), recv + 2000))
        mode = cast(Mode, Modes.FALLBACK if t == 3 else Modes.CLOSED_LOOP)
        out.append((keys.controller_state(room, "controller1"), ControllerState(
            source="controller1", seq=t, stamp_us=recv // 1000, t_s=float(t), step=t, algorithm="model-based", mode=mode,
            target_bis=50.0, requested_rate_mg_per_s=1.0, target_ce_ug_per_ml=3.0, model_ce_ug_per_ml=0.2 * t,
            innovation_ug_per_ml=0.0), recv + 3000))
    out.append((keys.pump_answer(room, "pump1"), PumpAnswer(
        source="pump1", seq=0, stamp_us=T0_NS // 1000, command_source="controller1", command_seq=7, t_s=4.0, step=4,
        accepted=False, applied_rate_ml_per_h=0.0, reason="rate above the drug library's limit"), T0_NS + 4 * STEP_NS + 4000))
    out.append((keys.alarm(room, "monitor", "monitor1"), Alarm(
        source="monitor1", seq=0, stamp_us=T0_NS // 1000, t_s=2.0, alarm_id="a1", priority="medium", condition="bis-invalid",
        text="BIS invalid"), T0_NS + 2 * STEP_NS + 5000))
    return out


def presence(room: str) -> list[tuple[str, bool, int]]:
    """(alive key, alive, ns): every device of the case joins before it, the monitor leaves after."""
    joined = [(keys.alive(room, kind, f"{kind}1"), True, T0_NS - 1000 * (i + 1))
              for i, kind in enumerate(("patient", "monitor", "pump", "controller"))]
    return [*joined, (keys.alive(room, "monitor", "monitor1"), False, T0_NS + 10 * STEP_NS)]


def write_mcap(path: Path, messages: list[tuple[str, Message, int]], changes: list[tuple[str, bool, int]],
               rec_room: str) -> Path:
    """A real recording of `messages` as the recorder writes it, presence changes as its RecorderEvents."""
    s = McapSession(RecorderConfig(out=path))
    items: list[tuple[str, Message, int]] = list(messages)
    for i, (key, alive, ns) in enumerate(changes):
        items.append((keys.recorder_event(rec_room, "recorder1"), RecorderEvent(
            source="recorder1", seq=i, stamp_us=ns // 1000, kind="device-joined" if alive else "device-left", key=key), ns))
    seqs: dict[str, int] = {}
    for key, msg, recv in sorted(items, key=lambda x: x[2]):
        seq = seqs[key] = seqs.get(key, -1) + 1
        s.write(key, type(msg).__name__, True, encode(msg), recv, msg.stamp_us * 1000, seq)
    s.finish()
    return s.paths[0]


def live(messages: list[tuple[str, Message, int]], changes: list[tuple[str, bool, int]], several_rooms: bool) -> Batch:
    rows = LiveRows(several_rooms=several_rooms, origin_ns=T0_NS)
    items: list[tuple[str, bytes | bool, int]] = [(k, encode(m), ns) for k, m, ns in messages]
    return rows.handle(sorted([*items, *changes], key=lambda x: x[2]))


def by_case_time(b: Batch, entity: str) -> list[float]:
    s = b.scalars[entity]
    return list(s.values[np.argsort(s.case_s, kind="stable")])


def test_entity_path_names_devices_by_id_in_one_room_and_by_room_and_id_when_there_can_be_several():
    or1, or2 = Device("or1", "pump", "pump1"), Device("or2", "pump", "pump1")
    assert entity_path("infusion/rate_ml_per_h", or1, several_rooms=False) == "infusion/rate_ml_per_h/pump1"
    assert entity_path("infusion/rate_ml_per_h", or1, True) != entity_path("infusion/rate_ml_per_h", or2, True)
    assert entity_path("infusion/rate_ml_per_h", or2, True) == "infusion/rate_ml_per_h/or2.pump1"
    # presence is shared by every kind: a monitor and a pump of the same id stay apart
    assert entity_path("presence", Device("or1", "monitor", "x"), False) != entity_path("presence", Device("or1", "pump", "x"), False)
    assert Device.of_key(keys.pump_status("or2", "pump1")) == or2
    assert Device.of_key("not/an/mcps/key/at_all") is None


def test_live_rows_keep_two_rooms_with_the_same_pump_id_apart():
    b = live(case("or1", 100.0) + case("or2", 500.0), presence("or1") + presence("or2"), several_rooms=True)
    assert by_case_time(b, "infusion/rate_ml_per_h/or1.pump1") == [100.0 + t for t in range(6)]
    assert by_case_time(b, "infusion/rate_ml_per_h/or2.pump1") == [500.0 + t for t in range(6)]
    assert "infusion/rate_ml_per_h/pump1" not in b.scalars
    assert b.styles["infusion/rate_ml_per_h/or2.pump1"].name == "rate (or2.pump1)"
    assert by_case_time(b, "presence/monitor/or1.monitor1") == [1.0, 0.0]
    assert by_case_time(b, "presence/monitor/or2.monitor1") == [1.0, 0.0]


def test_converter_and_live_view_log_the_same_rows_for_the_same_messages(tmp_path):
    """The anti-drift check: one recording of two rooms through the converter, the same messages through
    the live view's rows: the same entities, the same values on the same case times."""
    msgs = case("or1", 100.0) + case("or2", 500.0)
    changes = presence("or1") + presence("or2")
    offline = build(load(write_mcap(tmp_path / "two.mcap", msgs, changes, rec_room="or1")))
    online = live(msgs, changes, several_rooms=True)
    assert set(offline.scalars) == set(online.scalars)
    assert {e for e in offline.scalars if "pump1" in e} == {
        f"{sig}/{room}.pump1" for sig in ("infusion/rate_ml_per_h", "infusion/mg_per_s/delivered", "dose/infused_mg",
                                          "presence/pump") for room in ("or1", "or2")}
    for ent in offline.scalars:
        if ent.startswith("presence/"):  # the converter closes each staircase at the end of the recording
            assert by_case_time(offline, ent)[:-1] == by_case_time(online, ent), ent
        else:
            np.testing.assert_array_equal(np.sort(offline.scalars[ent].case_s), np.sort(online.scalars[ent].case_s), ent)
            np.testing.assert_array_equal(by_case_time(offline, ent), by_case_time(online, ent), ent)  # NaN == NaN
    assert offline.styles == online.styles
    for ent in ("events/alarms", "events/pumps", "events/controller", "events/recorder"):
        assert sorted(zip(offline.texts[ent].text, offline.texts[ent].level)) == \
            sorted(zip(online.texts[ent].text, online.texts[ent].level)), ent


def test_a_recording_of_one_room_names_devices_by_id(tmp_path):
    b = build(load(write_mcap(tmp_path / "one.mcap", case("or1", 100.0), presence("or1"), rec_room="or1")))
    assert by_case_time(b, "infusion/rate_ml_per_h/pump1") == [100.0 + t for t in range(6)]
    assert not [e for e in b.scalars if "or1." in e]


def test_invalid_bis_refusals_alarms_and_mode_changes_are_shown():
    b = live(case("or1", 100.0), [], several_rooms=False)
    measured = by_case_time(b, "bis/measured/monitor1")  # every sample a row; the invalid one a gap (NaN)
    assert math.isnan(measured[2]) and measured[:2] + measured[3:] == [94.0, 93.0, 91.0, 90.0, 89.0]
    assert by_case_time(b, "bis/invalid/monitor1") == [92.0]  # only sample 2, at the value the monitor reported
    assert b.styles["bis/invalid/monitor1"].points
    ctl = b.texts["events/controller"]
    assert ctl.text == ["controller1 mode: closed-loop (model-based)", "controller1 mode: fallback (model-based)",
                        "controller1 mode: closed-loop (model-based)"]
    assert ctl.level == ["INFO", "WARN", "INFO"] and ctl.case_s == [0.0, 3.0, 4.0]
    assert b.texts["events/alarms"].level == ["WARN"] and "bis-invalid" in b.texts["events/alarms"].text[0]
    assert b.texts["events/pumps"].text == ["pump1 refused command 7 of controller1: rate above the drug library's limit"]
    lower, upper = b.scalars["bis/band/lower"], b.scalars["bis/band/upper"]
    assert list(lower.case_s) == [0.0, 5.0] and list(lower.values) == [40.0, 40.0] and list(upper.values) == [60.0, 60.0]


def test_live_rows_carry_modes_and_case_time_from_one_drain_to_the_next():
    rows = LiveRows(several_rooms=False, origin_ns=T0_NS)
    msgs = [(k, encode(m), ns) for k, m, ns in case("or1", 100.0)]
    first = rows.handle([x for x in msgs if x[2] < T0_NS + 3 * STEP_NS])
    second = rows.handle([x for x in msgs if x[2] >= T0_NS + 3 * STEP_NS])
    assert first.texts["events/controller"].text == ["controller1 mode: closed-loop (model-based)"]
    assert [t.split(": ")[1] for t in second.texts["events/controller"].text] == ["fallback (model-based)",
                                                                                  "closed-loop (model-based)"]
    # a presence change with no case time of its own: from the last patient state on, at wall-clock rate
    third = rows.handle([(keys.alive("or1", "pump", "pump1"), False, T0_NS + 5 * STEP_NS + 2_000_000_000)])
    assert third.scalars["presence/pump/pump1"].case_s[0] == pytest.approx(7.0)


def test_live_rows_refuse_what_does_not_decode_and_never_plot_it():
    rows = LiveRows(several_rooms=False, origin_ns=T0_NS)
    b = rows.handle([(keys.bis("or1", "monitor1"), b'{"schema": "mcps.BisMeasurement/2", "bis": 300}', T0_NS),
                     (keys.bis("or1", "monitor1"), encode(pump_status(0, 1.0)), T0_NS)])  # wrong type for the key
    assert (rows.received, rows.refused) == (0, 2)
    assert b.rows() == {}


def test_case_clock_interpolates_lockstep_and_extrapolates_at_wall_rate():
    # a lockstep case: 100 s of case time in 1 s of wall time, starting 2 s after the origin
    log_ns = np.array([2_000_000_000, 2_500_000_000, 3_000_000_000])
    clock = CaseClock(log_ns, np.array([0.0, 50.0, 100.0]), 0)
    np.testing.assert_allclose(clock([1_000_000_000, 2_250_000_000, 3_000_000_000, 4_000_000_000]),
                               [-1.0, 25.0, 100.0, 101.0])
