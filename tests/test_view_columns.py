"""The Rerun view's rows without a viewer: entity paths, the per-type column functions, the blueprint, and
the offline converter and the live view agreeing on the same messages (real MCAP files for the converter)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import cast

import msgspec
import numpy as np
import pytest
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from mcps.core import keys
from mcps.core.messages import (
    CASE_ENDED_REASON,
    Alarm,
    BisMeasurement,
    CaseEvent,
    ControllerState,
    DeviceInfo,
    FaultInjection,
    Message,
    Mode,
    Modes,
    OperatorCommand,
    PatientState,
    PumpAnswer,
    PumpStatus,
    RecorderEvent,
    encode,
)
from recorder.reading import load
from recorder.view import CaseClock, Device, LiveRows, blueprint, build, entity_path, layout
from recorder.view.columns import Batch, clock_text
from recorder.writer import McapSession, RecorderConfig, device_metadata

T0_NS = 1_800_000_000_000_000_000
STEP_NS = 10_000_000  # lockstep: 1 s of case time in 10 ms


def pump_status(t: int, rate: float) -> PumpStatus:
    return PumpStatus(source="pump1", seq=t, stamp_us=(T0_NS + t * STEP_NS) // 1000, t_s=float(t), step=t, state="infusing",
                      rate_ml_per_h=rate, delivered_mg_per_s=rate / 360.0, infused_ml=t * rate / 3600.0,
                      infused_mg=t * rate / 360.0, remaining_ml=50.0, bolus_remaining_ml=0.0, lease_holder="controller1",
                      alarms=[], drug="propofol", concentration_mg_per_ml=10.0)


def case(room: str, rate0: float, n: int = 6) -> list[tuple[str, Message, int]]:
    """(key, message, receive ns) of a short case in `room`: patient, monitor (sample 2 invalid: BIS 0, as an
    electrode-off monitor reports it), pump (rates rate0, rate0 + 1, ...), controller (fallback at sample 3),
    one refused command, one alarm raised and cleared, an electrode-off fault injected and cleared, an
    operator's target change and the controller's CaseEvent for it."""
    out: list[tuple[str, Message, int]] = []
    for t in range(n):
        recv = T0_NS + t * STEP_NS
        out.append((keys.patient_state(room, "patient1"), PatientState(
            source="patient1", seq=t, stamp_us=recv // 1000, t_s=float(t), step=t, cp_ug_per_ml=0.5 * t, ce_ug_per_ml=0.2 * t,
            bis_true=95.0 - t), recv))
        out.append((keys.bis(room, "monitor1"), BisMeasurement(
            source="monitor1", seq=t, stamp_us=recv // 1000, t_s=float(t), step=t, bis=0.0 if t == 2 else 94.0 - t,
            signal_quality_pct=0.0 if t == 2 else 95.0, valid=t != 2), recv + 1000))  # electrode off: 0, invalid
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
    out.append((keys.alarm(room, "monitor", "monitor1"), Alarm(
        source="monitor1", seq=1, stamp_us=T0_NS // 1000, t_s=3.0, alarm_id="a1", priority="medium", condition="bis-invalid",
        text="BIS invalid", active=False), T0_NS + 3 * STEP_NS + 5000))
    out.append((keys.fault(room, "monitor", "monitor1"), FaultInjection(
        source="monitor1", seq=0, stamp_us=T0_NS // 1000, fault="electrode-off", active=True), T0_NS + 2 * STEP_NS - 500))
    out.append((keys.fault(room, "monitor", "monitor1"), FaultInjection(
        source="monitor1", seq=1, stamp_us=T0_NS // 1000, fault="electrode-off", active=False), T0_NS + 3 * STEP_NS - 500))
    out.append((keys.operator_command(room, "operator1"), OperatorCommand(
        source="operator1", seq=0, stamp_us=T0_NS // 1000, action="set-target-bis", value=45.0), T0_NS + 4 * STEP_NS + 6000))
    out.append((keys.case_events(room, "controller1", "controller"), CaseEvent(
        source="controller1", seq=0, stamp_us=T0_NS // 1000, t_s=5.0, step=5, kind="target-change",
        text="target BIS 50 -> 45 (operator1)", value=45.0, detail="target-bis"), T0_NS + 5 * STEP_NS + 6000))
    return out


PATIENT_INFO = DeviceInfo(source="patient1", seq=0, stamp_us=T0_NS // 1000, kind="patient", room="or1",
                          software_version="0.1.0", clock="sim", dt_s=1.0, schema_versions={"PatientState": 3},
                          detail={"patient": "13", "age_yr": "38", "height_cm": "169", "weight_kg": "65", "sex": "F"})
PUMP_INFO = DeviceInfo(source="pump1", seq=0, stamp_us=T0_NS // 1000, kind="pump", room="or1", software_version="0.1.0",
                       clock="sim", dt_s=1.0, schema_versions={"PumpStatus": 2}, drug="propofol",
                       concentration_mg_per_ml=10.0, max_rate_ml_per_h=1200.0, max_bolus_ml=30.0)
CONTROLLER_INFO = DeviceInfo(source="controller1", seq=0, stamp_us=T0_NS // 1000, kind="controller", room="or1",
                             software_version="0.1.0", clock="sim", dt_s=1.0, schema_versions={"ControllerState": 3},
                             detail={"algorithm": "model-based", "parameters": '{"target_bis": 50.0}'})
INFOS = (PATIENT_INFO, PUMP_INFO, CONTROLLER_INFO)


def presence(room: str) -> list[tuple[str, bool, int]]:
    """(alive key, alive, ns): every device of the case joins before it, the monitor leaves after."""
    joined = [(keys.alive(room, kind, f"{kind}1"), True, T0_NS - 1000 * (i + 1))
              for i, kind in enumerate(("patient", "monitor", "pump", "controller"))]
    return [*joined, (keys.alive(room, "monitor", "monitor1"), False, T0_NS + 10 * STEP_NS)]


def write_mcap(path: Path, messages: list[tuple[str, Message, int]], changes: list[tuple[str, bool, int]],
               rec_room: str, infos: tuple[DeviceInfo, ...] = (), case_config: str = "{}",
               housekeeping: bool = False) -> Path:
    """A real recording of `messages` as the recorder writes it: presence changes as its RecorderEvents, the
    devices' information as its metadata; with `housekeeping`, its start and a data gap."""
    s = McapSession(RecorderConfig(out=path, case_config=case_config))
    for info in infos:
        s.add_metadata(f"device/{info.room}/{info.kind}/{info.source}", device_metadata(info))
    items: list[tuple[str, Message, int]] = list(messages)
    for i, (key, alive, ns) in enumerate(changes):
        items.append((keys.recorder_event(rec_room, "recorder1"), RecorderEvent(
            source="recorder1", seq=i, stamp_us=ns // 1000, kind="device-joined" if alive else "device-left", key=key), ns))
    if housekeeping:
        items.append((keys.recorder_event(rec_room, "recorder1"), RecorderEvent(
            source="recorder1", seq=len(changes), stamp_us=T0_NS // 1000 - 5_000_000, kind="recorder-started",
            key=keys.room_all(rec_room), detail="session x"), T0_NS - 5_000_000_000))
        items.append((keys.recorder_event(rec_room, "recorder1"), RecorderEvent(
            source="recorder1", seq=len(changes) + 1, stamp_us=T0_NS // 1000, kind="gap", key=keys.bis(rec_room, "monitor1"),
            detail="2 messages missing", missing_from_seq=3, missing_count=2), T0_NS + 4 * STEP_NS))
    seqs: dict[str, int] = {}
    for key, msg, recv in sorted(items, key=lambda x: x[2]):
        seq = seqs[key] = seqs.get(key, -1) + 1
        s.write(key, type(msg).__name__, True, encode(msg), recv, msg.stamp_us * 1000, seq)
    s.finish()
    return s.paths[0]


def live(messages: list[tuple[str, Message, int]], changes: list[tuple[str, bool, int]], several_rooms: bool,
         infos: tuple[DeviceInfo, ...] = ()) -> Batch:
    """The same messages through the live view's rows; each device's information as the reply to the view's
    query when its token appeared."""
    rows = LiveRows(several_rooms=several_rooms)
    items: list[tuple[str, bytes | bool, int]] = [(k, encode(m), ns) for k, m, ns in messages]
    items += [(keys.info(i.room, i.kind, i.source), encode(i), T0_NS - 100) for i in infos]
    return rows.handle(sorted([*items, *changes], key=lambda x: x[2]))


def by_case_time(b: Batch, entity: str) -> list[float]:
    s = b.scalars[entity]
    return list(s.values[np.argsort(s.case_s, kind="stable")])


def states(b: Batch, entity: str) -> list[tuple[float, str]]:
    t = b.states[entity]
    return sorted(zip(t.case_s, t.text), key=lambda x: x[0])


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
    style = b.styles["infusion/rate_ml_per_h/or2.pump1"]
    assert getattr(style, "name", None) == "rate mL/h (or2.pump1)"
    for room in ("or1", "or2"):  # each room its own device strip, its devices named <room>.<id>
        assert [s for _, s in states(b, f"devices/{room}")] == [
            "1 device present", "2 devices present", "3 devices present", "4 devices present", f"absent: {room}.monitor1"]


def test_converter_and_live_view_log_the_same_rows_for_the_same_messages(tmp_path):
    """The anti-drift check: one recording of two rooms through the converter, the same messages through
    the live view's rows: the same entities, the same values on the same case times, the same lanes,
    numerics and logs."""
    msgs = case("or1", 100.0) + case("or2", 500.0)
    changes = presence("or1") + presence("or2")
    offline = build(load(write_mcap(tmp_path / "two.mcap", msgs, changes, rec_room="or1", infos=INFOS)))
    online = live(msgs, changes, several_rooms=True, infos=INFOS)
    assert set(offline.scalars) == set(online.scalars)
    assert {e for e in offline.scalars if "pump1" in e} == {
        f"{sig}/{room}.pump1" for sig in ("infusion/rate_ml_per_h", "dose/infused_mg") for room in ("or1", "or2")} | {
        "infusion/mg_per_kg_per_h/delivered/or1.pump1"}  # the weight is known in or1 only
    for ent in offline.scalars:
        np.testing.assert_array_equal(np.sort(offline.scalars[ent].case_s), np.sort(online.scalars[ent].case_s), ent)
        np.testing.assert_array_equal(by_case_time(offline, ent), by_case_time(online, ent), ent)  # NaN == NaN
    assert offline.styles == online.styles
    assert offline.statics["header/or1"] == online.statics["header/or1"] and set(offline.statics) == {"header/or1", "metrics"}
    assert "too few BIS readings" in offline.statics["metrics"]  # the file's own metrics: the converter alone has them
    assert "computed from the recording" in online.statics["metrics"].lower()
    for group in ("texts", "states", "docs"):
        off, on = getattr(offline, group), getattr(online, group)
        assert {e for e in off if off[e].text} == {e for e in on if on[e].text}, group
        for ent in off:
            assert sorted(zip(off[ent].case_s, off[ent].text, off[ent].level)) == \
                sorted(zip(on[ent].case_s, on[ent].text, on[ent].level)), ent


def test_a_recording_of_one_room_names_devices_by_id(tmp_path):
    b = build(load(write_mcap(tmp_path / "one.mcap", case("or1", 100.0), presence("or1"), rec_room="or1")))
    assert by_case_time(b, "infusion/rate_ml_per_h/pump1") == [100.0 + t for t in range(6)]
    assert not [e for e in b.scalars if "or1." in e]


def test_invalid_bis_is_a_gap_never_a_point_at_0_and_its_span_is_marked_signal_lost():
    b = live(case("or1", 100.0), [], several_rooms=False)
    measured = by_case_time(b, "bis/measured/monitor1")  # every sample a row; the invalid one a gap (NaN)
    assert math.isnan(measured[2]) and measured[:2] + measured[3:] == [94.0, 93.0, 91.0, 90.0, 89.0]
    for ent, col in b.scalars.items():  # the monitor reported 0 at t = 2 s: nothing on the BIS plot is drawn there
        if ent.startswith("bis/"):
            at_2 = col.values[col.case_s == 2.0]
            assert not np.any(at_2 == 0.0), ent
    assert not [e for e in b.scalars if "invalid" in e]  # (no crosses at the reported value either)
    assert states(b, "bis_signal/monitor1") == [(0.0, "valid"), (2.0, "signal lost"), (3.0, "valid")]
    assert b.texts["events/signal"].text == ["0:02  monitor1: BIS signal lost (signal quality 0 %)",
                                             "0:03  monitor1: BIS signal restored after 0:01"]
    assert b.texts["events/signal"].level == ["WARN", "INFO"]
    bis_now = b.docs["numerics/bis/monitor1"]
    assert "SIGNAL LOST" in bis_now.text[2] and "BIS ---" in bis_now.text[2] and "BIS 94" in bis_now.text[0]


def test_the_pumps_answer_after_the_case_end_is_information_not_a_warning():
    ended = (keys.pump_answer("or1", "pump1"), PumpAnswer(
        source="pump1", seq=1, stamp_us=T0_NS // 1000, command_source="controller1", command_seq=8, t_s=5.0, step=5,
        accepted=False, applied_rate_ml_per_h=0.0, reason=CASE_ENDED_REASON), T0_NS + 5 * STEP_NS + 4000)
    b = live([*case("or1", 100.0), ended], [], several_rooms=False)
    pumps = b.texts["events/pumps"]
    assert pumps.level == ["WARN", "INFO"]  # a refusal on the limit warns; the one at the normal end informs
    assert CASE_ENDED_REASON in pumps.text[1]


def test_modes_alarms_refusals_faults_and_operator_commands_are_on_the_lanes_logs_and_markers():
    b = live(case("or1", 100.0), [], several_rooms=False)
    assert states(b, "controller_mode/controller1") == [(0.0, "closed-loop"), (3.0, "fallback"), (4.0, "closed-loop")]
    assert states(b, "alarms/or1") == [(2.0, "medium: bis-invalid (monitor1)"), (3.0, "")]  # raised, cleared: a gap
    alarms = b.texts["events/alarms"]
    assert alarms.level == ["WARN", "INFO"] and "bis-invalid" in alarms.text[0] and alarms.text[1].startswith("0:03  cleared")
    assert b.texts["events/pumps"].text == ["0:04  pump1 refused command 7 of controller1: rate above the drug library's limit"]
    assert b.texts["events/case"].text == ["0:05  controller1: target BIS 50 -> 45 (operator1)"]
    ops = b.texts["events/operator"].text
    assert "0:04  operator1 sent set-target-bis 45" in ops
    assert [t for t in ops if "fault" in t] == ["0:02  fault injection sent to monitor1: electrode-off on",
                                               "0:03  fault injection sent to monitor1: electrode-off off"]
    fault_levels = [lv for t, lv in zip(ops, b.texts["events/operator"].level) if "fault" in t]
    assert fault_levels == ["WARN", "INFO"]  # a cleared fault is information
    marks = {e: [round(float(t), 2) for t in b.scalars[e].case_s] for e in b.scalars if e.startswith("bis/marks/")}
    assert marks == {"bis/marks/alarm": [2.0], "bis/marks/fault": [2.0], "bis/marks/operator": [4.0], "bis/marks/limit": [5.0]}
    assert all(v == layout.MARK_Y > 100.0 for e in marks for v in b.scalars[e].values)  # above the BIS scale
    # the band: the target in force +- 5 (recorder.info.target_band), on the controller's states
    lower, upper = b.scalars["bis/band/lower/controller1"], b.scalars["bis/band/upper/controller1"]
    assert list(lower.case_s) == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    assert set(lower.values) == {45.0} and set(upper.values) == {55.0}


def test_infusion_in_mg_per_kg_per_h_numerics_and_the_case_header_come_from_the_devices_information(tmp_path):
    meta = '{"patient": 13, "algorithm": "model-based", "duration_min": 20.0, "clock": "sim", "noise_seed": 1, ' \
           '"disturbance": "struys"}'
    # as the recorder has it: the controller's answer to its information query names the algorithm only; its
    # parameters come with its configuration (at the start, and again after each change: here the target to 45)
    answered = msgspec.structs.replace(CONTROLLER_INFO, detail={"algorithm": "model-based"})
    retarget = msgspec.structs.replace(CONTROLLER_INFO, seq=1, detail={**CONTROLLER_INFO.detail, "parameters": '{"target_bis": 45.0}'})
    config = keys.device_config("or1", "controller", "controller1")
    msgs = [*case("or1", 100.0), (config, CONTROLLER_INFO, T0_NS - 10), (config, retarget, T0_NS + 5 * STEP_NS)]
    b = build(load(write_mcap(tmp_path / "info.mcap", msgs, presence("or1"), rec_room="or1",
                              infos=(PATIENT_INFO, PUMP_INFO, answered), case_config=meta)))
    rate = b.scalars["infusion/mg_per_kg_per_h/delivered/pump1"]  # delivered mg/s x 3600 / 65 kg
    np.testing.assert_allclose(rate.values, [(100.0 + t) / 360.0 * 3600.0 / 65.0 for t in range(6)])
    np.testing.assert_allclose(b.scalars["infusion/mg_per_kg_per_h/requested/controller1"].values, 3600.0 / 65.0)
    assert b.docs["numerics/infusion/pump1"].text[0].startswith("## 100 mL/h\n\n15.4 mg/kg/h")
    assert b.docs["numerics/controller/controller1"].text[3].startswith("## fallback\n\ntarget BIS 50")
    header = b.statics["header/or1"]
    for part in ("**Patient 13** F, 38 yr, 169 cm, 65 kg", "**model-based**, target BIS 50", "disturbance **struys**",
                 "noise seed 1", "propofol 10 mg/mL, pump max 1200 mL/h", "lockstep (sim clock), 20 min"):
        assert part in header, part
    assert "45" not in header  # the case as set up: the later target is on the plot and in the events
    # without the patient's information there is no weight: no mg/kg/h, the numeric in mg/s
    bare = build(load(write_mcap(tmp_path / "bare.mcap", case("or1", 100.0), [], rec_room="or1")))
    assert not [e for e in bare.scalars if "mg_per_kg" in e]
    assert "mg/s" in bare.docs["numerics/infusion/pump1"].text[0]


def test_the_clinical_events_leave_the_recorders_housekeeping_to_a_tab_of_its_own(tmp_path):
    b = build(load(write_mcap(tmp_path / "hk.mcap", case("or1", 100.0), presence("or1"), rec_room="or1", housekeeping=True)))
    housekeeping = b.texts["events/recorder"].text
    assert any("recorder-started" in t for t in housekeeping) and any("device-joined" in t for t in housekeeping)
    clinical = [t for e in layout.CLINICAL_EVENTS for t in b.texts[e].text]
    assert not [t for t in clinical if "recorder-started" in t or "device-joined" in t or "device-left" in t]
    assert b.texts["events/data"].text == [f"0:04  gap {keys.bis('or1', 'monitor1')}: 2 messages missing"]  # shown: data lost
    assert min(b.texts["events/recorder"].case_s) == 0.0  # what came before the case is at 0, not at -5 s
    assert layout.RECORDER_EVENTS not in layout.CLINICAL_EVENTS


def log_views(bp: rrb.Blueprint) -> dict[str, list[str]]:
    """Name -> contents of every text log of a blueprint, read back from the blueprint's own objects."""
    out: dict[str, list[str]] = {}

    def walk(part: object) -> None:
        if isinstance(part, rrb.TextLogView):
            contents = part.contents
            out[str(part.name)] = [contents] if isinstance(contents, str) else list(contents)  # type: ignore[arg-type]
        for child in getattr(part, "contents", []) if isinstance(part, rrb.Container) else []:
            walk(child)
    for p in bp.root_container.contents if isinstance(bp.root_container, rrb.Container) else []:
        walk(p)
    return out


@pytest.mark.parametrize("several_rooms", [False, True])
def test_the_blueprint_builds_and_saves_with_a_clinical_events_log_first(tmp_path, several_rooms):
    bp = blueprint(several_rooms)
    assert isinstance(bp, rrb.Blueprint)
    logs = log_views(bp)
    assert list(logs) == ["Clinical events", "Recorder and devices (housekeeping)"]
    assert not [c for c in logs["Clinical events"] if "recorder" in c]
    assert logs["Recorder and devices (housekeeping)"] == [f"+ /{layout.RECORDER_EVENTS}"]
    out = tmp_path / "bp.rrd"
    stream = rr.RecordingStream(layout.APP_ID)
    stream.save(out, default_blueprint=bp)
    stream.flush()
    stream.disconnect()
    assert [b.application_id for b in RrdReader(out).blueprints()] == [layout.APP_ID]


def test_live_rows_carry_modes_and_case_time_from_one_drain_to_the_next():
    rows = LiveRows(several_rooms=False)
    msgs = [(k, encode(m), ns) for k, m, ns in case("or1", 100.0)]
    first = rows.handle([x for x in msgs if x[2] < T0_NS + 3 * STEP_NS])
    second = rows.handle([x for x in msgs if x[2] >= T0_NS + 3 * STEP_NS])
    assert states(first, "controller_mode/controller1") == [(0.0, "closed-loop")]
    assert states(second, "controller_mode/controller1") == [(3.0, "fallback"), (4.0, "closed-loop")]
    assert states(second, "bis_signal/monitor1") == [(3.0, "valid")]  # the loss began in the first drain
    assert second.texts["events/signal"].text == ["0:03  monitor1: BIS signal restored after 0:01"]
    # a presence change with no case time of its own: from the last patient state on, at wall-clock rate
    third = rows.handle([(keys.alive("or1", "pump", "pump1"), True, T0_NS + 5 * STEP_NS + 2_000_000_000)])
    assert third.states["devices/or1"].case_s == [pytest.approx(7.0)]


def test_live_rows_refuse_what_does_not_decode_and_never_plot_it():
    rows = LiveRows(several_rooms=False)
    b = rows.handle([(keys.bis("or1", "monitor1"), b'{"schema": "mcps.BisMeasurement/2", "bis": 300}', T0_NS),
                     (keys.bis("or1", "monitor1"), encode(pump_status(0, 1.0)), T0_NS)])  # wrong type for the key
    assert (rows.received, rows.refused) == (0, 2)
    assert b.rows() == {}


def test_case_clock_interpolates_lockstep_and_extrapolates_at_wall_rate_from_0():
    # a lockstep case: 100 s of case time in 1 s of wall time, starting 2 s after the origin
    log_ns = np.array([2_000_000_000, 2_500_000_000, 3_000_000_000])
    clock = CaseClock(log_ns, np.array([0.0, 50.0, 100.0]), 0)
    np.testing.assert_allclose(clock([1_000_000_000, 2_250_000_000, 3_000_000_000, 4_000_000_000]),
                               [0.0, 25.0, 100.0, 101.0])  # before the case: at its start


def test_clock_text_reads_as_minutes_and_seconds():
    assert [clock_text(t) for t in (0.0, 2.4, 61.0, 600.0, 3599.6, 3725.0)] == \
        ["0:00", "0:02", "1:01", "10:00", "1:00:00", "1:02:05"]


def test_live_rows_put_what_came_before_the_case_at_0_and_draw_the_band_drain_by_drain():
    rows = LiveRows(several_rooms=False)
    joins = rows.handle([(k, alive, ns) for k, alive, ns in presence("or1")[:4]])  # seconds before the first state
    assert states(joins, "devices/or1") == [(0.0, "1 device present"), (0.0, "2 devices present"),
                                            (0.0, "3 devices present"), (0.0, "4 devices present")]
    msgs = [(k, encode(m), ns) for k, m, ns in case("or1", 100.0)]
    first = rows.handle([x for x in msgs if x[2] < T0_NS + 3 * STEP_NS])
    second = rows.handle([x for x in msgs if x[2] >= T0_NS + 3 * STEP_NS])
    assert list(first.scalars["bis/band/lower/controller1"].case_s) == [0.0, 1.0, 2.0]
    assert list(second.scalars["bis/band/lower/controller1"].case_s) == [3.0, 4.0, 5.0]  # each state once
    assert "bis/band/upper/controller1" not in rows.handle([]).scalars
    assert joins.statics["metrics"].startswith("**Case metrics**") and "recording" in joins.statics["metrics"]
    assert "metrics" not in first.statics and "metrics" not in second.statics  # the live view's note: once
    info = rows.handle([(keys.info("or1", "patient", "patient1"), encode(PATIENT_INFO), T0_NS + 6 * STEP_NS)])
    assert "noise —" in info.statics["header/or1"] and "disturbance **—**" in info.statics["header/or1"]  # not known live


def _silent_monitor(room: str = "or1") -> list[tuple[str, Message, int]]:
    """`case` over 12 s with the monitor silent from 4 to 8 s (no reading at all, not an invalid one)."""
    return [x for x in case(room, 100.0, n=12) if not (isinstance(x[1], BisMeasurement) and 4.0 <= x[1].t_s <= 8.0)]


def test_the_bis_line_breaks_where_the_monitor_sent_nothing_in_the_converter_and_live(tmp_path):
    """Readings further apart than 1.5 sample periods: a NaN row one period after the last reading before the
    gap (and just before the first after it on the receive-time axis), so Rerun draws no line across it."""
    msgs = _silent_monitor()
    for b in (build(load(write_mcap(tmp_path / "gap.mcap", msgs, [], rec_room="or1", infos=INFOS))),
              live(msgs, [], several_rooms=False, infos=INFOS)):
        col = b.scalars["bis/measured/monitor1"]
        order = np.argsort(col.case_s, kind="stable")
        t, v = col.case_s[order], col.values[order]
        assert list(t) == [0.0, 1.0, 2.0, 3.0, 4.0, 9.0, 10.0, 11.0]
        assert math.isnan(v[2]) and math.isnan(v[4]) and v[5] == 94.0 - 9  # t = 2 invalid, t = 4 the break
        w = col.wall_ns[order]
        assert w[4] == T0_NS + 9 * STEP_NS + 1000 - 1  # just before the reading after the gap
        assert len(b.docs["numerics/bis/monitor1"].text) == 8  # the readings, and "no reading" at the break
        assert "NO READING" in sorted(zip(b.docs["numerics/bis/monitor1"].case_s, b.docs["numerics/bis/monitor1"].text))[4][1]
        assert states(b, "bis_signal/monitor1") == [(0.0, "valid"), (2.0, "signal lost"), (3.0, "valid"),
                                                    (4.0, "no reading"), (9.0, "valid")]
        signal = sorted(zip(b.texts["events/signal"].case_s, b.texts["events/signal"].text, b.texts["events/signal"].level))
        assert signal[-2:] == [(4.0, "0:04  monitor1: no BIS reading (nothing received from the monitor)", "WARN"),
                               (9.0, "0:09  monitor1: BIS signal restored after 0:05", "INFO")]


def test_a_gap_between_two_live_drains_breaks_the_line_too():
    rows = LiveRows(several_rooms=False)
    items = [(k, encode(m), ns) for k, m, ns in _silent_monitor()]
    first = rows.handle([x for x in items if x[2] < T0_NS + 5 * STEP_NS])
    second = rows.handle([x for x in items if x[2] >= T0_NS + 5 * STEP_NS])
    assert not np.isnan(first.scalars["bis/measured/monitor1"].values[-1])
    col = second.scalars["bis/measured/monitor1"]
    assert list(col.case_s) == [3.0 + 1.0, 9.0, 10.0, 11.0] and math.isnan(col.values[0])  # 3 s: the first drain's last


def test_a_standby_controller_draws_no_band_and_the_mode_colours_are_the_records():
    from recorder.info import MODE_COLOURS
    from recorder.view.columns import MODE_COLOR
    standby = [(keys.controller_state("or1", "controller2"), ControllerState(
        source="controller2", seq=t, stamp_us=(T0_NS + t * STEP_NS) // 1000, t_s=float(t), step=t, algorithm="pid",
        mode="standby" if t < 4 else "closed-loop", target_bis=70.0, requested_rate_mg_per_s=0.0),
        T0_NS + t * STEP_NS + 3500) for t in range(6)]
    b = live([*case("or1", 100.0), *standby], [], several_rooms=False)
    lower = b.scalars["bis/band/lower/controller2"]
    assert np.isnan(lower.values[:4]).all() and list(lower.values[4:]) == [65.0, 65.0]  # only once in charge
    target = b.scalars["bis/target/controller2"].values
    assert np.isnan(target[:4]).all() and list(target[4:]) == [70.0, 70.0]  # a standby's target is not in force
    assert len(b.docs["numerics/controller/controller2"].text) == 2  # the numerics: its states in charge alone
    assert MODE_COLOR is MODE_COLOURS
    lane = b.styles["controller_mode/controller1"]
    assert dict(zip(lane.values, lane.colors))["fallback"] == MODE_COLOURS["fallback"]  # type: ignore[union-attr]


def test_the_converter_shows_the_case_metrics_and_their_basis(tmp_path):
    """The metrics panel: recorder.info.recording_metrics of the file (too short here: it says so), headings as
    the record's and the terminal tables' (built from the initial target)."""
    from recorder.info import recorded_case
    from recorder.view.columns import metrics_document
    b = build(load(write_mcap(tmp_path / "m.mcap", case("or1", 100.0), [], rec_room="or1", infos=INFOS)))
    assert b.statics["metrics"].startswith("**Case metrics**") and "too few BIS readings" in b.statics["metrics"]
    assert "measured BIS" in b.statics["metrics"]
    long_case = case("or1", 100.0, n=120)
    rec = load(write_mcap(tmp_path / "long.mcap", long_case, [], rec_room="or1", infos=INFOS))
    md = build(rec).statics["metrics"]
    series = recorded_case(rec)
    m = series.metrics()
    assert m is not None and md == metrics_document(m, series.basis, 50.0)
    assert "on the **measured BIS**, induction relative to the initial target T0 = BIS 50" in md
    assert "| TT<55 min |" in md and "| ST10 (45-55) min |" in md and f"| propofol dose mg | {m.total_dose_mg:.1f} |" in md
