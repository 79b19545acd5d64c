"""What is logged for each message type: one function per type turns decoded messages into columns.

The offline converter calls these once per recorded channel (every message of one key); the live view
calls the same functions once per key and drain (what arrived in the last 0.1 s). Both then send the
`Batch` with `send_columns`, so the two never drift apart and the converter keeps its column speed.
Nothing here does rerun I/O: a `Batch` is plain numpy columns, text columns and `Style`s.

Records without a case time of their own (recorder events, operator commands, presence changes) get
it from the receive time through a `CaseClock`: interpolated on the patient's (receive time, t_s)
pairs and extrapolated at wall-clock rate outside them. A single offset from the first pair would be
wrong for lockstep sessions, where case time runs hundreds of times faster than the wall clock: the
devices leaving at the end of a 20-minute case would land at "3 s".
"""
from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np

from mcps.core.messages import (
    Alarm,
    BisMeasurement,
    ControllerState,
    Message,
    Modes,
    OperatorCommand,
    PatientState,
    PumpAnswer,
    PumpStatus,
    RecorderEvent,
    none_if_unset,
)
from recorder.view import layout
from recorder.view.layout import Device, device_label, entity_path

M = TypeVar("M", bound=Message)
RGB = tuple[int, int, int]

ALARM_LEVEL = {"high": "ERROR", "medium": "WARN", "low": "INFO"}  # IEC 60601-1-8 priority -> text-log level
RECORDER_LEVEL = {"gap": "WARN", "invalid-message": "WARN", "device-joined": "INFO", "device-left": "INFO",
                  "recorder-started": "INFO"}
# modes in which the loop is not closed on the BIS as intended: shown as warnings
MODE_WARN = frozenset({Modes.FALLBACK, Modes.HOLD_LAST_RATE, Modes.WAITING_FOR_DEVICES, Modes.PAUSED})
PRESENCE_CHANGES = ("device-joined", "device-left")
_PALETTE: tuple[RGB, ...] = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189),
                             (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))


@dataclass(frozen=True)
class Style:
    """How an entity is drawn (logged once, statically): a named line, or markers when `points`."""

    name: str
    color: RGB
    width: float = 1.5    # wider lines underneath: a thin line drawn over an equal one leaves both visible
    step: bool = False    # piecewise-constant signal: a staircase
    points: bool = False  # crosses, no line (invalid BIS samples)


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
        Series(layout.BIS_MEASURED, "bis", "BIS measured ({dev})", (31, 119, 180), width=3.0),
    ),
    PatientState: (
        Series(layout.BIS_TRUE, "bis_true", "BIS true ({dev}, simulation)", (210, 210, 210), width=1.0),
        Series(layout.CP, "cp_ug_per_ml", "Cp plasma ({dev})", (214, 39, 40)),
        Series(layout.CE, "ce_ug_per_ml", "Ce effect site ({dev})", (255, 127, 14), width=3.0),
    ),
    ControllerState: (
        Series(layout.BIS_TARGET, "target_bis", "BIS target ({dev})", (44, 160, 44), step=True),
        Series(layout.REQUESTED_MG_PER_S, "requested_rate_mg_per_s", "requested ({dev})", (255, 127, 14), step=True),
        Series(layout.TARGET_CE, "target_ce_ug_per_ml", "target Ce ({dev})", (44, 160, 44), step=True),
        Series(layout.MODEL_CE, "model_ce_ug_per_ml", "model Ce ({dev})", (148, 103, 189)),
        Series(layout.INNOVATION, "innovation_ug_per_ml", "innovation ({dev})", (140, 86, 75)),
    ),
    PumpStatus: (
        Series(layout.RATE_ML_PER_H, "rate_ml_per_h", "rate ({dev})", (31, 119, 180), step=True),
        Series(layout.DELIVERED_MG_PER_S, "delivered_mg_per_s", "delivered ({dev})", (31, 119, 180), step=True, width=3.0),
        Series(layout.INFUSED_MG, "infused_mg", "infused ({dev})", (23, 190, 207)),
    ),
}


class CaseClock:
    """Receive time (ns) -> case time (s) from the patient's (receive ns, t_s) pairs (see module doc);
    with no pairs, seconds since `fallback_origin_ns`."""

    def __init__(self, log_ns: np.ndarray, t_s: np.ndarray, fallback_origin_ns: int) -> None:
        order = np.argsort(log_ns, kind="stable")
        self.origin = int(log_ns[order[0]]) if len(log_ns) else fallback_origin_ns
        self.x = (np.asarray(log_ns, np.int64)[order] - self.origin) / 1e9
        self.y = np.asarray(t_s, np.float64)[order]

    def __call__(self, log_ns: Sequence[int] | np.ndarray) -> np.ndarray:
        q = (np.asarray(log_ns, np.int64) - self.origin) / 1e9
        if not len(self.x):
            return q
        out = np.interp(q, self.x, self.y)
        out = np.where(q < self.x[0], self.y[0] + (q - self.x[0]), out)
        return np.where(q > self.x[-1], self.y[-1] + (q - self.x[-1]), out)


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
    case_s: list[float] = field(default_factory=list)
    wall_ns: list[int] = field(default_factory=list)
    text: list[str] = field(default_factory=list)
    level: list[str] = field(default_factory=list)

    def add(self, case_s: float, wall_ns: int, text: str, level: str) -> None:
        self.case_s.append(float(case_s))
        self.wall_ns.append(int(wall_ns))
        self.text.append(text)
        self.level.append(level)


@dataclass
class Batch:
    """Everything one conversion (or one live drain) sends: scalar columns, text columns, styles, and
    the span of case and receive times the plotted samples cover (for the BIS band)."""

    scalars: dict[str, ScalarColumn] = field(default_factory=dict)
    texts: defaultdict[str, TextColumn] = field(default_factory=lambda: defaultdict(TextColumn))
    styles: dict[str, Style] = field(default_factory=dict)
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
        out.update({e: len(t.text) for e, t in self.texts.items() if t.text})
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
    modes: dict[Device, str] = field(default_factory=dict)         # last mode seen per controller
    presence_lanes: dict[str, int] = field(default_factory=dict)   # presence entity -> palette index

    def label(self, device: Device) -> str:
        return device_label(device, self.several_rooms)


def _series(b: Batch, ch: Channel[Any], ctx: Context) -> np.ndarray:
    """The numeric fields of `SERIES` as scalar columns on the messages' own case time; returns it."""
    msgs, n = ch.msgs, len(ch.msgs)
    case = np.fromiter((m.t_s for m in msgs), np.float64, n)
    b._cover(case, ch.wall_ns)
    dev = ctx.label(ch.device)
    for s in SERIES[type(msgs[0])]:
        vals = np.fromiter((math.nan if (v := none_if_unset(getattr(m, s.field))) is None else v for m in msgs), np.float64, n)
        if np.isnan(vals).all():
            continue  # e.g. a PID controller has no model Ce
        ent = entity_path(s.signal, ch.device, ctx.several_rooms)
        b.add_scalars(ent, case, ch.wall_ns, vals)
        b.styles[ent] = Style(s.label.format(dev=dev), s.color, s.width, s.step)
    return case


def patient_columns(b: Batch, ch: Channel[PatientState], ctx: Context) -> None:
    """True BIS, Cp and Ce (simulation truth)."""
    _series(b, ch, ctx)


def bis_columns(b: Batch, ch: Channel[BisMeasurement], ctx: Context) -> None:
    """The measured BIS, with a gap (NaN) where a sample is invalid (electrode-off, artefact): those are
    red crosses at the value the monitor reported, never part of the line."""
    case = _series(b, ch, ctx)
    bad = np.fromiter((not m.valid for m in ch.msgs), bool, len(ch.msgs))
    if bad.any():
        measured = b.scalars[entity_path(layout.BIS_MEASURED, ch.device, ctx.several_rooms)]
        measured.values[len(measured.values) - len(bad):][bad] = math.nan
        ent = entity_path(layout.BIS_INVALID, ch.device, ctx.several_rooms)
        bis = np.fromiter((m.bis for m in ch.msgs), np.float64, len(ch.msgs))
        b.add_scalars(ent, case[bad], ch.wall_ns[bad], bis[bad])
        b.styles[ent] = Style(f"BIS invalid ({ctx.label(ch.device)})", (214, 39, 40), 4.0, points=True)


def controller_columns(b: Batch, ch: Channel[ControllerState], ctx: Context) -> None:
    """Target BIS, requested rate, target/model Ce and innovation; a text line at every mode change."""
    case = _series(b, ch, ctx)
    dev = ctx.label(ch.device)
    t = b.texts[layout.CONTROLLER_EVENTS]
    for m, c, w in zip(ch.msgs, case, ch.wall_ns):
        if ctx.modes.get(ch.device) != m.mode:
            ctx.modes[ch.device] = m.mode
            t.add(c, w, f"{dev} mode: {m.mode} ({m.algorithm})", "WARN" if m.mode in MODE_WARN else "INFO")


def pump_status_columns(b: Batch, ch: Channel[PumpStatus], ctx: Context) -> None:
    """Pump rate (mL/h), delivered drug rate (mg/s) and the cumulative dose (mg)."""
    _series(b, ch, ctx)


def alarm_columns(b: Batch, ch: Channel[Alarm], ctx: Context) -> None:
    """Alarms raised (at their priority's level) and cleared (INFO)."""
    t = b.texts[layout.ALARMS]
    for m, w in zip(ch.msgs, ch.wall_ns):
        text = f"[{m.priority}] {m.source} {m.condition}: {m.text}"
        if m.active:
            t.add(m.t_s, w, text, ALARM_LEVEL[m.priority])
        else:
            t.add(m.t_s, w, ("acknowledged " if m.acknowledged else "cleared ") + text, "INFO")


def pump_answer_columns(b: Batch, ch: Channel[PumpAnswer], ctx: Context) -> None:
    """The commands a pump refused, with its reason (accepted ones show as the rate)."""
    t = b.texts[layout.PUMP_EVENTS]
    dev = ctx.label(ch.device)
    for m, w in zip(ch.msgs, ch.wall_ns):
        if not m.accepted:
            t.add(m.t_s, w, f"{dev} refused command {m.command_seq} of {m.command_source}: {m.reason}", "WARN")


def operator_columns(b: Batch, ch: Channel[OperatorCommand], ctx: Context) -> None:
    """What the anaesthetist did, on the case time of its arrival."""
    t = b.texts[layout.OPERATOR_EVENTS]
    for m, c, w in zip(ch.msgs, ctx.clock(ch.wall_ns), ch.wall_ns):
        arg = m.algorithm or m.alarm_id or (f"{m.value:g}" if m.action in ("set-target-bis", "set-target-ce", "bolus")
                                            else "")
        t.add(c, w, f"operator {m.source}: {m.action} {arg}".rstrip(), "INFO")


def recorder_event_columns(b: Batch, ch: Channel[RecorderEvent], ctx: Context) -> None:
    """Gaps, invalid messages, the recorder's start. Presence changes are left to `presence_columns`
    (the converter hands them over; the live view sees the liveliness tokens themselves)."""
    t = b.texts[layout.RECORDER_EVENTS]
    for m, c, w in zip(ch.msgs, ctx.clock(ch.wall_ns), ch.wall_ns):
        if m.kind not in PRESENCE_CHANGES:
            t.add(c, w, f"{m.kind} {m.key}" + (f": {m.detail}" if m.detail else ""), RECORDER_LEVEL[m.kind])


COLUMNS: dict[type[Message], Callable[[Batch, Channel[Any], Context], None]] = {
    PatientState: patient_columns, BisMeasurement: bis_columns, ControllerState: controller_columns,
    PumpStatus: pump_status_columns, Alarm: alarm_columns, PumpAnswer: pump_answer_columns,
    OperatorCommand: operator_columns, RecorderEvent: recorder_event_columns,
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


def presence_columns(b: Batch, changes: Sequence[PresenceChange], ctx: Context, close_ns: int | None = None) -> None:
    """A 0/1 staircase per device and a text line per change. `close_ns`: end of the recording; a last
    row there carries each device's last state, so the staircase reaches the end for a device that
    never left."""
    per: dict[str, list[PresenceChange]] = defaultdict(list)
    for ch in changes:
        per[entity_path(layout.PRESENCE, ch.device, ctx.several_rooms)].append(ch)
        b.texts[layout.RECORDER_EVENTS].add(float(ctx.clock([ch.wall_ns])[0]), ch.wall_ns,
                                       f"{PRESENCE_CHANGES[0] if ch.alive else PRESENCE_CHANGES[1]} {ch.key}", "INFO")
    for ent in sorted(per):
        rows = per[ent]
        wall = [c.wall_ns for c in rows]
        vals = [1.0 if c.alive else 0.0 for c in rows]
        if close_ns is not None:
            wall.append(max(close_ns, wall[-1]))
            vals.append(vals[-1])
        wall_a = np.asarray(wall, np.int64)
        b.add_scalars(ent, ctx.clock(wall_a), wall_a, np.asarray(vals))
        lane = ctx.presence_lanes.setdefault(ent, len(ctx.presence_lanes))
        d = rows[0].device
        # the first device's line widest, each next one narrower on top: every device stays visible
        b.styles[ent] = Style(f"{d.kind} {ctx.label(d)}", _PALETTE[lane % len(_PALETTE)],
                              max(1.0, 10.0 - 2.0 * lane), step=True)


def band_columns(b: Batch) -> None:
    """The 40-60 BIS band over the case time the batch's samples cover (two rows per line)."""
    lo, hi = b.case_span
    if b.wall_span is None or not hi > lo:
        return
    for ent, level, name in ((layout.BAND_LOWER, layout.BIS_BAND[0], "lower"), (layout.BAND_UPPER, layout.BIS_BAND[1], "upper")):
        b.add_scalars(ent, np.array([lo, hi]), np.array(b.wall_span), np.array([level, level]))
        b.styles[ent] = Style(f"band {name} {level:g}", (110, 110, 110), 1.0)
