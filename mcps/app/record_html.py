"""`mcps report FILE`: the anaesthesia record of a recording as one self-contained HTML page.

One file, nothing fetched: inline CSS and the plots as inline SVG (matplotlib), so it opens from a USB stick,
prints, and can be attached to a case note. What it shows, all read through `recorder.reading.Recording`
(the project's one typed decoder) and `recorder.info.summarise`:

- a header: patient and demographics, algorithm and target, drug, case configuration (disturbance, noise),
  clock, time base, duration, completeness of the file;
- plots on one case-time axis (minutes): the measured BIS (`recorder.info.recorded_case`, the series the metrics
  are scored on) with the target in force and its band (`recorder.info.target_band`, as the view draws it),
  invalid readings drawn as shaded "signal lost" spans and times without any reading as "no reading" spans (the
  line breaks there: never BIS 0, never a made-up line); the simulated stimulation (simulation truth) on a strip
  of its own; the mode of the controller in charge (a standby's states left out) as a lane in the view's colours
  (`recorder.info.MODE_COLOURS`); the infusion in mL/h with mg/kg/h on the other axis and the pump's limit; the
  cumulative dose in mg and mg/kg; Cp, Ce (simulation truth, wide underneath), the controller's model Ce and
  target Ce; numbered event markers (alarms, operator commands, fault injections, limits reached
  and cleared; mode and target changes are the lane and the target line);
- tables: events, alarms with their acknowledgement and clearing, the case metrics and their BIS basis, the
  audit verdict (`mcps.app.audit.audit`), the devices and their presence (joins, leaves, gaps).

Times are case seconds: a message's own `t_s`; one without (operator commands, fault injections, the
recorder's events, an acknowledgement) takes its log time, which is case time in a lockstep recording and is
mapped onto case time through the BIS monitor's recorded (log time, t_s) pairs in a wall-clock one.
"""
from __future__ import annotations

import datetime as _dt
import html
import io
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mcps.core import keys
from mcps.core.errors import McpsError
from mcps.core.messages import (
    Alarm,
    BisMeasurement,
    CaseEvent,
    FaultInjection,
    OperatorCommand,
    PatientState,
    PumpStatus,
    none_if_unset,
)
from mcps.core.metrics import CaseMetrics
from recorder.info import (
    PROPOFOL,
    REMIFENTANIL,
    TARGET_BAND_BIS,
    UG_PER_MG,
    Summary,
    concentration_text,
    dose_text,
    mode_hex,
    recorded_case,
    summarise,
    target_band,
)
from recorder.reading import Rec, Recording, load

LEGEND_X = 1.09  # legends right of the axes (clear of the mg/kg/h scale), never over the data
# the mode lane's colours and the BIS band (target in force +- TARGET_BAND_BIS) are the view's:
# recorder.info.MODE_COLOURS, recorder.info.target_band
EVENT_COLOURS = {"alarm": "#d62728", "operator": "#1f77b4", "fault": "#ff7f0e", "case": "#e377c2"}  # not a trend colour
# CaseEvent kinds that are events of the page (numbered markers): mode and target changes are drawn as the mode
# lane and the target line, the case's start and end are the axis's ends
CASE_EVENT_CATEGORY = {"operator-command": "operator", "fault-injection": "fault", "limit-reached": "case",
                       "limit-cleared": "case"}


class ReportError(McpsError, ValueError):
    """A recording that holds no case to report (no measurement of any kind)."""

    def __init__(self, path: Path, why: str) -> None:
        self.path, self.why = path, why
        super().__init__(f"{path}: no anaesthesia record can be made: {why}")


@dataclass(frozen=True)
class Event:
    """One clinical event on the case timeline."""

    t_s: float      # case seconds
    category: str   # alarm | operator | fault | case (a key of EVENT_COLOURS)
    source: str
    text: str


@dataclass(frozen=True)
class AlarmRow:
    alarm_id: str
    source: str
    priority: str
    condition: str
    text: str
    raised_s: float
    acknowledged_s: float | None  # case seconds of the first acknowledged report (None: never)
    cleared_s: float | None       # case seconds of the first inactive report (None: active at the end)


@dataclass(frozen=True)
class Series:
    """The case's signals on their own times (case seconds)."""

    bis_t_s: np.ndarray
    bis: np.ndarray              # measured BIS on the monitor's grid (NaN where invalid or no reading came)
    bis_valid: np.ndarray        # bool: a valid reading
    bis_received: np.ndarray     # bool: a reading came (false: the monitor sent nothing at that time)
    dt_s: float                  # the monitor's sample period
    target_t_s: np.ndarray
    target_bis: np.ndarray       # the target in force (NaN: none, e.g. TCI)
    mode_t_s: np.ndarray
    mode: list[str]
    pump_t_s: np.ndarray
    rate_ml_per_h: np.ndarray
    delivered_mg_per_s: np.ndarray
    infused_mg: np.ndarray
    patient_t_s: np.ndarray
    cp_ug_per_ml: np.ndarray
    ce_ug_per_ml: np.ndarray
    stimulation_bis: np.ndarray  # simulation truth: BIS points the stimulation adds, on patient_t_s
    ctrl_t_s: np.ndarray
    model_ce_ug_per_ml: np.ndarray
    target_ce_ug_per_ml: np.ndarray
    # remifentanil (a two-drug case; empty arrays, or NaN requests, without one): its pump's statuses, the
    # two-drug patient's Cp and Ce (on patient_t_s), the controller's request (on ctrl_t_s)
    remi_pump_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    remi_rate_ml_per_h: np.ndarray = field(default_factory=lambda: np.zeros(0))
    remi_infused_mg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    remi_cp_ng_per_ml: np.ndarray = field(default_factory=lambda: np.zeros(0))
    remi_ce_ng_per_ml: np.ndarray = field(default_factory=lambda: np.zeros(0))
    remi_requested_mg_per_s: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def two_drugs(self) -> bool:
        """A remifentanil pump reported, or the patient had remifentanil in it."""
        return bool(self.remi_pump_t_s.size or np.any(self.remi_cp_ng_per_ml > 0.0)
                    or np.any(self.remi_ce_ng_per_ml > 0.0))


@dataclass(frozen=True)
class CaseRecord:
    """Everything the page shows, read from one recording."""

    path: Path
    summary: Summary
    header: list[tuple[str, str]]
    weight_kg: float | None
    concentration_mg_per_ml: float
    max_rate_ml_per_h: float
    series: Series
    events: list[Event]
    alarms: list[AlarmRow]
    audit_line: str
    audit_verified: bool
    audit_samples: int
    audit_states: int
    audit_divergence: str
    metrics_basis: str
    presence: list[tuple[float, str, str]]  # (case s, event, what): devices joining and leaving, gaps
    bounds: tuple[tuple[float, str, str], ...] = ()  # (case s, "started" | "ended", source): the patient's
    # case-start and case-end CaseEvents
    remi_concentration_mg_per_ml: float = 0.0  # the remifentanil pump's syringe (0: no remifentanil pump)


# ---------------------------------------------------------------------------------------------- reading


def _clock(rec: Recording) -> Any:
    """log time (ns) -> case seconds: identity in a lockstep file, else through the recorded (log time, t_s)
    pairs of one clock: the BIS monitor's (what the plots show), else the patient's, else the pump's."""
    if rec.time_base == "case":
        return lambda log_ns: log_ns / 1e9
    for msg_type in (BisMeasurement, PatientState, PumpStatus):
        pairs = sorted((d.rec.log_time, d.msg.t_s) for d in rec.typed(msg_type))  # type: ignore[attr-defined]
        if pairs:
            logs = np.array([p[0] for p in pairs], dtype=float)
            ts = np.array([p[1] for p in pairs])
            return lambda log_ns: float(np.interp(float(log_ns), logs, ts))
    return lambda log_ns: 0.0


def _first_device(summary: Summary, kind: str) -> tuple[str, dict]:
    for name, d in sorted(summary.devices.items()):
        if d.get("kind") == kind:
            return name, d
    return "", {}


def _pump_device(summary: Summary, drug: str) -> tuple[str, dict]:
    """The first pump of `drug` (its DeviceInfo metadata); for propofol, the first pump of any other drug than
    remifentanil, and then any pump (a recording whose pump named no drug)."""
    pumps = [(name, d) for name, d in sorted(summary.devices.items()) if d.get("kind") == "pump"]
    if drug == PROPOFOL:
        return next(((n, d) for n, d in pumps if d.get("drug") != REMIFENTANIL), pumps[0] if pumps else ("", {}))
    return next(((n, d) for n, d in pumps if d.get("drug") == drug), ("", {}))


def _drugs_text(s: Summary) -> str:
    """Every pump with its drug, syringe and limit ("propofol 10 mg/mL (pump1, limit 1200 mL/h); ...")."""
    out = []
    for p in s.pumps:
        parts = keys.device_key(p.key)
        info = s.devices.get(f"{parts[0]}/{parts[1]}/{parts[2]}", {}) if parts is not None else {}
        limit = _float(info.get("max_rate_ml_per_h")) or 0.0
        out.append(f"{p.drug} {concentration_text(p.drug, p.concentration_mg_per_ml)} ({p.pump}"
                   + (f", limit {limit:g} mL/h" if limit else "") + ")")
    return "; ".join(out)


def _float(text: object) -> float | None:
    try:
        v = float(str(text))
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def _opt(v: Any) -> float:
    u = none_if_unset(v)
    return float(u) if u is not None else np.nan


def _series(rec: Recording) -> Series:
    """The case's signals. BIS, its validity and the controller's lines come through
    `recorder.info.recorded_case`, the series the metrics are computed on: the monitor's grid with NaN and
    valid=False where a reading was invalid or never came (the monitor was gone), nothing at or after the
    patient's end of case, and only the controller in charge (a standby's states are not the case's). The
    pump's, the patient's and the controller's lines end at the patient's end-of-case state."""
    c = recorded_case(rec)
    bt, bis, valid, received = c.t_s, c.bis.copy(), c.valid, c.received
    if not bt.size:  # no pump status: no case series; the readings themselves, up to the end of case
        seen: dict[float, tuple[float, bool]] = {}
        for d in rec.typed(BisMeasurement):
            if d.msg.t_s < c.end_s:
                seen.setdefault(round(d.msg.t_s, 6), (d.msg.bis, d.msg.valid))
        bt = np.array(sorted(seen))
        bis = np.array([seen[t][0] for t in bt], dtype=float)
        valid = np.array([seen[t][1] for t in bt], dtype=bool)
        received = np.ones(len(bt), dtype=bool)
    bis[~valid] = np.nan
    cs = [m for m in c.in_charge if m.t_s <= c.end_s]  # the end-of-case state closes every line
    ct = np.array([m.t_s for m in cs])
    statuses = [d.msg for d in rec.typed(PumpStatus) if d.msg.t_s <= c.end_s]
    ps = sorted((m for m in statuses if m.drug != REMIFENTANIL), key=lambda m: m.t_s)  # propofol's
    rs = sorted((m for m in statuses if m.drug == REMIFENTANIL), key=lambda m: m.t_s)
    pt = sorted((d.msg for d in rec.typed(PatientState) if d.msg.t_s <= c.end_s), key=lambda m: m.t_s)
    return Series(
        bis_t_s=bt, bis=bis, bis_valid=valid, bis_received=received, dt_s=c.dt_s,
        target_t_s=ct, target_bis=np.array([_opt(m.target_bis) for m in cs]),
        mode_t_s=ct, mode=[str(m.mode) for m in cs],
        pump_t_s=np.array([m.t_s for m in ps]), rate_ml_per_h=np.array([m.rate_ml_per_h for m in ps]),
        delivered_mg_per_s=np.array([m.delivered_mg_per_s for m in ps]),
        infused_mg=np.array([m.infused_mg for m in ps]),
        patient_t_s=np.array([m.t_s for m in pt]), cp_ug_per_ml=np.array([m.cp_ug_per_ml for m in pt]),
        ce_ug_per_ml=np.array([m.ce_ug_per_ml for m in pt]),
        stimulation_bis=np.array([m.stimulation_bis for m in pt]),
        ctrl_t_s=ct, model_ce_ug_per_ml=np.array([_opt(m.model_ce_ug_per_ml) for m in cs]),
        target_ce_ug_per_ml=np.array([_opt(m.target_ce_ug_per_ml) for m in cs]),
        remi_pump_t_s=np.array([m.t_s for m in rs]), remi_rate_ml_per_h=np.array([m.rate_ml_per_h for m in rs]),
        remi_infused_mg=np.array([m.infused_mg for m in rs]),
        remi_cp_ng_per_ml=np.array([m.cp_remifentanil_ng_per_ml for m in pt]),
        remi_ce_ng_per_ml=np.array([m.ce_remifentanil_ng_per_ml for m in pt]),
        remi_requested_mg_per_s=np.array([_opt(m.requested_remifentanil_rate_mg_per_s) for m in cs]))


def _own_t(msg: Any, d: Rec, clock: Any) -> float:
    t = getattr(msg, "t_s", None)
    if isinstance(t, float) and not (t == 0.0 and getattr(msg, "acknowledged", False) is True):
        return t
    return float(clock(d.log_time))


def _operator_text(m: OperatorCommand) -> str:
    if m.action in ("set-target-bis", "set-target-ce", "bolus"):
        unit = {"set-target-bis": "", "set-target-ce": " ug/mL", "bolus": " mg"}[m.action]
        return f"{m.action} {m.value:g}{unit}"
    if m.action == "switch-algorithm":
        return f"switch-algorithm {m.algorithm}"
    if m.action == "ack-alarm":
        return f"ack-alarm {m.alarm_id}"
    return m.action


def _events_and_alarms(rec: Recording, clock: Any) -> tuple[list[Event], list[AlarmRow]]:
    events: list[Event] = []
    rows: dict[str, dict[str, Any]] = {}
    for d in rec.typed(Alarm):
        a, t = d.msg, _own_t(d.msg, d.rec, clock)
        key = f"{a.source}/{a.alarm_id}"
        row = rows.get(key)
        if a.active and (row is None or row["cleared_s"] is not None):  # raised (again, after it cleared)
            if row is not None:
                rows[f"{key}@{row['raised_s']}"] = rows.pop(key)
            row = rows[key] = {"alarm_id": a.alarm_id, "source": a.source, "priority": a.priority,
                               "condition": a.condition, "text": a.text, "raised_s": t, "acknowledged_s": None,
                               "cleared_s": None}
            events.append(Event(t, "alarm", a.source, f"[{a.priority}] {a.condition}: {a.text}"))
        if row is None:  # a report of an alarm the recording never saw raised
            continue
        if a.acknowledged and row["acknowledged_s"] is None:
            row["acknowledged_s"] = t
        if not a.active and row["cleared_s"] is None:
            row["cleared_s"] = t
    case_events = [d.msg for d in rec.typed(CaseEvent)]
    kinds = {m.kind for m in case_events}
    for m in case_events:
        if m.kind in CASE_EVENT_CATEGORY:
            events.append(Event(m.t_s, CASE_EVENT_CATEGORY[m.kind], m.source, f"{m.kind}: {m.text}"))
    if "operator-command" not in kinds:  # a recording without the controller's events: the commands sent
        for o in rec.typed(OperatorCommand):
            events.append(Event(_own_t(o.msg, o.rec, clock), "operator", o.msg.source, _operator_text(o.msg)))
    if "fault-injection" not in kinds:  # ... and the faults sent
        for f in rec.typed(FaultInjection):
            try:
                _, kind, dev, _ = keys.parse(f.rec.topic)
                target = f"{kind}/{dev}"
            except keys.InvalidKey:
                target = f.rec.topic
            events.append(Event(_own_t(f.msg, f.rec, clock), "fault", f.msg.source,
                                f"fault {f.msg.fault} {'on' if f.msg.active else 'off'} at {target}"))
    events.sort(key=lambda e: e.t_s)
    alarms = sorted((AlarmRow(**r) for r in rows.values()), key=lambda r: r.raised_s)
    return events, alarms


def _header(rec: Recording, s: Summary, series: Series) -> tuple[list[tuple[str, str]], float | None, float, float]:
    case = rec.meta("case")
    _, pat = _first_device(s, "patient")
    _, pump = _pump_device(s, PROPOFOL)
    _, ctrl = _first_device(s, "controller")
    params: dict[str, Any] = {}
    for name, d in rec.metadata:  # the controller's first recorded configuration holds its parameters
        if name.startswith("config/") and d.get("kind") == "controller":
            try:
                params = json.loads(d.get("detail.parameters", "{}"))
            except ValueError:
                params = {}
            break
    weight = _float(pat.get("detail.weight_kg"))
    conc = _float(pump.get("concentration_mg_per_ml")) or 0.0
    demo = ", ".join(x for x in (
        f"{pat['detail.age_yr']} y" if "detail.age_yr" in pat else "",
        {"F": "female", "M": "male"}.get(pat.get("detail.sex", ""), pat.get("detail.sex", "")),
        f"{pat['detail.height_cm']} cm" if "detail.height_cm" in pat else "",
        f"{pat['detail.weight_kg']} kg" if "detail.weight_kg" in pat else "") if x)
    target = _target_text("BIS ", "", series.target_t_s, series.target_bis)
    if not target and isinstance(params.get("target_bis"), (int, float)):
        target = f"BIS {params['target_bis']:g}"
    if not target:  # no BIS target (TCI): the effect-site target the controller steers to
        target = _target_text("effect-site Ce ", " µg/mL", series.ctrl_t_s, series.target_ce_ug_per_ml)
    target = target or "none"
    session = s.session
    case_s = max((float(x[-1]) for x in (series.bis_t_s, series.pump_t_s, series.patient_t_s) if x.size), default=0.0)
    started = _float(session.get("started_ns"))
    start_text = (_dt.datetime.fromtimestamp(started / 1e9, _dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
                  if started else "not recorded")
    noise = case.get("noise_seed", "")
    disturbance = case.get("disturbance", "")
    dose = f"{series.infused_mg[-1]:.0f} mg" if series.infused_mg.size else "not recorded"
    if series.infused_mg.size and weight:
        dose += f" ({series.infused_mg[-1] / weight:.2f} mg/kg)"
    header = [
        ("patient", (f"{pat.get('detail.patient', '?')}" + (f" ({demo})" if demo else "")) if pat else "not recorded"),
        ("algorithm", ctrl.get("detail.algorithm", "not recorded") if ctrl else "not recorded"),
        ("target", target),
        ("drug", f"{pump.get('drug', '?')} {conc:g} mg/mL, pump limit {_float(pump.get('max_rate_ml_per_h')) or 0:g} mL/h"
         if pump else "not recorded") if not series.two_drugs else ("drugs", _drugs_text(s) or "not recorded"),
        ("disturbance", disturbance or "not recorded"),
        ("BIS noise", ("off" if noise in ("", "None") else f"seed {noise}") if case else "not recorded"),
        ("total propofol", dose),
        *([("total remifentanil", dose_text(REMIFENTANIL, s.doses_mg().get(REMIFENTANIL, 0.0), weight)
            if REMIFENTANIL in s.doses_mg() else "not recorded")] if series.two_drugs else []),
        ("started", start_text),
        ("clock", {"sim": "sim (lockstep)", "wall": "wall"}.get(session.get("clock", ""),
                                                               session.get("clock", "not recorded"))),
        ("time base", "case time (lockstep: times are case seconds from 0)" if s.time_base == "case"
         else "wall clock (receive time; plotted on the messages' case time)"),
        ("duration", f"{case_s / 60:.1f} min of case time" + (
            f" ({s.duration_s:.0f} s of wall clock)" if s.time_base != "case" else f" ({case_s:.0f} s)")),
        ("room / session", f"{session.get('room', '?')} / {session.get('session_id', '?')}"),
        ("recording", "complete" if s.complete else f"PARTIAL: {s.problem}"),
    ]
    return header, weight, conc, _float(pump.get("max_rate_ml_per_h")) or 0.0


def _target_text(prefix: str, unit: str, t_s: np.ndarray, target: np.ndarray) -> str:
    """The first target in force and each change ("BIS 50 -> 45 at 3.1 min"); "" when there is none."""
    ok = np.isfinite(target)
    if not ok.any():
        return ""
    t, v = t_s[ok], target[ok]
    text = f"{prefix}{v[0]:.3g}{unit}"
    changes = [f"{b:.3g} at {when / 60:.1f} min" for when, a, b in zip(t[1:], v[:-1], v[1:]) if a != b]
    if len(changes) > 6:  # a target that follows a law (a TCI's profile): its range, not each step
        return f"{prefix}{np.min(v):.3g}-{np.max(v):.3g}{unit}, {len(changes)} changes"
    return text + (" -> " + ", ".join(changes) if changes else "")


def read_case(rec: Recording) -> CaseRecord:
    """Everything the page shows, from one recording (ReportError when it holds no measurement at all)."""
    from mcps.app.audit import audit
    s = summarise(rec)
    series = _series(rec)
    if not (series.bis_t_s.size or series.pump_t_s.size or series.patient_t_s.size):
        raise ReportError(rec.path, "it holds no BIS, pump or patient message")
    clock = _clock(rec)
    events, alarms = _events_and_alarms(rec, clock)
    header, weight, conc, max_rate = _header(rec, s, series)
    res = audit(rec)
    bounds = tuple(sorted((d.msg.t_s, "started" if d.msg.kind == "case-start" else "ended", d.msg.source)
                    for d in rec.typed(CaseEvent) if d.msg.kind in ("case-start", "case-end")))
    remi = next((p.concentration_mg_per_ml for p in s.pumps if p.drug == REMIFENTANIL), 0.0)
    return CaseRecord(rec.path, s, header, weight, conc, max_rate, series, events, alarms, res.describe(), res.verified,
                      res.samples, res.states, res.first_divergence, s.metrics_basis, _presence(rec, s, clock), bounds,
                      remi)


def _presence(rec: Recording, s: Summary, clock: Any) -> list[tuple[float, str, str]]:
    """The summary's presence changes and gaps on the case timeline (a wall-clock summary counts seconds from
    the first message: mapped through the recording's clock)."""
    t0 = rec.messages[0].log_time if rec.messages and s.time_base != "case" else 0

    def case_s(t_s: float) -> float:
        return t_s if s.time_base == "case" else float(clock(t0 + round(t_s * 1e9)))
    out = [(case_s(p.t_s), p.event, re.sub(r"/alive$", "", p.key)) for p in s.presence]
    out += [(case_s(g.t_s), f"gap ({g.missing} missing)", f"{g.key}: {g.detail}") for g in s.gaps]
    return sorted(out, key=lambda r: r[0])


# ---------------------------------------------------------------------------------------------- plots


def _spans(t: np.ndarray, bad: np.ndarray, dt_s: float) -> list[tuple[float, float]]:
    """Contiguous runs of `bad` samples as (start, end) case seconds, each sample covering dt_s."""
    out: list[tuple[float, float]] = []
    idx = np.flatnonzero(bad)
    if idx.size == 0:
        return out
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate(([idx[0]], idx[breaks + 1]))
    ends = np.concatenate((idx[breaks], [idx[-1]]))
    return [(float(t[a]), float(t[b]) + dt_s) for a, b in zip(starts, ends)]


def _marker_labels(events: Sequence[Event], t_end_min: float, min_gap: float = 0.05) -> list[tuple[int, int, float, str]]:
    """(first number, last number, minute, colour) of each label over the event lines: events closer than
    `min_gap` of the axis to the previous one share a label, placed at the group's first event."""
    out: list[tuple[int, int, float, str]] = []
    span = max(t_end_min, 1e-3)
    for n, e in enumerate(events, start=1):
        t_min = e.t_s / 60
        colour = EVENT_COLOURS.get(e.category, "#000000")
        if out and (t_min - out[-1][2]) / span < min_gap:
            first, _, t0, c0 = out[-1]
            out[-1] = (first, n, t0, c0 if c0 == colour else "#000000")
        else:
            out.append((n, n, t_min, colour))
    return out


def _scale(k: float) -> tuple[Any, Any]:
    """A secondary axis's (forward, inverse) for a unit k times the primary's (mL/h -> mg/kg/h, mg -> mg/kg)."""
    def forward(x: Any) -> Any:
        return np.asarray(x) * k

    def inverse(y: Any) -> Any:
        return np.asarray(y) / k
    return forward, inverse


def _svg(fig: Any) -> str:
    buf = io.StringIO()
    fig.savefig(buf, format="svg", bbox_inches="tight")
    text = buf.getvalue()
    return text[text.index("<svg"):]  # inline: no XML declaration or doctype


def _plots(case: CaseRecord) -> str:
    import matplotlib
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch
    s = case.series
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": "mcps-report", "font.size": 9,
                                "axes.grid": True, "grid.alpha": 0.3}):
        two = s.two_drugs  # remifentanil's infusion, dose and Cp/Ce on axes of their own below propofol's
        drug = "propofol " if two else ""  # (then every propofol axis and line names its drug)
        fig = Figure(figsize=(11, 15.0 if two else 10.2))
        ratios = [3.2, 0.6, 0.3, 2.0, 1.1, 2.2] + ([2.0, 1.1, 2.0] if two else [])
        gs = fig.add_gridspec(len(ratios), 1, height_ratios=ratios, hspace=0.14)
        ax_bis = fig.add_subplot(gs[0])
        ax_stim = fig.add_subplot(gs[1], sharex=ax_bis)
        ax_mode = fig.add_subplot(gs[2], sharex=ax_bis)
        ax_inf = fig.add_subplot(gs[3], sharex=ax_bis)
        ax_dose = fig.add_subplot(gs[4], sharex=ax_bis)
        ax_conc = fig.add_subplot(gs[5], sharex=ax_bis)
        remi_axes = [fig.add_subplot(gs[i], sharex=ax_bis) for i in (6, 7, 8)] if two else []
        minutes = [t / 60 for t in (s.bis_t_s, s.target_t_s, s.pump_t_s, s.patient_t_s, s.ctrl_t_s)]
        bt, tt, pt, patt, ct = minutes
        dt_s = s.dt_s
        t_end = max((float(m[-1]) for m in minutes if m.size), default=1.0)

        # BIS: the target in force with its band, the measured BIS (a break wherever there is no valid reading),
        # invalid readings and missing ones as shaded spans
        handles: list[Any] = []
        if tt.size and np.isfinite(s.target_bis).any():
            lo, hi = target_band(s.target_bis)
            tt_end = np.append(tt, tt[-1] + dt_s / 60)  # the last target holds for its sample
            ax_bis.fill_between(tt_end, np.append(lo, lo[-1]), np.append(hi, hi[-1]), step="post", color="#2ca02c",
                                alpha=0.12, lw=0, label=f"target ± {TARGET_BAND_BIS:g}")
            ax_bis.step(tt_end, np.append(s.target_bis, s.target_bis[-1]), where="post", color="#2ca02c", lw=1.2,
                        ls="--", label="target BIS")
        ax_bis.plot(bt, s.bis, color="#1f1f1f", lw=1.0, label="BIS measured")
        for bad, label, colour, hatch in ((s.bis_received & ~s.bis_valid, "signal lost", "#d62728", "//"),
                                          (~s.bis_received, "no reading", "#7f7f7f", "xx")):
            for a, b in _spans(s.bis_t_s, bad, dt_s):
                ax_bis.axvspan(a / 60, b / 60, color=colour, alpha=0.2, lw=0, hatch=hatch)
                ax_bis.text((a + b) / 120, 96, label, color="#a01010" if label == "signal lost" else "#444444",
                            ha="center", va="top", fontsize=8, clip_on=True)
            if bad.any():
                handles.append(Patch(facecolor=colour, alpha=0.3, hatch=hatch, label={
                    "signal lost": "signal lost (BIS invalid)", "no reading": "no reading (monitor silent)"}[label]))
        ax_bis.set_ylim(0, 100)
        ax_bis.set_ylabel("BIS")
        h, lab = ax_bis.get_legend_handles_labels()
        ax_bis.legend(h + handles, lab + [str(x.get_label()) for x in handles], loc="upper left",
                      bbox_to_anchor=(LEGEND_X, 1.0), fontsize=8, frameon=False)

        # the simulated surgical stimulation: what explains BIS peaks (simulation truth, on its own axis)
        if patt.size and np.any(s.stimulation_bis != 0):
            ax_stim.fill_between(patt, 0, s.stimulation_bis, color="#8c564b", alpha=0.45, lw=0, step="post",
                                 label="stimulation (simulation)")
            ax_stim.set_ylim(0, max(float(np.max(s.stimulation_bis)), 1.0) * 1.15)
            ax_stim.legend(loc="center left", bbox_to_anchor=(LEGEND_X, 0.5), fontsize=7, frameon=False)
        else:
            ax_stim.set_yticks([])
            ax_stim.text(0.01, 0.5, "no stimulation", transform=ax_stim.transAxes, va="center", fontsize=7,
                         color="#777777")
        ax_stim.set_ylabel("+BIS", rotation=0, ha="right", va="center")
        ax_stim.grid(False)

        # mode lane: one bar per run of the same mode
        if ct.size:
            edges = np.append(ct, ct[-1] + dt_s / 60)
            seen: dict[str, Any] = {}
            start = 0
            for i in range(1, len(s.mode) + 1):
                if i < len(s.mode) and s.mode[i] == s.mode[start]:
                    continue
                mode = s.mode[start]
                colour = mode_hex(mode)
                ax_mode.broken_barh([(edges[start], edges[i] - edges[start])], (0, 1), facecolors=colour, lw=0)
                seen.setdefault(mode, Patch(facecolor=colour, label=mode))
                start = i
            ax_mode.legend(handles=list(seen.values()), loc="center left", bbox_to_anchor=(LEGEND_X, 0.5), fontsize=7,
                           frameon=False, ncol=min(len(seen), 3))
        ax_mode.set_ylim(0, 1)
        ax_mode.set_yticks([])
        ax_mode.set_ylabel("mode", rotation=0, ha="right", va="center")
        ax_mode.grid(False)

        # infusion: mL/h on the left, the same line in mg/kg/h on the right, the pump's limit; cumulative dose
        if pt.size:
            ax_inf.step(pt, s.rate_ml_per_h, where="post", color="#1f77b4", lw=1.1, label=f"{drug}infusion rate (pump)")
            peak = float(np.max(s.rate_ml_per_h, initial=0.0))
            if case.max_rate_ml_per_h and peak >= 0.5 * case.max_rate_ml_per_h:  # the limit, where it matters
                ax_inf.axhline(case.max_rate_ml_per_h, color="#7f7f7f", lw=0.8, ls="--",
                               label=f"pump limit {case.max_rate_ml_per_h:g} mL/h")
                peak = max(peak, case.max_rate_ml_per_h)
            ax_inf.set_ylim(0, max(peak, 1.0) * 1.08)
            if case.weight_kg and case.concentration_mg_per_ml:
                sec = ax_inf.secondary_yaxis("right", functions=_scale(case.concentration_mg_per_ml / case.weight_kg))
                sec.set_ylabel("mg/kg/h")
            ax_dose.plot(pt, s.infused_mg, color="#444444", lw=1.1, label="cumulative propofol")
            ax_dose.set_ylim(bottom=0)
            if case.weight_kg:
                sec = ax_dose.secondary_yaxis("right", functions=_scale(1.0 / case.weight_kg))
                sec.set_ylabel("mg/kg")
        ax_inf.set_ylabel(f"{drug}mL/h")
        ax_inf.legend(loc="upper left", bbox_to_anchor=(LEGEND_X, 1.0), fontsize=8, frameon=False)
        ax_dose.set_ylabel("mg")
        ax_dose.legend(loc="upper left", bbox_to_anchor=(LEGEND_X, 1.0), fontsize=8, frameon=False)

        # concentrations
        if patt.size:
            ax_conc.plot(patt, s.cp_ug_per_ml, color="#d62728", lw=1.0, label=f"{drug}Cp plasma (simulation)")
            # wide and pale underneath: where the controller's model Ce equals the patient's, both stay visible
            ax_conc.plot(patt, s.ce_ug_per_ml, color="#ff9f40", lw=4.5, alpha=0.75, solid_capstyle="butt",
                         label=f"{drug}Ce effect site (simulation)", zorder=1)
        if ct.size and np.isfinite(s.model_ce_ug_per_ml).any():
            ax_conc.plot(ct, s.model_ce_ug_per_ml, color="#6a3d9a", lw=1.2, ls="--", label="model Ce (controller)",
                         zorder=3)
        if ct.size and np.isfinite(s.target_ce_ug_per_ml).any():
            ax_conc.step(ct, s.target_ce_ug_per_ml, where="post", color="#2ca02c", lw=0.9, ls="-.",
                         label="target Ce (controller)")
        ax_conc.set_ylim(bottom=0)
        ax_conc.set_ylabel(f"{drug}µg/mL")
        ax_conc.legend(loc="upper left", bbox_to_anchor=(LEGEND_X, 1.0), fontsize=8, frameon=False)
        if two:
            _remifentanil_plots(case, remi_axes, patt, ct)
        (remi_axes[-1] if remi_axes else ax_conc).set_xlabel("case time (min)")

        # event markers, numbered as in the events table; labels of close events merge ("2-13")
        for e in case.events:
            colour = EVENT_COLOURS.get(e.category, "#000000")
            for ax in (ax_bis, ax_inf, ax_dose, ax_conc, *remi_axes):
                ax.axvline(e.t_s / 60, color=colour, lw=0.8, alpha=0.6)
        for first, last, t_min, colour in _marker_labels(case.events, t_end):
            ax_bis.annotate(str(first) if first == last else f"{first}-{last}", (t_min, 1.0),
                            xycoords=("data", "axes fraction"), xytext=(0, 2), textcoords="offset points",
                            ha="center", va="bottom", fontsize=7, color=colour, annotation_clip=False)
        ax_bis.set_xlim(0, max(t_end, 1e-3))
        for ax in (ax_bis, ax_stim, ax_mode, ax_inf, ax_dose, *([ax_conc, *remi_axes[:-1]] if two else [])):
            ax.tick_params(labelbottom=False)
        return _svg(fig)


REMI_COLOUR = "#9467bd"  # remifentanil's lines (violet), never propofol's blue


def _remifentanil_plots(case: CaseRecord, axes: list[Any], patt: np.ndarray, ct: np.ndarray) -> None:
    """Remifentanil's panels: the pump's rate in mL/h with ug/kg/min on the other axis (and the controller's
    request), the cumulative dose in ug (ug/kg), the two-drug patient's Cp and Ce in ng/mL."""
    s = case.series
    ax_inf, ax_dose, ax_conc = axes
    rt = s.remi_pump_t_s / 60
    conc, weight = case.remi_concentration_mg_per_ml, case.weight_kg
    if rt.size:
        ax_inf.step(rt, s.remi_rate_ml_per_h, where="post", color=REMI_COLOUR, lw=1.1, zorder=3,
                    label="remifentanil rate (pump)")
        peak = float(np.max(s.remi_rate_ml_per_h, initial=0.0))
        ax_dose.plot(rt, s.remi_infused_mg * UG_PER_MG, color=REMI_COLOUR, lw=1.1, label="cumulative remifentanil")
    else:
        peak = 0.0
        ax_inf.text(0.01, 0.5, "no remifentanil pump status recorded", transform=ax_inf.transAxes, va="center",
                    fontsize=8, color="#777777")
    if ct.size and conc and np.isfinite(s.remi_requested_mg_per_s).any():
        requested = s.remi_requested_mg_per_s / conc * 3600.0  # mg/s -> mL/h of the syringe
        ax_inf.step(ct, requested, where="post", color="#ffbb78", lw=2.2, zorder=1,  # wide and pale, underneath
                    label="requested (controller)")
        peak = max(peak, float(np.nanmax(requested)))
    ax_inf.set_ylim(0, max(peak, 1.0) * 1.08)
    if weight and conc:
        sec = ax_inf.secondary_yaxis("right", functions=_scale(conc * UG_PER_MG / 60.0 / weight))
        sec.set_ylabel("µg/kg/min")
        sec2 = ax_dose.secondary_yaxis("right", functions=_scale(1.0 / weight))
        sec2.set_ylabel("µg/kg")
    ax_inf.set_ylabel("remi mL/h")
    ax_dose.set_ylabel("µg")
    ax_dose.set_ylim(bottom=0)
    if patt.size:
        ax_conc.plot(patt, s.remi_cp_ng_per_ml, color="#d62728", lw=1.0, label="remifentanil Cp (simulation)")
        ax_conc.plot(patt, s.remi_ce_ng_per_ml, color=REMI_COLOUR, lw=4.5, alpha=0.6, solid_capstyle="butt",
                     label="remifentanil Ce (simulation)", zorder=1)
    ax_conc.set_ylim(bottom=0)
    ax_conc.set_ylabel("ng/mL")
    for ax in axes:
        ax.legend(loc="upper left", bbox_to_anchor=(LEGEND_X, 1.0), fontsize=8, frameon=False)


# ---------------------------------------------------------------------------------------------- page

CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;margin:24px;color:#1a1a1a;
max-width:1280px} h1{font-size:22px;margin:0 0 4px} h2{font-size:16px;margin:22px 0 6px;border-bottom:1px solid #ccc}
table{border-collapse:collapse;font-size:13px} td,th{padding:3px 10px;border-bottom:1px solid #eee;text-align:left;
vertical-align:top} th{background:#f4f4f4} td.num{text-align:right;font-variant-numeric:tabular-nums}
.header td:first-child{color:#555;white-space:nowrap} .ok{color:#176117;font-weight:600}
.bad{color:#b00000;font-weight:600} .warn{background:#fff4d6;padding:6px 10px;border:1px solid #e6c65c}
.dot{display:inline-block;width:10px;height:10px;border-radius:5px;margin-right:4px}
.high{color:#b00000;font-weight:600} .medium{color:#b35c00;font-weight:600} .low{color:#555}
.muted{color:#777} .plots svg{max-width:100%;height:auto}
"""


def _e(x: object) -> str:
    return html.escape(str(x))


def _min(t: float | None) -> str:
    return "—" if t is None else f"{t / 60:.2f} min ({t:.0f} s)"


def _table(head: Sequence[str], rows: Sequence[Sequence[str]], cls: str = "", raw: bool = False) -> str:
    """rows are escaped unless `raw` (cells already HTML)."""
    cell = (lambda x: x) if raw else _e
    return (f'<table class="{cls}"><tr>' + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>"
            + "".join("<tr>" + "".join(f"<td>{cell(c)}</td>" for c in r) + "</tr>" for r in rows) + "</table>")


def _metrics_rows(m: CaseMetrics, target0_bis: float | None) -> list[tuple[str, str]]:
    """(heading, value) of every metric, with the terminal tables' names (the induction metrics' built from the
    initial target), order and blank mark."""
    from mcps.app.report import columns, fmt
    return [(name, fmt(getattr(m, field), decimals)) for name, field, decimals in columns(target0_bis)]


def render(case: CaseRecord) -> str:
    """The whole page (a str of HTML: inline CSS and SVG, no external reference)."""
    s = case.summary
    patient = dict(case.header).get("patient", "?")
    title = f"Anaesthesia record: patient {patient}"
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{_e(title)}</title>"
             f"<style>{CSS}</style></head><body>",
             f"<h1 id='title'>{_e(title)}</h1><div class='muted'>{_e(case.path)}</div>"]
    if not s.complete:
        parts.append(f"<p class='warn'>Partial recording: {_e(s.problem)}. What came before it is shown.</p>")
    parts.append("<h2>Case</h2>" + _table(("", ""), case.header, "header"))
    parts.append("<h2>Trends</h2><p class='muted'>Shaded red spans: BIS signal lost (invalid readings are not "
                 "plotted); shaded grey spans: no reading came (the monitor was silent); the BIS line breaks at both. "
                 f"Green band: the target in force ± {TARGET_BAND_BIS:g}. Numbered lines: the events below. Cp and Ce "
                 "are the simulated patient's (simulation truth); model Ce and target Ce the controller's in charge."
                 + (" Remifentanil (violet) has panels of its own below propofol's: its pump's rate (mL/h and "
                    "µg/kg/min), its cumulative dose (µg) and the patient's remifentanil Cp and Ce (ng/mL)."
                    if case.series.two_drugs else "") + "</p>")
    parts.append(f"<div class='plots' id='plots'>{_plots(case)}</div>")

    ev_rows = [(str(n), f"{e.t_s / 60:.2f}", f"<span class='dot' style='background:{EVENT_COLOURS[e.category]}'>"
                f"</span>{_e(e.category)}", _e(e.source), _e(e.text)) for n, e in enumerate(case.events, start=1)]
    bounds = "; ".join(f"{what} at {t / 60:.2f} min ({source})" for t, what, source in case.bounds)
    parts.append(f"<h2>Events ({len(case.events)})</h2>"
                 + (f"<p id='case-bounds'>The case {_e(bounds)}. Mode and target changes are the mode lane and the "
                    "target line.</p>" if bounds else "")
                 + (_table(("#", "min", "kind", "source", "what"), ev_rows, "events", raw=True) if ev_rows
                    else "<p class='muted'>No alarm, operator command, fault injection or limit was recorded.</p>"))

    al_rows = [(f"<span class='{_e(a.priority)}'>{_e(a.priority)}</span>", _e(a.condition), _e(a.source),
                _e(_min(a.raised_s)), _e(_min(a.acknowledged_s) if a.acknowledged_s is not None else "not acknowledged"),
                _e(_min(a.cleared_s) if a.cleared_s is not None else "active at the end"), _e(a.text))
               for a in case.alarms]
    parts.append(f"<h2>Alarms ({len(case.alarms)})</h2>" + (
        _table(("priority", "condition", "source", "raised", "acknowledged", "cleared", "text"), al_rows, "alarms",
               raw=True) if al_rows else "<p class='muted'>No alarm was raised.</p>"))

    parts.append(f"<h2>Case metrics</h2><p>Basis: <b id='metrics-basis'>{_e(case.metrics_basis)}</b></p>")
    if s.metrics is not None:
        if s.target0_bis is not None:
            parts.append(f"<p class='muted'>Induction metrics relative to the initial target T0 = BIS "
                         f"{s.target0_bis:g} (Ionescu et al. 2008, defined there for T0 = 50).</p>")
        parts.append(_table(("metric", "value"), _metrics_rows(s.metrics, s.target0_bis), "metrics"))
    else:
        parts.append("<p class='muted'>Too few BIS samples for case metrics.</p>")

    verdict = "verified" if case.audit_verified else "NOT verified"
    parts.append(f"<h2>Audit</h2><p id='audit'><span class='{'ok' if case.audit_verified else 'bad'}'>{verdict}"
                 f"</span>: {case.audit_samples} of {case.audit_states} recorded controller states re-computed "
                 "bit for bit</p>")
    if case.audit_divergence:
        parts.append(f"<p class='bad'>First mismatch: {_e(case.audit_divergence)}</p>")

    if case.series.two_drugs or len(s.pumps) > 1:
        drug_rows = [(p.pump, p.drug, concentration_text(p.drug, p.concentration_mg_per_ml),
                      p.dose_text(case.weight_kg), f"{p.infused_ml:.1f} mL", str(p.statuses)) for p in s.pumps]
        totals = "; ".join(f"{drug} {dose_text(drug, mg, case.weight_kg)}" for drug, mg in s.doses_mg().items())
        parts.append(f"<h2>Drugs given</h2><p id='drug-totals'>{_e(totals)} (up to the end of case)</p>"
                     + _table(("pump", "drug", "syringe", "dose", "volume", "statuses"), drug_rows, "drugs"))

    dev_rows = []
    for name, d in sorted(s.devices.items()):
        drug = d.get("drug", "")
        if drug and case.series.two_drugs:  # each pump's syringe beside its drug
            drug += f" {concentration_text(drug, _float(d.get('concentration_mg_per_ml')) or 0.0)}"
        what = d.get("detail.algorithm") or drug or (f"patient {d['detail.patient']}"
                                                     if d.get("kind") == "patient" else d.get("detail.patient", ""))
        if d.get("kind") == "monitor" and d.get("detail.patient"):
            what = f"measures {d['detail.patient']}"
        dev_rows.append((d.get("kind", "?"), name, what, d.get("clock", ""), d.get("software_version", "")))
    parts.append("<h2>Devices</h2>" + _table(("kind", "device", "detail", "clock", "software"), dev_rows, "devices"))
    pres = [(f"{t / 60:.2f}", event, what) for t, event, what in case.presence]
    parts.append(f"<h2>Presence and gaps</h2><p>{len(s.gaps)} gaps; {s.invalid} messages refused by the recorder, "
                 f"{s.undecodable} undecodable in the file.</p>" + _table(("min", "event", "device"), pres, "presence"))
    parts.append(f"<p class='muted'>Made by mcps report from {_e(case.path.name)}.</p></body></html>")
    return "".join(parts)


def write_report(src: str | Path, out: str | Path | None = None) -> Path:
    """Read `src` (a recording), write its record as HTML to `out` (default: beside it, .html); the path."""
    src = Path(src)
    dst = Path(out) if out is not None else src.with_suffix(".html")
    page = render(read_case(load(src)))
    dst.write_text(page, encoding="utf-8")
    return dst
