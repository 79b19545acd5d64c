"""What is logged for each message type: one function per type turns decoded messages into columns.

The offline converter calls these once per recorded channel (every message of one key); the live view
calls the same functions once per key and drain (what arrived in the last 0.1 s). Both then send the
`Batch` with `send_columns`, so the two never drift apart and the converter keeps its column speed.
Nothing here does rerun I/O: a `Batch` is plain numpy columns, string columns and styles.

What a clinician reads, and where it comes from:

- plots: BIS (measured, with a gap where a sample is invalid or where readings are more than 1.5 sample
  periods apart: never a point at 0, never a line across a silent monitor), the target and its band (the
  target in force +- 5 of the controller in charge: `recorder.info.target_band`, as the HTML record), the
  simulation truth (drug effect + stimulation) and event markers; infusion in mL/h, mg/kg/h
  (weight from the patient's DeviceInfo) and the cumulative dose; Cp, Ce, model and target Ce; the
  controller's innovation and the stimulation on axes of their own;
- lanes (state timelines): the controller's mode, the BIS signal (valid / signal lost), the room's active
  alarm, and the room's devices (all present / which are absent);
- numerics (markdown at the time cursor): BIS, the mode and target, the infusion, Ce;
- a case header per room (patient and demographics, algorithm, target, disturbance, seed, pump limit);
- text logs: clinical events (alarms, CaseEvents, operator commands, fault injections, pump refusals,
  signal lost/restored, data gaps) apart from the recorder's housekeeping (start, joins and leaves).

Case time starts at 0: records without a case time of their own (recorder events, operator commands,
presence changes) get it from the receive time through a `CaseClock` (interpolated on the patient's
(receive time, t_s) pairs, extrapolated at wall-clock rate outside them: a single offset from the first
pair would be wrong for lockstep sessions, where case time runs hundreds of times faster than the wall
clock), and what happened before the case's first state is shown at 0.
"""
from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, Literal, TypeVar

import numpy as np

from mcps.core.messages import (
    CASE_ENDED_REASON,
    Alarm,
    BisMeasurement,
    CaseEvent,
    ControllerState,
    DeviceInfo,
    FaultInjection,
    Message,
    Modes,
    OperatorCommand,
    PatientState,
    PumpAnswer,
    PumpStatus,
    RecorderEvent,
    none_if_unset,
)
from mcps.core.metrics import CaseMetrics, metric_headings
from recorder.info import (
    MODE_COLOURS,
    PROPOFOL,
    REMIFENTANIL,
    TARGET_BAND_BIS,
    UG_PER_MG,
    UNKNOWN_MODE_COLOUR,
    concentration_text,
    target_band,
)
from recorder.view import layout
from recorder.view.layout import Device, device_label, entity_path

M = TypeVar("M", bound=Message)
RGB = tuple[int, int, int]
Marker = Literal["down", "up", "diamond", "square", "circle", "cross"]  # rerun MarkerShapes used here

ALARM_LEVEL = {"high": "ERROR", "medium": "WARN", "low": "INFO"}  # IEC 60601-1-8 priority -> text-log level
ALARM_RANK = {"high": 3, "medium": 2, "low": 1}
ALARM_COLOR: dict[str, RGB] = {"high": (214, 39, 40), "medium": (255, 165, 0), "low": (23, 190, 207)}
RECORDER_LEVEL = {"gap": "WARN", "invalid-message": "WARN", "clock-conflict": "WARN", "device-joined": "INFO",
                  "device-left": "INFO", "recorder-started": "INFO"}
DATA_QUALITY = frozenset({"gap", "invalid-message", "clock-conflict"})  # recorder events a clinician needs to see
# modes in which the loop is not closed on the BIS as intended: shown as warnings
MODE_WARN = frozenset({Modes.FALLBACK, Modes.HOLD_LAST_RATE, Modes.WAITING_FOR_DEVICES, Modes.PAUSED})
MODE_COLOR: dict[str, RGB] = MODE_COLOURS  # the HTML record's too (recorder.info)
GAP_PERIODS = 1.5  # readings further apart than this many sample periods: the BIS line breaks between them
PRESENCE_CHANGES = ("device-joined", "device-left")
SIGNAL_VALID, SIGNAL_LOST, SIGNAL_NONE = "valid", "signal lost", "no reading"
MARKED_CASE_EVENTS = frozenset({"target-change", "limit-reached", "limit-cleared"})  # others: the log, the lanes
BIS_COLOR: RGB = (31, 119, 180)
REMI_COLOR: RGB = (148, 103, 189)  # remifentanil's lines (violet): never propofol's blue


def mg_per_kg_per_h(rate_mg_per_s: np.ndarray, weight_kg: float) -> np.ndarray:
    """A drug rate in mg/s as the clinician's weight-normalised mg/kg/h."""
    return np.asarray(rate_mg_per_s, np.float64) * 3600.0 / weight_kg


def ug_per_kg_per_min(rate_mg_per_s: np.ndarray, weight_kg: float) -> np.ndarray:
    """A drug rate in mg/s as the weight-normalised ug/kg/min remifentanil is prescribed in."""
    return np.asarray(rate_mg_per_s, np.float64) * (UG_PER_MG * 60.0) / weight_kg


def clock_text(t_s: float) -> str:
    """Case time as a clinician reads it: m:ss, or h:mm:ss from an hour on."""
    s = max(0, int(round(t_s)))
    h, rest = divmod(s, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60}:{rest % 60:02d}"


@dataclass(frozen=True)
class Style:
    """How a plotted entity is drawn (logged once, statically): a named line, or markers when `marker`."""

    name: str
    color: RGB
    width: float = 1.5    # wider lines underneath: a thin line drawn over an equal one leaves both visible
    step: bool = False    # piecewise-constant signal: a staircase
    marker: Marker | None = None  # points of this shape, no line (event markers)


@dataclass(frozen=True)
class LaneStyle:
    """The states a lane (state timeline) shows: raw value, label, colour, in the order they first appeared."""

    values: tuple[str, ...] = ()
    labels: tuple[str, ...] = ()
    colors: tuple[RGB, ...] = ()

    def with_value(self, value: str, label: str, color: RGB) -> LaneStyle:
        if value in self.values:
            return self
        return LaneStyle((*self.values, value), (*self.labels, label), (*self.colors, color))


@dataclass(frozen=True)
class DocStyle:
    """A markdown text document (numerics, header)."""


AnyStyle = Style | LaneStyle | DocStyle


@dataclass(frozen=True)
class Series:
    """One numeric field of a message type, plotted as `<signal>/<device>`."""

    signal: str
    field: str
    label: str  # legend, with {dev}
    color: RGB
    step: bool = False
    width: float = 1.5


SERIES: dict[type[Message], tuple[Series, ...]] = {
    BisMeasurement: (
        Series(layout.BIS_MEASURED, "bis", "BIS measured ({dev})", BIS_COLOR, width=2.5),
    ),
    PatientState: (
        Series(layout.CP, "cp_ug_per_ml", "Cp plasma ({dev}, simulation)", (214, 39, 40), width=1.5),
        Series(layout.CE, "ce_ug_per_ml", "Ce effect site ({dev}, simulation)", (255, 160, 60), width=6.0),
        Series(layout.STIMULATION, "stimulation_bis", "stimulation, BIS points added ({dev}, simulation)",
               (227, 119, 194), width=2.0),
    ),
    ControllerState: (
        Series(layout.BIS_TARGET, "target_bis", "BIS target ({dev})", (44, 160, 44), step=True, width=2.0),
        Series(layout.TARGET_CE, "target_ce_ug_per_ml", "target Ce ({dev})", (44, 160, 44), step=True, width=1.5),
        Series(layout.MODEL_CE, "model_ce_ug_per_ml", "model Ce ({dev})", (120, 60, 200), width=1.5),
        Series(layout.INNOVATION, "innovation_ug_per_ml", "innovation ({dev})", (140, 86, 75), width=1.5),
    ),
    PumpStatus: (
        Series(layout.RATE_ML_PER_H, "rate_ml_per_h", "rate mL/h ({dev})", BIS_COLOR, step=True, width=2.0),
        Series(layout.INFUSED_MG, "infused_mg", "infused mg ({dev})", (23, 190, 207), width=2.0),
    ),
}

# event markers on the BIS plot (at layout.MARK_Y, above the BIS scale): entity, legend, colour, shape
MARKS: dict[str, tuple[str, RGB, Marker]] = {
    layout.MARK_ALARM: ("alarm raised", (214, 39, 40), "down"),
    layout.MARK_OPERATOR: ("operator command", (23, 190, 207), "diamond"),
    layout.MARK_FAULT: ("fault injected", (255, 127, 14), "square"),
    layout.MARK_LIMIT: ("target / limit event", (188, 189, 34), "up"),
}


class CaseClock:
    """Receive time (ns) -> case time (s) from the patient's (receive ns, t_s) pairs (see module doc);
    with no pairs, seconds since `fallback_origin_ns`. Never before the case's start (0 s)."""

    def __init__(self, log_ns: np.ndarray, t_s: np.ndarray, fallback_origin_ns: int) -> None:
        order = np.argsort(log_ns, kind="stable")
        self.origin = int(log_ns[order[0]]) if len(log_ns) else fallback_origin_ns
        self.x = (np.asarray(log_ns, np.int64)[order] - self.origin) / 1e9
        self.y = np.asarray(t_s, np.float64)[order]
        self.waiting = False

    @classmethod
    def before_case(cls) -> CaseClock:
        """A live view's clock until the case's first state arrives: everything is before the case (0 s)."""
        clock = cls(np.zeros(0, np.int64), np.zeros(0), 0)
        clock.waiting = True
        return clock

    def __call__(self, log_ns: Sequence[int] | np.ndarray) -> np.ndarray:
        q = (np.asarray(log_ns, np.int64) - self.origin) / 1e9
        if self.waiting:
            return np.zeros(len(q))
        if not len(self.x):
            return np.maximum(q, 0.0)
        out = np.interp(q, self.x, self.y)
        out = np.where(q < self.x[0], self.y[0] + (q - self.x[0]), out)
        return np.maximum(np.where(q > self.x[-1], self.y[-1] + (q - self.x[-1]), out), 0.0)


@dataclass(frozen=True)
class Channel(Generic[M]):
    """Messages of one type from one key, in order of receipt, and their receive times (ns)."""

    device: Device
    msgs: Sequence[M]
    wall_ns: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "wall_ns", np.asarray(self.wall_ns, np.int64))


@dataclass
class ScalarColumn:
    case_s: np.ndarray
    wall_ns: np.ndarray
    values: np.ndarray


@dataclass
class TextColumn:
    """Rows of strings: a text log's (with levels), a lane's states or a document's markdown (level '')."""

    case_s: list[float] = field(default_factory=list)
    wall_ns: list[int] = field(default_factory=list)
    text: list[str] = field(default_factory=list)
    level: list[str] = field(default_factory=list)

    def add(self, case_s: float, wall_ns: int, text: str, level: str = "") -> None:
        self.case_s.append(float(case_s))
        self.wall_ns.append(int(wall_ns))
        self.text.append(text)
        self.level.append(level)


@dataclass
class Batch:
    """Everything one conversion (or one live drain) sends: scalar columns, text logs, lane states,
    documents, static documents (the header), styles, and the span of case and receive times the plotted
    samples cover."""

    scalars: dict[str, ScalarColumn] = field(default_factory=dict)
    texts: defaultdict[str, TextColumn] = field(default_factory=lambda: defaultdict(TextColumn))
    states: defaultdict[str, TextColumn] = field(default_factory=lambda: defaultdict(TextColumn))
    docs: defaultdict[str, TextColumn] = field(default_factory=lambda: defaultdict(TextColumn))
    statics: dict[str, str] = field(default_factory=dict)
    styles: dict[str, AnyStyle] = field(default_factory=dict)
    case_span: tuple[float, float] = (math.inf, -math.inf)
    wall_span: tuple[int, int] | None = None

    def add_scalars(self, entity: str, case_s: np.ndarray, wall_ns: np.ndarray, values: np.ndarray) -> None:
        c = np.asarray(case_s, np.float64)
        w = np.asarray(wall_ns, np.int64)
        v = np.asarray(values, np.float64)
        if entity in self.scalars:  # one entity fed twice in one batch: concatenate
            old = self.scalars[entity]
            c, w, v = np.r_[old.case_s, c], np.r_[old.wall_ns, w], np.r_[old.values, v]
        self.scalars[entity] = ScalarColumn(c, w, v)

    def rows(self) -> dict[str, int]:
        """Temporal rows per entity."""
        out = {e: len(s.case_s) for e, s in self.scalars.items() if len(s.case_s)}
        for group in (self.texts, self.states, self.docs):
            out.update({e: len(t.text) for e, t in group.items() if t.text})
        return out

    def _cover(self, case_s: np.ndarray, wall_ns: np.ndarray) -> None:
        if len(case_s):
            self.case_span = (min(self.case_span[0], float(case_s.min())), max(self.case_span[1], float(case_s.max())))
            lo, hi = int(wall_ns.min()), int(wall_ns.max())
            self.wall_span = (lo, hi) if self.wall_span is None else (min(self.wall_span[0], lo),
                                                                       max(self.wall_span[1], hi))


@dataclass
class Context:
    """What the column functions need beyond the messages, and what they carry from one call to the
    next (the live view calls them once per drain)."""

    several_rooms: bool
    clock: CaseClock
    case_meta: dict[str, str] = field(default_factory=dict)         # the recording's `case` metadata (mcps up)
    infos: dict[Device, DeviceInfo] = field(default_factory=dict)   # latest DeviceInfo per device
    setup: dict[Device, DeviceInfo] = field(default_factory=dict)   # the first: the case as it was set up
    modes: dict[Device, str] = field(default_factory=dict)          # last mode seen per controller
    signal: dict[Device, tuple[bool, float]] = field(default_factory=dict)   # monitor -> (valid, since case s)
    alarms: dict[str, dict[tuple[str, str], tuple[str, str]]] = field(default_factory=dict)  # room -> active
    alarm_lane: dict[str, str] = field(default_factory=dict)        # room -> the alarm lane's state
    present: dict[str, dict[Device, bool]] = field(default_factory=dict)  # room -> device -> alive
    lanes: dict[str, LaneStyle] = field(default_factory=dict)       # lane entity -> the states it has shown
    headers: dict[str, str] = field(default_factory=dict)           # room -> header markdown last built
    last_bis: dict[Device, tuple[float, int]] = field(default_factory=dict)  # monitor -> last reading (case s, ns)
    banded: set[Device] = field(default_factory=set)                # controllers whose target band is drawn
    remifentanil_rooms: set[str] = field(default_factory=set)       # rooms with a remifentanil pump (two drugs)
    drugs: dict[Device, str] = field(default_factory=dict)          # pump -> its drug (its statuses', DeviceInfo's)

    def label(self, device: Device) -> str:
        return device_label(device, self.several_rooms)

    def pump_drug(self, device: Device, drug: str) -> None:
        """Remember a pump's drug; a remifentanil pump makes its room a two-drug one."""
        if drug:
            self.drugs[device] = drug
            if drug == REMIFENTANIL:
                self.remifentanil_rooms.add(device.room)

    def device_text(self, device: Device) -> str:
        """A device as the device strip names it: its label, with its drug for a pump in a two-drug room
        ("pump2 remifentanil")."""
        drug = self.drugs.get(device, "")
        return f"{self.label(device)} {drug}" if drug and device.room in self.remifentanil_rooms else self.label(device)

    def numerics_label(self, device: Device) -> str:
        """What a numeric adds to say whose it is: nothing in a view of one room, ` (<room>.<id>)` otherwise."""
        return f" ({self.label(device)})" if self.several_rooms else ""

    def weight_kg(self, room: str) -> float | None:
        """The room's patient's weight: its DeviceInfo's, else the one the controller announces (None: unknown)."""
        for kind, read in (("patient", lambda i: i.detail.get("weight_kg")),
                           ("controller", lambda i: json.loads(i.detail.get("patient", "{}") or "{}").get("weight_kg"))):
            for d in sorted((d for d in self.infos if d.room == room and d.kind == kind), key=lambda d: d.id):
                try:
                    w = float(read(self.infos[d]))
                except (TypeError, ValueError, AttributeError):
                    continue
                if w > 0.0:
                    return w
        return None

    def lane(self, b: Batch, entity: str, value: str, label: str, color: RGB) -> None:
        """Make `value` one of the states lane `entity` shows (its style grows as new states appear)."""
        old = self.lanes.get(entity, LaneStyle())
        new = old.with_value(value, label, color)
        if new is not old or entity not in b.styles:
            self.lanes[entity] = new
            b.styles[entity] = new


def _values(msgs: Sequence[Message], name: str) -> np.ndarray:
    return np.fromiter((math.nan if (v := none_if_unset(getattr(m, name))) is None else v for m in msgs),
                       np.float64, len(msgs))


def _series(b: Batch, ch: Channel[Any], ctx: Context) -> np.ndarray:
    """The numeric fields of `SERIES` as scalar columns on the messages' own case time; returns it."""
    msgs, n = ch.msgs, len(ch.msgs)
    case = np.fromiter((m.t_s for m in msgs), np.float64, n)
    b._cover(case, ch.wall_ns)
    dev = ctx.label(ch.device)
    for s in SERIES[type(msgs[0])]:
        vals = _values(msgs, s.field)
        if np.isnan(vals).all():
            continue  # e.g. a PID controller has no model Ce
        _scalars(b, ctx, s.signal, ch, case, vals, Style(s.label.format(dev=dev), s.color, s.width, s.step))
    return case


def _scalars(b: Batch, ctx: Context, signal: str, ch: Channel[Any], case: np.ndarray, values: np.ndarray,
             style: Style) -> None:
    ent = entity_path(signal, ch.device, ctx.several_rooms)
    b.add_scalars(ent, case, ch.wall_ns, values)
    b.styles[ent] = style


def _mark(b: Batch, entity: str, case_s: float, wall_ns: int) -> None:
    """An event marker above the BIS scale at the event's case time."""
    b.add_scalars(entity, np.array([case_s]), np.array([wall_ns]), np.array([layout.MARK_Y]))
    name, color, shape = MARKS[entity]
    b.styles[entity] = Style(name, color, 7.0, marker=shape)


def _doc(b: Batch, signal: str, device: Device, ctx: Context, case: np.ndarray, wall: np.ndarray,
         texts: Sequence[str]) -> None:
    ent = entity_path(signal, device, ctx.several_rooms)
    col = b.docs[ent]
    for c, w, t in zip(case, wall, texts):
        col.add(c, w, t)
    b.styles[ent] = DocStyle()


def patient_columns(b: Batch, ch: Channel[PatientState], ctx: Context) -> None:
    """Cp, Ce and the stimulation (simulation truth); the BIS the model says without noise: the drug effect
    plus the stimulation, clamped to 0-100 as a monitor would (the drug effect alone is no BIS anyone sees);
    the Ce numeric."""
    case = _series(b, ch, ctx)
    dev = ctx.label(ch.device)
    truth = np.clip(_values(ch.msgs, "bis_true") + _values(ch.msgs, "stimulation_bis"), 0.0, 100.0)
    _scalars(b, ctx, layout.BIS_TRUTH, ch, case, truth,
             Style(f"BIS simulation truth: drug effect + stimulation ({dev})", (190, 190, 190), 1.0))
    who = ctx.numerics_label(ch.device)
    remi_cp, remi_ce = _values(ch.msgs, "cp_remifentanil_ng_per_ml"), _values(ch.msgs, "ce_remifentanil_ng_per_ml")
    two_drugs = ch.device.room in ctx.remifentanil_rooms or bool(np.any(remi_cp > 0.0) or np.any(remi_ce > 0.0))
    if two_drugs:  # (a propofol-only patient's remifentanil is 0 throughout: no remifentanil panel for it)
        ctx.remifentanil_rooms.add(ch.device.room)
        _scalars(b, ctx, layout.REMI_CP, ch, case, remi_cp,
                 Style(f"remifentanil Cp plasma ng/mL ({dev}, simulation)", (214, 39, 40), 1.5))
        _scalars(b, ctx, layout.REMI_CE, ch, case, remi_ce,
                 Style(f"remifentanil Ce effect site ng/mL ({dev}, simulation)", REMI_COLOR, 6.0))
    _doc(b, layout.NUM_CE, ch.device, ctx, case, ch.wall_ns, [
        f"## Ce {m.ce_ug_per_ml:.2f} ug/mL\n\n" + (
            f"remi Ce {m.ce_remifentanil_ng_per_ml:.1f} ng/mL · Cp {m.cp_ug_per_ml:.2f}"  # (stimulation: its plot)
            if two_drugs else f"Cp {m.cp_ug_per_ml:.2f} · stimulation {m.stimulation_bis:+.0f}") + who
        for m in ch.msgs])


def bis_columns(b: Batch, ch: Channel[BisMeasurement], ctx: Context) -> None:
    """The measured BIS, with a gap (NaN) where a sample is invalid (electrode-off, artefact): no point is
    drawn there, at 0 or anywhere; the span is a "signal lost" state on the monitor's lane, and its start
    and end are clinical events. Where no reading came at all (`_break_gaps`) the line breaks too, the lane
    says "no reading", the numeric says so and the log has its start and end. The BIS numeric."""
    case = _series(b, ch, ctx)
    ent = entity_path(layout.BIS_MEASURED, ch.device, ctx.several_rooms)
    valid = np.fromiter((m.valid for m in ch.msgs), bool, len(ch.msgs))
    measured = b.scalars[ent]
    measured.values[len(measured.values) - len(valid):][~valid] = math.nan
    gaps = _break_gaps(measured, len(valid), ctx, ch)
    lane = entity_path(layout.LANE_SIGNAL, ch.device, ctx.several_rooms)
    dev = ctx.label(ch.device)
    log = b.texts[layout.SIGNAL_EVENTS]
    who = ctx.numerics_label(ch.device)
    for i, (m, c, w) in enumerate(zip(ch.msgs, case, ch.wall_ns)):
        if i in gaps:  # nothing came from gap_s on: a state of its own, then this reading's state again
            gap_s, gap_ns = gaps[i]
            ctx.lane(b, lane, SIGNAL_NONE, "NO READING", (110, 110, 110))
            b.states[lane].add(gap_s, gap_ns, SIGNAL_NONE)
            log.add(gap_s, gap_ns, f"{clock_text(gap_s)}  {dev}: no BIS reading (nothing received from the monitor)",
                    "WARN")
            b.docs[entity_path(layout.NUM_BIS, ch.device, ctx.several_rooms)].add(
                gap_s, gap_ns, f"## BIS ---\n\n**NO READING** (nothing received){who}")
            ctx.signal[ch.device] = (not m.valid, gap_s)
        last = ctx.signal.get(ch.device)
        if last is not None and last[0] == m.valid:
            continue
        ctx.signal[ch.device] = (m.valid, float(c))
        state = SIGNAL_VALID if m.valid else SIGNAL_LOST
        ctx.lane(b, lane, state, "BIS valid" if m.valid else "SIGNAL LOST",
                 BIS_COLOR if m.valid else (214, 39, 40))
        b.states[lane].add(c, w, state)
        if not m.valid:
            log.add(c, w, f"{clock_text(c)}  {dev}: BIS signal lost (signal quality {m.signal_quality_pct:.0f} %)", "WARN")
        elif last is not None:
            log.add(c, w, f"{clock_text(c)}  {dev}: BIS signal restored after {clock_text(c - last[1])}", "INFO")
    _doc(b, layout.NUM_BIS, ch.device, ctx, case, ch.wall_ns, [
        f"## BIS {m.bis:.0f}\n\nsignal quality {m.signal_quality_pct:.0f} %{who}" if m.valid else
        f"## BIS ---\n\n**SIGNAL LOST** (quality {m.signal_quality_pct:.0f} %){who}" for m in ch.msgs])


def _break_gaps(col: ScalarColumn, n: int, ctx: Context, ch: Channel[BisMeasurement]) -> dict[int, tuple[float, int]]:
    """Break the measured-BIS line wherever readings are more than GAP_PERIODS sample periods apart (the
    monitor sent nothing: it was gone, or the network dropped it): a NaN row one period after the reading
    before the gap (case time) and 1 ns before the reading after it (receive time), so neither timeline draws
    a line across it. The period is the monitor's DeviceInfo dt_s, else the median spacing; the live view's
    previous drain counts (its last reading). Returns {index of the reading after a gap: (case s, ns) of the
    break}."""
    info = ctx.infos.get(ch.device)
    case, wall, vals = col.case_s[-n:], col.wall_ns[-n:], col.values[-n:]
    prev = ctx.last_bis.get(ch.device)
    ctx.last_bis[ch.device] = (float(case[-1]), int(wall[-1]))
    if prev is not None:
        case, wall = np.r_[prev[0], case], np.r_[prev[1], wall]
    steps = np.diff(case)
    dt = info.dt_s if info is not None and info.dt_s > 0 else (float(np.median(steps)) if steps.size else 0.0)
    if not dt > 0:
        return {}
    gaps = np.flatnonzero(steps > GAP_PERIODS * dt)  # a gap between case[i] and case[i + 1]
    if not gaps.size:
        return {}
    at = gaps + 1 - (1 if prev is not None else 0)  # index in this batch's rows of the reading after each gap
    head = len(col.case_s) - n
    starts, walls = case[gaps] + dt, wall[gaps + 1] - 1
    col.case_s = np.r_[col.case_s[:head], np.insert(col.case_s[head:], at, starts)]
    col.wall_ns = np.r_[col.wall_ns[:head], np.insert(col.wall_ns[head:], at, walls)]
    col.values = np.r_[col.values[:head], np.insert(vals, at, math.nan)]
    return {int(i): (float(c), int(w)) for i, c, w in zip(at, starts, walls)}


def _band(b: Batch, ch: Channel[ControllerState], ctx: Context, case: np.ndarray) -> None:
    """The BIS band around the target in force (`recorder.info.target_band`), on the states of a controller in
    charge (NaN while it stands by, or names no BIS target): the band the induction metrics score."""
    target = np.array([math.nan if m.mode == Modes.STANDBY or (t := none_if_unset(m.target_bis)) is None else t
                       for m in ch.msgs], np.float64)
    if np.isnan(target).all() and ch.device not in ctx.banded:
        return  # no target yet (TCI, a standby so far): no band
    ctx.banded.add(ch.device)
    dev = ctx.label(ch.device)
    lower, upper = target_band(target)
    for signal, values, name in ((layout.BAND_LOWER, lower, "lower"), (layout.BAND_UPPER, upper, "upper")):
        _scalars(b, ctx, signal, ch, case, values,
                 Style(f"target band {name}, target ± {TARGET_BAND_BIS:g} ({dev})", (120, 120, 120), 1.0, step=True))


def controller_columns(b: Batch, ch: Channel[ControllerState], ctx: Context) -> None:
    """Target BIS (of the controller in charge: a standby's own target is no target in force, a gap), target/model
    Ce, innovation, the requested rate in mg/kg/h (when the patient's weight is known); the mode as a lane; the
    mode-and-target numeric (the states in charge: a standby adds none)."""
    case = _series(b, ch, ctx)
    standby = np.fromiter((m.mode == Modes.STANDBY for m in ch.msgs), bool, len(ch.msgs))
    target_ent = entity_path(layout.BIS_TARGET, ch.device, ctx.several_rooms)
    if standby.any() and target_ent in b.scalars:
        b.scalars[target_ent].values[len(b.scalars[target_ent].values) - len(standby):][standby] = math.nan
    _band(b, ch, ctx, case)
    dev = ctx.label(ch.device)
    weight = ctx.weight_kg(ch.device.room)
    if weight is not None:
        _scalars(b, ctx, layout.REQUESTED_MG_KG_H, ch, case, mg_per_kg_per_h(_values(ch.msgs, "requested_rate_mg_per_s"), weight),
                 Style(f"requested mg/kg/h ({dev})", (255, 127, 14), 1.5, step=True))
        remi = _values(ch.msgs, "requested_remifentanil_rate_mg_per_s")
        if not np.isnan(remi).all():  # a two-drug controller's second output
            ctx.remifentanil_rooms.add(ch.device.room)
            _scalars(b, ctx, layout.REMI_REQUESTED_UG_KG_MIN, ch, case, ug_per_kg_per_min(remi, weight),
                     Style(f"requested remifentanil ug/kg/min ({dev})", (255, 127, 14), 1.5, step=True))
    lane = entity_path(layout.LANE_MODE, ch.device, ctx.several_rooms)
    for m, c, w in zip(ch.msgs, case, ch.wall_ns):
        if ctx.modes.get(ch.device) != m.mode:
            ctx.modes[ch.device] = m.mode
            ctx.lane(b, lane, m.mode, m.mode, MODE_COLOR.get(m.mode, UNKNOWN_MODE_COLOUR))
            b.states[lane].add(c, w, m.mode)

    def text(m: ControllerState) -> str:
        target = none_if_unset(m.target_bis)
        tce = none_if_unset(m.target_ce_ug_per_ml)
        goal = f"target BIS {target:g}" if target is not None else (f"target Ce {tce:.2f} ug/mL" if tce is not None else "")
        return f"## {m.mode}\n\n{goal} · {m.algorithm}{who}"
    who = ctx.numerics_label(ch.device)
    if not standby.all():
        _doc(b, layout.NUM_CONTROLLER, ch.device, ctx, case[~standby], ch.wall_ns[~standby],
             [text(m) for m, sb in zip(ch.msgs, standby) if not sb])


def pump_status_columns(b: Batch, ch: Channel[PumpStatus], ctx: Context) -> None:
    """Pump rate (mL/h), the delivered drug rate in mg/kg/h (when the patient's weight is known), the
    cumulative dose (mg); the infusion numeric. A remifentanil pump's go to the remifentanil panels instead:
    mL/h, ug/kg/min, the cumulative dose in ug and its own numeric."""
    ctx.pump_drug(ch.device, ch.msgs[-1].drug)
    if ch.msgs[-1].drug == REMIFENTANIL:
        _remifentanil_pump(b, ch, ctx)
        return
    case = _series(b, ch, ctx)
    dev = ctx.label(ch.device)
    rates = _delivered(b, ctx, ch, case, layout.DELIVERED_MG_KG_H, mg_per_kg_per_h,
                       Style(f"delivered mg/kg/h ({dev})", BIS_COLOR, 3.0, step=True), "{:.1f} mg/kg/h", "{:.2f} mg/s")
    who = ctx.numerics_label(ch.device)
    two = ch.device.room in ctx.remifentanil_rooms  # (then the drug heads the numeric, the dose is shorter)
    drug = f"{ch.msgs[-1].drug} " if two else ""
    _doc(b, layout.NUM_INFUSION, ch.device, ctx, case, ch.wall_ns, [
        f"## {drug}{m.rate_ml_per_h:.0f} mL/h\n\n{r} · {m.infused_mg:.0f} mg" + ("" if two else " in all")
        + ("" if m.state == "infusing" else f" · **{m.state}**") + who for m, r in zip(ch.msgs, rates)])


def _delivered(b: Batch, ctx: Context, ch: Channel[PumpStatus], case: np.ndarray, signal: str,
               per_kg: Callable[[np.ndarray, float], np.ndarray], style: Style, per_kg_text: str, raw_text: str,
               raw_scale: float = 1.0) -> list[str]:
    """A pump's delivery per kg of the patient's weight (`per_kg(mg/s, kg)`) plotted on `signal` when the
    weight is known; the numeric's rate text of each status (per kg, else the raw rate times `raw_scale`)."""
    delivered = _values(ch.msgs, "delivered_mg_per_s")
    weight = ctx.weight_kg(ch.device.room)
    if weight is None:
        return [raw_text.format(r * raw_scale) for r in delivered]
    values = per_kg(delivered, weight)
    _scalars(b, ctx, signal, ch, case, values, style)
    return [per_kg_text.format(r) for r in values]


def _remifentanil_pump(b: Batch, ch: Channel[PumpStatus], ctx: Context) -> None:
    """A remifentanil pump: its rate in mL/h (one decimal: 0.2 ug/kg/min of 50 ug/mL is ~17 mL/h for 70 kg),
    its delivery in ug/kg/min (when the weight is known, else ug/s), its cumulative dose in ug; its numeric."""
    msgs = ch.msgs
    case = np.fromiter((m.t_s for m in msgs), np.float64, len(msgs))
    b._cover(case, ch.wall_ns)
    dev = ctx.label(ch.device)
    _scalars(b, ctx, layout.REMI_RATE_ML_PER_H, ch, case, _values(msgs, "rate_ml_per_h"),
             Style(f"remifentanil rate mL/h ({dev})", REMI_COLOR, 2.0, step=True))
    _scalars(b, ctx, layout.REMI_INFUSED_UG, ch, case, _values(msgs, "infused_mg") * UG_PER_MG,
             Style(f"remifentanil infused ug ({dev})", REMI_COLOR, 2.0))
    rates = _delivered(b, ctx, ch, case, layout.REMI_DELIVERED_UG_KG_MIN, ug_per_kg_per_min,
                       Style(f"delivered remifentanil ug/kg/min ({dev})", REMI_COLOR, 3.0, step=True),
                       "{:.3f} ug/kg/min", "{:.2f} ug/s", UG_PER_MG)
    who = ctx.numerics_label(ch.device)
    _doc(b, layout.NUM_REMIFENTANIL, ch.device, ctx, case, ch.wall_ns, [
        f"## remi {m.rate_ml_per_h:.1f} mL/h\n\n{r} · {m.infused_mg * UG_PER_MG:.0f} ug"
        + ("" if m.state == "infusing" else f" · **{m.state}**") + who for m, r in zip(msgs, rates)])


def _alarm_lane(b: Batch, ctx: Context, room: str, case_s: float, wall_ns: int) -> None:
    """The room's alarm lane: its highest-priority active alarm (condition and source), or a gap when none."""
    active = ctx.alarms.get(room, {})
    state = ""
    if active:
        (src, _), (priority, condition) = max(active.items(), key=lambda kv: (ALARM_RANK[kv[1][0]], kv[0]))
        state = f"{priority}: {condition} ({src})"
        if len(active) > 1:
            state += f" +{len(active) - 1}"
        ctx.lane(b, layout.room_lane(layout.LANE_ALARMS, room), state,  # (the colour says the priority)
                 condition + (f" +{len(active) - 1}" if len(active) > 1 else ""), ALARM_COLOR[priority])
    if ctx.alarm_lane.get(room, "") != state:
        ctx.alarm_lane[room] = state
        ent = layout.room_lane(layout.LANE_ALARMS, room)
        b.states[ent].add(case_s, wall_ns, state)
        b.styles.setdefault(ent, ctx.lanes.get(ent, LaneStyle()))


def _alarm_label(ctx: Context, device: Device, m: Alarm) -> str:
    """An alarm as the alarm lane names it: its condition; in a two-drug room also which drug it is about (a
    pump's: "occlusion (pump2 remifentanil)"; a controller's about one drug: "pump-absent remifentanil")."""
    if device.room not in ctx.remifentanil_rooms:
        return m.condition
    if device.kind == "pump":
        return f"{m.condition} ({ctx.device_text(device)})"
    drug = next((d for d in (REMIFENTANIL, PROPOFOL) if d in m.alarm_id and d not in m.condition), "")
    return f"{m.condition} {drug}".rstrip()


def alarm_columns(b: Batch, ch: Channel[Alarm], ctx: Context) -> None:
    """Alarms raised (at their priority's level, with a marker), acknowledged and cleared; the room's
    alarm lane."""
    t = b.texts[layout.ALARMS]
    room = ch.device.room
    for m, w in zip(ch.msgs, ch.wall_ns):
        text = f"[{m.priority}] {ctx.label(ch.device)} {m.condition}: {m.text}"
        active = ctx.alarms.setdefault(room, {})
        key = (ctx.label(ch.device), m.alarm_id)
        if m.active:
            if key not in active:
                _mark(b, layout.MARK_ALARM, m.t_s, w)
            active[key] = (m.priority, _alarm_label(ctx, ch.device, m))
            t.add(m.t_s, w, f"{clock_text(m.t_s)}  " + ("acknowledged " if m.acknowledged else "") + text,
                  "INFO" if m.acknowledged else ALARM_LEVEL[m.priority])
        else:
            active.pop(key, None)
            t.add(m.t_s, w, f"{clock_text(m.t_s)}  cleared {text}", "INFO")
        _alarm_lane(b, ctx, room, m.t_s, w)


def pump_answer_columns(b: Batch, ch: Channel[PumpAnswer], ctx: Context) -> None:
    """The commands a pump refused, with its reason (accepted ones show as the rate)."""
    t = b.texts[layout.PUMP_EVENTS]
    dev = ctx.label(ch.device)
    for m, w in zip(ch.msgs, ch.wall_ns):
        if not m.accepted:
            t.add(m.t_s, w, f"{clock_text(m.t_s)}  {dev} refused command {m.command_seq} of {m.command_source}: {m.reason}",
                  "INFO" if m.reason == CASE_ENDED_REASON else "WARN")


def operator_columns(b: Batch, ch: Channel[OperatorCommand], ctx: Context) -> None:
    """What the anaesthetist did, on the case time of its arrival, with a marker."""
    t = b.texts[layout.OPERATOR_EVENTS]
    for m, c, w in zip(ch.msgs, ctx.clock(ch.wall_ns), ch.wall_ns):
        arg = m.algorithm or m.alarm_id or (f"{m.value:g}" if m.action in ("set-target-bis", "set-target-ce", "bolus")
                                            else "")
        t.add(c, w, f"{clock_text(c)}  {m.source} sent {m.action} {arg}".rstrip(), "INFO")
        _mark(b, layout.MARK_OPERATOR, float(c), int(w))


def fault_columns(b: Batch, ch: Channel[FaultInjection], ctx: Context) -> None:
    """A simulated fault sent to a device (a test, never clinical): a marker and a line in the log (the
    device's own CaseEvent says it took effect; its consequence shows on the lanes: signal lost, alarms)."""
    t = b.texts[layout.OPERATOR_EVENTS]
    dev = ctx.label(ch.device)
    for m, c, w in zip(ch.msgs, ctx.clock(ch.wall_ns), ch.wall_ns):
        t.add(c, w, f"{clock_text(c)}  fault injection sent to {dev}: {m.fault} {'on' if m.active else 'off'}",
              "WARN" if m.active else "INFO")
        if m.active:
            _mark(b, layout.MARK_FAULT, float(c), int(w))


def case_event_columns(b: Batch, ch: Channel[CaseEvent], ctx: Context) -> None:
    """The clinical events a device reports (case start and end, mode and target changes, accepted operator
    commands, faults taking effect, limits reached and cleared); targets and limits also get a marker."""
    t = b.texts[layout.CASE_EVENTS]
    dev = ctx.label(ch.device)
    for m, w in zip(ch.msgs, ch.wall_ns):
        warn = ((m.kind == "fault-injection" and m.value != 0.0) or m.kind == "limit-reached"  # (value 0: cleared)
                or (m.kind == "mode-change" and m.detail in MODE_WARN))
        t.add(m.t_s, w, f"{clock_text(m.t_s)}  {dev}: {m.text}", "WARN" if warn else "INFO")
        if m.kind in MARKED_CASE_EVENTS:
            _mark(b, layout.MARK_LIMIT, m.t_s, w)


def recorder_event_columns(b: Batch, ch: Channel[RecorderEvent], ctx: Context) -> None:
    """Data gaps, invalid messages and clock conflicts (a clinician must see that data is missing) apart from
    the recorder's housekeeping (its start). Presence changes are left to `presence_columns` (the converter
    hands them over; the live view sees the liveliness tokens themselves)."""
    for m, c, w in zip(ch.msgs, ctx.clock(ch.wall_ns), ch.wall_ns):
        if m.kind not in PRESENCE_CHANGES:
            ent = layout.DATA_EVENTS if m.kind in DATA_QUALITY else layout.RECORDER_EVENTS
            b.texts[ent].add(c, w, f"{clock_text(c)}  {m.kind} {m.key}" + (f": {m.detail}" if m.detail else ""),
                             RECORDER_LEVEL[m.kind])


def device_info_columns(b: Batch, ch: Channel[DeviceInfo], ctx: Context) -> None:
    """A device's information (its DeviceInfo: announced, or re-published on a change): kept for the weight
    (mg/kg/h) and the case header; nothing is plotted."""
    for m in ch.msgs:
        ctx.infos[ch.device] = m
        if m.kind == "pump":
            ctx.pump_drug(ch.device, m.drug)
        first = ctx.setup.get(ch.device)
        if first is None or ("parameters" in m.detail and "parameters" not in first.detail):
            ctx.setup[ch.device] = m  # a controller's parameters come with its first configuration


COLUMNS: dict[type[Message], Callable[[Batch, Channel[Any], Context], None]] = {
    DeviceInfo: device_info_columns,  # first: the weight is known before the rates are converted
    PumpStatus: pump_status_columns,  # then the pumps: a remifentanil pump makes the room a two-drug one
    PatientState: patient_columns, BisMeasurement: bis_columns, ControllerState: controller_columns,
    Alarm: alarm_columns, PumpAnswer: pump_answer_columns,
    OperatorCommand: operator_columns, FaultInjection: fault_columns, CaseEvent: case_event_columns,
    RecorderEvent: recorder_event_columns,
}


def add_channel(b: Batch, msg_type: type[Message], ch: Channel[Any], ctx: Context) -> None:
    """Add one channel's columns (nothing for a type that is not shown, or no messages)."""
    fn = COLUMNS.get(msg_type)
    if fn is not None and len(ch.msgs):
        fn(b, ch, ctx)


@dataclass(frozen=True)
class PresenceChange:
    """A device's liveliness token appeared (alive) or disappeared, as `key` announced it."""

    key: str
    device: Device
    alive: bool
    wall_ns: int


def presence_columns(b: Batch, changes: Sequence[PresenceChange], ctx: Context) -> None:
    """The room's device strip, one lane per room: every device present, which are absent, or all gone; a
    housekeeping line per change. `changes` in the order they happened."""
    for ch in changes:
        if ch.device.kind == "recorder":
            continue
        c = float(ctx.clock([ch.wall_ns])[0])
        b.texts[layout.RECORDER_EVENTS].add(c, ch.wall_ns, f"{clock_text(c)}  "
                                            f"{PRESENCE_CHANGES[0] if ch.alive else PRESENCE_CHANGES[1]} {ch.key}", "INFO")
        room = ctx.present.setdefault(ch.device.room, {})
        room[ch.device] = ch.alive
        absent = sorted(ctx.device_text(d) for d, alive in room.items() if not alive)
        if not absent:
            state, color = f"{len(room)} device{'s' if len(room) > 1 else ''} present", (44, 160, 44)
        elif len(absent) == len(room):
            state, color = "no device present", (110, 110, 110)
        else:
            state, color = "absent: " + ", ".join(absent), (214, 39, 40)
        ent = layout.room_lane(layout.LANE_DEVICES, ch.device.room)
        ctx.lane(b, ent, state, state, color)
        b.states[ent].add(c, ch.wall_ns, state)


def metrics_document(metrics: CaseMetrics | None, basis: str, target0_bis: float | None) -> str:
    """The case metrics panel (markdown): every metric with the terminal tables' and the record's headings
    (`mcps.core.metrics.metric_headings`, the induction ones from the initial target), and the BIS they are
    computed on; or why there are none."""
    if metrics is None:
        return f"**Case metrics**: too few BIS readings for case metrics ({basis})."
    cells = [(name, "—" if math.isnan(v := getattr(metrics, f)) else f"{v:.{p}f}")
             for name, f, p in metric_headings(target0_bis)]
    half = (len(cells) + 1) // 2  # two metric/value pairs a row: induction on the left, the rest on the right
    rows = "\n".join(f"| {a[0]} | {a[1]} | {b[0]} | {b[1]} |"
                      for a, b in zip(cells[:half], [*cells[half:], ("", "")]))
    t0 = f", induction relative to the initial target T0 = BIS {target0_bis:g}" if target0_bis is not None else ""
    return f"**Case metrics** on the **{basis}**{t0}\n\n| metric | value | metric | value |\n|---|---:|---|---:|\n{rows}"


METRICS_LIVE = ("**Case metrics** are computed from the recording when the case is over: `mcps view FILE` or "
                "`mcps report FILE` (on the measured BIS).")


def _fmt(value: str | None, unit: str = "") -> str:
    if value in (None, ""):
        return "—"
    try:
        x = float(value)
    except ValueError:
        return str(value)
    return f"{x:g}{unit}"


def header_columns(b: Batch, ctx: Context) -> None:
    """The case header of every room with devices (static markdown): patient and demographics, algorithm,
    target, disturbance, noise seed, drug and pump limit, clock; from the devices' information and the
    recording's `case` metadata. Re-sent only when it changed."""
    rooms = sorted({d.room for d in ctx.setup if d.kind != "recorder"})
    for room in rooms:
        md = case_header(ctx, room)
        if ctx.headers.get(room) != md:
            ctx.headers[room] = md
            b.statics[layout.room_lane(layout.HEADER, room)] = md


def case_header(ctx: Context, room: str) -> str:
    """One room's case header as markdown: the case as it was set up (each device's first information; a
    later change, such as a new target, is on the plots and in the events)."""
    def first(kind: str) -> DeviceInfo | None:
        ds = sorted((d for d in ctx.setup if d.room == room and d.kind == kind), key=lambda d: d.id)
        return ctx.setup[ds[0]] if ds else None
    meta = ctx.case_meta if ctx.case_meta.get("room", room) == room else {}
    patient, ctl, pump, monitor = first("patient"), first("controller"), first("pump"), first("monitor")
    p = patient.detail if patient else {}
    params: dict[str, Any] = {}
    if ctl is not None:
        try:
            params = json.loads(ctl.detail.get("parameters", "{}") or "{}")
        except ValueError:
            params = {}
    pid = p.get("patient") or meta.get("patient")
    who = (f"**Patient {pid or '—'}** {p.get('sex', '—')}, {_fmt(p.get('age_yr'), ' yr')}, "
           f"{_fmt(p.get('height_cm'), ' cm')}, {_fmt(p.get('weight_kg'), ' kg')}")
    algorithm = (ctl.detail.get("algorithm") if ctl else None) or meta.get("algorithm")
    target = params.get("target_bis")
    goal = f"target BIS {target:g}" if isinstance(target, (int, float)) else (
        f"target Ce {params['target_ce_ug_per_ml']:g} ug/mL" if isinstance(params.get("target_ce_ug_per_ml"), (int, float))
        else "target —")
    seed = meta.get("noise_seed")
    noise = ("—" if "noise_seed" not in meta else  # (a live view knows no case metadata)
             f"seed {seed}" if seed not in (None, "", "None") else "off")
    disturbance = meta.get("disturbance") or p.get("disturbance") or (monitor.detail.get("disturbance") if monitor else None)
    stim = f"disturbance **{disturbance or '—'}**, noise {noise}"
    pumps = sorted((d for d in ctx.setup if d.room == room and d.kind == "pump"), key=lambda d: d.id)
    if room in ctx.remifentanil_rooms:  # each pump with its drug (a two-drug case), on one line
        drugs = [ctx.drugs.get(d) or ctx.setup[d].drug for d in pumps]
        drug = ", ".join(f"{name or 'drug —'} {concentration_text(name, ctx.setup[d].concentration_mg_per_ml)} "
                         f"({ctx.label(d)})" for d, name in zip(pumps, drugs)) or "pump —"
        drug += ", max " + "/".join(f"{ctx.setup[d].max_rate_ml_per_h:g}" for d in pumps) + " mL/h" if pumps else ""
    else:
        drug = (f"{pump.drug or 'drug —'} {pump.concentration_mg_per_ml:g} mg/mL, pump max {pump.max_rate_ml_per_h:g} mL/h"
                if pump else "pump —")
    clock = meta.get("clock") or next((i.clock for i in (patient, pump, ctl) if i is not None), "—")
    clock_txt = "lockstep (sim clock)" if clock == "sim" else f"{clock} clock"
    dur = meta.get("duration_min")
    tail = f"{clock_txt}" + (f", {_fmt(dur)} min" if dur else "") + f", room {room}"
    return " · ".join((who, f"**{algorithm or '—'}**, {goal}", stim, drug, tail, "BIS truth, Cp, Ce: simulation"))
