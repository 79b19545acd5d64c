"""`mcps report FILE`: the HTML anaesthesia record of a real recording, opened in a headless browser.

A short case recorded by `mcps up` (real processes, real Zenoh, a real MCAP file) is rendered by the command
and opened in Debian's chromium (`--dump-dom` and `--screenshot`); a hand-written MCAP file with a lost BIS
signal, an acknowledged alarm, a fault and a target change checks what the page says about them."""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest

from mcps.app.record_html import ReportError, read_case, render, write_report
from mcps.core import keys
from mcps.core.messages import (
    Alarm,
    BisMeasurement,
    CaseEvent,
    ControllerState,
    FaultInjection,
    Message,
    OperatorCommand,
    PatientState,
    PumpStatus,
    RecorderEvent,
    encode,
    schema_name,
)
from recorder.reading import Rec, Recording, load, rewrite

MCPS = [sys.executable, "-m", "mcps"]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-headless-shell")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (Debian: apt-get install -y chromium)")


@pytest.fixture(scope="module")
def report_html(session_mcap, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report") / "case.html"
    r = subprocess.run([*MCPS, "report", str(session_mcap), "-o", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip() == str(out)
    return out


def _chromium(tmp: Path, *args: str) -> subprocess.CompletedProcess:
    assert CHROMIUM is not None
    return subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tmp / 'profile'}",
                           *args], capture_output=True, text=True, timeout=120)


def _external_references(page: str) -> list[str]:
    """Every reference the page would fetch: src/href attributes and CSS url() that are not in-page (#...)
    or data: URIs. (An SVG's xmlns is a name, not a fetch.)"""
    refs = re.findall(r"""(?:src|href)\s*=\s*["']([^"']*)["']""", page)
    refs += re.findall(r"url\(\s*['\"]?([^'\")]*)", page)
    return [r for r in refs if not r.startswith(("#", "data:"))]


def test_report_of_a_case_is_one_self_contained_page(report_html):
    page = report_html.read_text()
    assert _external_references(page) == []
    assert "<link" not in page and "<script" not in page
    assert page.count("<svg") == 1  # the plots, inline
    assert "Anaesthesia record: patient 13" in page
    assert "model-based" in page
    audit = page[page.index("id='audit'"):][:600]
    assert re.search(r"verified</span>: (\d+) of \1 recorded controller states", audit), audit


@needs_chromium
def test_report_renders_in_headless_chromium_and_shows_the_case(report_html, tmp_path):
    r = _chromium(tmp_path, "--dump-dom", report_html.as_uri())
    assert r.returncode == 0, r.stderr[-2000:]
    dom = r.stdout
    assert "Anaesthesia record: patient 13 (38 y, female, 169 cm, 65 kg)" in dom  # patient id and demographics
    # the plots are in the DOM: one inline SVG with the axes' text
    plots = dom[dom.index('id="plots"'):]
    assert "<svg" in plots and "case time (min)" in plots and "BIS measured" in plots and "mL/h" in plots
    assert "Ce effect site (simulation)" in plots and "model Ce (controller)" in plots
    # the metrics with their basis, and the audit's verdict
    metrics = dom[dom.index('class="metrics"'):]
    rows = re.findall(r"<tr><td>([^<]+)</td><td>([^<]+)</td></tr>", metrics[:metrics.index("</table>")])
    assert len(rows) >= 10, rows
    assert any(value not in ("—", "") for _, value in rows)
    assert re.search(r'id="metrics-basis">[^<]*BIS', dom)
    assert re.search(r'id="audit"><span class="ok">verified</span>: (\d+) of \1 recorded', dom)
    assert "patient1" in dom and "pump1" in dom and "device-joined" in dom  # devices and presence

    shot = tmp_path / "report.png"
    r = _chromium(tmp_path, f"--screenshot={shot}", "--window-size=1400,2400", report_html.as_uri())
    assert r.returncode == 0 and shot.stat().st_size > 10_000, r.stderr[-2000:]
    from PIL import Image
    img = np.asarray(Image.open(shot).convert("RGB"))
    assert img.shape[:2] == (2400, 1400)
    plot_band = img[300:1300]  # where the trends are drawn: lines of several colours, not a blank page
    colours = {tuple(int(c) // 32 for c in px) for px in plot_band.reshape(-1, 3)[::37]}
    assert len(colours) > 12, len(colours)


# ------------------------------------------------------------------ a recording written by hand

ROOM = "or1"
LOST = range(40, 60)  # case seconds with electrode off: invalid BIS


WALL_T0_NS = 1_797_000_000 * 10**9  # a wall-clock recording's first receive time (ns since the epoch)


SILENT = range(95, 105)  # case seconds without any BIS reading (the monitor gone), with `extras`
END_S = 120.0  # the patient's end of case, with `extras` (readings after it are not the case's)


def _hand_recording(path: Path, speed: float | None = None, extras: bool = False) -> Path:
    """Two minutes of a case in case time (a lockstep recording), or with `speed` in wall-clock receive time
    (ns since the epoch, the case running `speed` times faster than real time). With `extras`: a silent
    monitor (SILENT), a second controller standing by with a target and model of its own, the patient's end
    of case at END_S with BIS readings after it, and the devices' CaseEvents (case start and end, a mode
    change, the fault taking effect and clearing, the accepted command, a limit reached and cleared)."""
    msgs: list[Rec] = []

    def _rec(topic: str, msg: Message, t_s: float) -> Rec:
        name = schema_name(type(msg))
        log = round(t_s * 1e9) if speed is None else WALL_T0_NS + round(t_s / speed * 1e9)
        return Rec(topic, "json", name, log, log, 0, encode(msg), {"type": name.split(".", 1)[1].split("/")[0]})

    for i in range(0, 126 if extras else 121):
        t = float(i)
        lost = i in LOST
        if i <= 120:
            msgs.append(_rec(keys.patient_state(ROOM, "patient1"), PatientState(
                source="patient1", seq=i, stamp_us=10**15 + i, t_s=t, step=i, cp_ug_per_ml=3.0, ce_ug_per_ml=2.0,
                bis_true=60.0, stimulation_bis=10.0 if 80 <= i < 90 else 0.0, end_of_case=extras and t == END_S), t))
        if not (extras and i in SILENT):
            msgs.append(_rec(keys.bis(ROOM, "monitor1"), BisMeasurement(
                source="monitor1", seq=i, stamp_us=10**15 + i, t_s=t, step=i, bis=0.0 if lost else 55.0,
                signal_quality_pct=0.0 if lost else 95.0, valid=not lost), t))
        if extras:  # a second controller standing by: its target and model are not the case's
            msgs.append(_rec(keys.controller_state(ROOM, "controller2"), ControllerState(
                source="controller2", seq=i, stamp_us=10**15 + i, t_s=t, step=i, algorithm="pid", mode="standby",
                requested_rate_mg_per_s=0.0, target_bis=70.0, model_ce_ug_per_ml=9.0), t))
        msgs.append(_rec(keys.pump_status(ROOM, "pump1"), PumpStatus(
            source="pump1", seq=i, stamp_us=10**15 + i, t_s=t, step=i, state="infusing", rate_ml_per_h=65.0,
            delivered_mg_per_s=65.0 * 10 / 3600, infused_ml=0.018 * i, infused_mg=0.18 * i, remaining_ml=50.0,
            bolus_remaining_ml=0.0, lease_holder="controller1", alarms=[],
            drug="propofol", concentration_mg_per_ml=10.0), t))
        msgs.append(_rec(keys.controller_state(ROOM, "controller1"), ControllerState(
            source="controller1", seq=i, stamp_us=10**15 + i, t_s=t, step=i, algorithm="model-based",
            mode="fallback" if lost else "closed-loop", requested_rate_mg_per_s=0.18,
            target_bis=50.0 if i < 60 else 45.0, model_ce_ug_per_ml=2.1, target_ce_ug_per_ml=2.5), t))
    alarm = keys.alarm(ROOM, "controller", "controller1")
    base: dict[str, Any] = dict(source="controller1", alarm_id="controller1.bis-invalid", priority="medium", condition="bis-invalid",
                text="BIS invalid or absent: fallback (model-based)")
    msgs.append(_rec(alarm, Alarm(seq=0, stamp_us=10**15, t_s=41.0, **base), 41.0))
    msgs.append(_rec(alarm, Alarm(seq=1, stamp_us=10**15, t_s=0.0, acknowledged=True, **base), 45.0))  # an ack
    msgs.append(_rec(alarm, Alarm(seq=2, stamp_us=10**15, t_s=60.0, active=False, acknowledged=True, **base), 60.0))
    fault = keys.fault(ROOM, "monitor", "monitor1")
    msgs.append(_rec(fault, FaultInjection(source="operator1", seq=0, stamp_us=10**15, fault="electrode-off",
                                           active=True), 40.0))
    msgs.append(_rec(fault, FaultInjection(source="operator1", seq=0, stamp_us=10**15, fault="electrode-off",
                                           active=False), 60.0))
    msgs.append(_rec(keys.operator_command(ROOM, "operator1"), OperatorCommand(
        source="operator1", seq=0, stamp_us=10**15, action="set-target-bis", value=45.0), 60.0))
    if extras:
        def case_event(source: str, kind: str, t: float, text: str, value: float = 0.0, detail: str = "") -> None:
            device = {"patient1": "patient", "monitor1": "monitor", "controller1": "controller"}[source]
            msgs.append(_rec(keys.case_events(ROOM, source, device), CaseEvent(
                source=source, seq=len(msgs), stamp_us=10**15, t_s=t, step=int(t), kind=cast(Any, kind), text=text, value=value,
                detail=detail), t))
        case_event("patient1", "case-start", 0.0, "case started: patient 13")
        case_event("monitor1", "fault-injection", 40.0, "electrode-off injected", 1.0, "electrode-off")
        case_event("controller1", "mode-change", 40.0, "closed-loop -> fallback", detail="fallback")
        case_event("controller1", "operator-command", 60.0, "operator1: set-target-bis 45", 45.0, "set-target-bis")
        case_event("monitor1", "fault-injection", 60.0, "electrode-off cleared", 0.0, "electrode-off")
        case_event("controller1", "limit-reached", 70.0, "target Ce at its cap 10 ug/mL", 10.0, "target-ce-at-cap")
        case_event("controller1", "limit-cleared", 75.0, "target Ce below its cap", 0.0, "target-ce-at-cap")
        case_event("patient1", "case-end", END_S, "case ended")
    events = keys.recorder_event(ROOM, "recorder1")
    monitor = keys.alive(ROOM, "monitor", "monitor1")
    msgs.append(_rec(events, RecorderEvent(source="recorder1", seq=0, stamp_us=10**15, kind="device-joined",
                                           key=monitor), 0.0))
    msgs.append(_rec(events, RecorderEvent(source="recorder1", seq=1, stamp_us=10**15, kind="device-left",
                                           key=monitor), 120.0))
    msgs.sort(key=lambda m: m.log_time)
    clock = {"clock": "sim", "time_base": "case"} if speed is None else {"clock": "wall", "time_base": "wall"}
    metadata = [("session", {"session_id": "hand", "room": ROOM, **clock}),
                ("case", {"patient": "13", "noise_seed": "None", "disturbance": "none"}),
                ("device/or1/patient/patient1", {"kind": "patient", "detail.patient": "13", "detail.age_yr": "38",
                                                 "detail.height_cm": "169", "detail.weight_kg": "65", "detail.sex": "F"}),
                ("device/or1/pump/pump1", {"kind": "pump", "drug": "propofol", "concentration_mg_per_ml": "10.0",
                                           "max_rate_ml_per_h": "1200.0"}),
                ("device/or1/controller/controller1", {"kind": "controller", "detail.algorithm": "model-based"})]
    rewrite(Recording(path, msgs, metadata, [], complete=True), path)
    return path


def test_lost_signal_is_a_marked_span_never_bis_zero(tmp_path):
    case = read_case(load(_hand_recording(tmp_path / "hand.mcap")))
    s = case.series
    lost = np.isin(s.bis_t_s, list(LOST))
    assert not s.bis_valid[lost].any() and s.bis_valid[~lost].all()
    assert np.isnan(s.bis[lost]).all() and (s.bis[~lost] == 55.0).all()  # the recorded 0.0 is not drawn
    page = render(case)
    assert page.count(">signal lost<") == 1  # one span, labelled on the plot
    assert "signal lost (BIS invalid)" in page
    assert "stimulation (simulation)" in page


@pytest.mark.parametrize("speed", [None, 10.0], ids=["lockstep", "wall-clock"])
def test_alarm_acknowledgement_faults_and_target_changes_on_the_case_timeline(tmp_path, speed):
    """Times are case times in both time bases: what has no t_s of its own (an acknowledgement, a fault, an
    operator command, a device leaving) is placed by its receive time on the monitor's clock."""
    case = read_case(load(_hand_recording(tmp_path / "hand.mcap", speed)))
    (row,) = case.alarms
    assert (row.raised_s, row.acknowledged_s, row.cleared_s) == (41.0, 45.0, 60.0)  # the ack at its log time
    assert [(e.t_s, e.category) for e in case.events] == [(40.0, "fault"), (41.0, "alarm"), (60.0, "operator"),
                                                           (60.0, "fault")]
    assert [(t, event) for t, event, _ in case.presence] == [(0.0, "device-joined"), (120.0, "device-left")]
    header = dict(case.header)
    assert header["target"] == "BIS 50 -> 45 at 1.0 min"
    assert header["patient"] == "13 (38 y, female, 169 cm, 65 kg)"
    assert header["BIS noise"] == "off"
    page = render(case)
    assert "fault electrode-off on at monitor/monitor1" in page and "set-target-bis 45" in page
    assert "0.68 min (41 s)</td><td>0.75 min (45 s)</td><td>1.00 min (60 s)" in page
    # no controller configuration in this file: the audit says so, and the page shows it
    assert not case.audit_verified and "NOT verified" in page and case.audit_divergence in page


def test_a_recording_without_measurements_is_refused_with_a_reason(tmp_path):
    path = tmp_path / "empty.mcap"
    rewrite(Recording(path, [], [("session", {"room": ROOM})], [], complete=True), path)
    with pytest.raises(ReportError, match="no BIS, pump or patient message"):
        write_report(path, tmp_path / "empty.html")
    r = subprocess.run([*MCPS, "report", str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "no anaesthesia record" in r.stderr


def test_target_in_force_is_named_with_its_changes():
    from mcps.app.record_html import _target_text
    t = np.arange(5.0) * 60
    assert _target_text("BIS ", "", t, np.array([50, 50, 45, 45, 48.0])) == "BIS 50 -> 45 at 2.0 min, 48 at 4.0 min"
    assert _target_text("BIS ", "", t, np.full(5, np.nan)) == ""  # a TCI has no BIS target
    assert _target_text("effect-site Ce ", " µg/mL", t, np.full(5, 4.0)) == "effect-site Ce 4 µg/mL"


def test_a_silent_monitor_is_a_no_reading_span_and_never_a_made_up_line(tmp_path):
    """Where no reading came at all (the monitor gone), the series has NaN and valid=False on the monitor's
    grid (recorder.info.recorded_case) and the page shades a "no reading" span: matplotlib draws no line
    from the reading before the gap to the one after."""
    case = read_case(load(_hand_recording(tmp_path / "hand.mcap", extras=True)))
    s = case.series
    silent = np.isin(s.bis_t_s, list(SILENT))
    assert silent.sum() == len(SILENT)  # the grid holds the silent seconds
    assert np.isnan(s.bis[silent]).all() and not s.bis_valid[silent].any() and not s.bis_received[silent].any()
    assert s.bis_received[~silent].all()
    page = render(case)
    assert page.count(">no reading<") == 1 and "no reading (monitor silent)" in page
    assert page.count(">signal lost<") == 1  # the invalid readings remain a span of their own


def test_only_the_controller_in_charge_and_only_the_case_are_drawn(tmp_path):
    """A standby controller's states (its own target 70 and model Ce 9) mix neither into the target line nor
    into the mode lane; BIS readings after the patient's end of case are not the case's."""
    case = read_case(load(_hand_recording(tmp_path / "hand.mcap", extras=True)))
    s = case.series
    assert set(s.mode) == {"closed-loop", "fallback"}
    assert set(s.target_bis.tolist()) == {50.0, 45.0} and len(s.target_t_s) == 121
    assert np.nanmax(s.model_ce_ug_per_ml) == 2.1
    assert s.bis_t_s[-1] < END_S and s.bis_t_s[-1] == 119.0
    assert dict(case.header)["target"] == "BIS 50 -> 45 at 1.0 min"


def test_case_events_are_listed_and_marked_and_the_case_bounds_named(tmp_path):
    """The devices' CaseEvents: fault-injection, operator-command and limits are numbered events (a cleared
    fault among them); the case's start and end are named above the table; mode changes are the lane."""
    case = read_case(load(_hand_recording(tmp_path / "hand.mcap", extras=True)))
    kinds = [(e.t_s, e.category, e.text) for e in case.events if e.category != "alarm"]
    assert kinds == [(40.0, "fault", "fault-injection: electrode-off injected"),
                     (60.0, "operator", "operator-command: operator1: set-target-bis 45"),
                     (60.0, "fault", "fault-injection: electrode-off cleared"),
                     (70.0, "case", "limit-reached: target Ce at its cap 10 ug/mL"),
                     (75.0, "case", "limit-cleared: target Ce below its cap")]
    assert case.bounds == ((0.0, "started", "patient1"), (END_S, "ended", "patient1"))
    page = render(case)
    assert "The case started at 0.00 min (patient1); ended at 2.00 min (patient1)." in page
    assert "limit-reached: target Ce at its cap 10 ug/mL" in page
    assert "set-target-bis 45" in page and page.count("set-target-bis 45") == 1  # the command once, not twice
    assert "No alarm, operator command" not in page
    # numbered markers over the plot: six events (the alarm too), every number under one label or another
    from mcps.app.record_html import _marker_labels
    labels = _marker_labels(case.events, 2.0)
    assert len(case.events) == 6 and labels[0][0] == 1 and labels[-1][1] == 6
    assert all(b[0] == a[1] + 1 for a, b in zip(labels, labels[1:]))


def test_metric_headings_follow_the_initial_target(tmp_path):
    """TT, US, ST10 and ST20 are relative to the initial target: the record's headings carry its numbers."""
    case = read_case(load(_hand_recording(tmp_path / "hand.mcap")))
    assert case.summary.target0_bis == 50.0
    page = render(case)
    assert "TT&lt;55 min" in page and "ST10 (45-55) min" in page and "US (&lt;45)" in page
    assert "initial target T0 = BIS 50" in page
