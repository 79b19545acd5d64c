"""Rerun views of a case: a recorded session converted to `.rrd`, or a room streamed live.

Every `rerun` call of the project lives in this module (the API moves between versions; it is
pinned to rerun-sdk 0.41). Nothing here runs inside a device: the converter reads an MCAP file and
`LiveView` is its own Zenoh subscriber process.

Layout (one entity per device id, so several monitors or pumps show as several lines):

    bis/measured/<monitor>, bis/invalid/<monitor>, bis/true/<patient>, bis/target/<controller>,
    bis/band/lower|upper                          BIS, with the 40-60 general-anaesthesia band
    infusion/rate_ml_per_h/<pump>                 pump rate, mL/h (step line)
    infusion/mg_per_s/delivered/<pump>,
    infusion/mg_per_s/requested/<controller>      drug rate, mg/s: what was delivered vs. asked for
    dose/infused_mg/<pump>                        cumulative dose, mg
    concentration/cp|ce/<patient>,
    concentration/target_ce|model_ce|innovation/<controller>   ug/mL
    presence/<device>                             1 while the device's liveliness token exists, else 0
    events/alarms|recorder|pumps|controller|operator           TextLog with levels

Two timelines: `case_time` (a duration, the messages' `t_s`) and `wall_time` (a timestamp, the
recorder's receive time `log_time`). Records without `t_s` (recorder events, operator commands) get
their case time from the patient's (log_time, t_s) pairs by interpolation, extrapolated at wall-clock
rate before the first and after the last state. A single offset from the first pair would be wrong
for lockstep sessions, where case time runs hundreds of times faster than the wall clock: the
devices leaving at the end of a 20-minute case would land at "3 s".
"""
from __future__ import annotations

import logging
import math
import queue
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import zenoh

from mcps.core import keys
from mcps.core.messages import MESSAGE_TYPES, MessageError, decode
from mcps.core.net import ZenohOptions, install_stop_handlers, open_session
from recorder.reading import Recording, load

log = logging.getLogger("mcps.view")

APP_ID = "anesthesia-mcps"
CASE = "case_time"
WALL = "wall_time"
BIS_BAND = (40.0, 60.0)
VIEWER_PORT = 9876
_TYPES = {t.__name__: t for t in MESSAGE_TYPES}


class ViewError(RuntimeError):
    """A conversion or live view that cannot be carried out."""


# -- what is plotted: one table drives both the converter and the live view ----------------------
@dataclass(frozen=True)
class Series:
    entity: str          # template with {dev}
    field: str           # message field (float, or None -> NaN)
    label: str           # legend, template with {dev}
    color: tuple[int, int, int]
    step: bool = False   # piecewise-constant signal: draw as a staircase
    width: float = 1.5   # wider lines underneath: a thin line drawn over an equal one leaves both visible


SERIES: dict[str, tuple[Series, ...]] = {
    "BisMeasurement": (
        Series("bis/measured/{dev}", "bis", "BIS measured ({dev})", (31, 119, 180), width=3.0),
    ),
    "PatientState": (
        Series("bis/true/{dev}", "bis_true", "BIS true ({dev}, simulation)", (210, 210, 210), width=1.0),
        Series("concentration/cp/{dev}", "cp_ug_per_ml", "Cp plasma ({dev})", (214, 39, 40)),
        Series("concentration/ce/{dev}", "ce_ug_per_ml", "Ce effect site ({dev})", (255, 127, 14), width=3.0),
    ),
    "ControllerState": (
        Series("bis/target/{dev}", "target_bis", "BIS target ({dev})", (44, 160, 44), step=True),
        Series("infusion/mg_per_s/requested/{dev}", "requested_rate_mg_per_s", "requested ({dev})", (255, 127, 14),
               step=True),
        Series("concentration/target_ce/{dev}", "target_ce_ug_per_ml", "target Ce ({dev})", (44, 160, 44), step=True),
        Series("concentration/model_ce/{dev}", "model_ce_ug_per_ml", "model Ce ({dev})", (148, 103, 189)),
        Series("concentration/innovation/{dev}", "innovation_ug_per_ml", "innovation ({dev})", (140, 86, 75)),
    ),
    "PumpStatus": (
        Series("infusion/rate_ml_per_h/{dev}", "rate_ml_per_h", "rate ({dev})", (31, 119, 180), step=True),
        Series("infusion/mg_per_s/delivered/{dev}", "delivered_mg_per_s", "delivered ({dev})", (31, 119, 180),
               step=True, width=3.0),
        Series("dose/infused_mg/{dev}", "infused_mg", "infused ({dev})", (23, 190, 207)),
    ),
}
_EXTRA_FIELDS: dict[str, list[tuple[str, type, object]]] = {
    "BisMeasurement": [("valid", bool, True)],
    "ControllerState": [("mode", str, "")],
}
INVALID_BIS = "bis/invalid/{dev}"
BAND = ("bis/band/lower", "bis/band/upper")
EVENTS = "events"
LEVEL = {"high": "ERROR", "medium": "WARN", "low": "INFO"}
RECORDER_LEVEL = {"gap": "WARN", "invalid-message": "WARN", "device-joined": "INFO", "device-left": "INFO",
                  "recorder-started": "INFO"}


def _light(type_name: str) -> type[msgspec.Struct]:
    """A struct with only the plotted fields: decoding skips the rest (msgspec ignores unknown fields)."""
    fields: list = [("t_s", float, 0.0)]
    fields += [(s.field, float | None, None) for s in SERIES[type_name]]
    fields += _EXTRA_FIELDS.get(type_name, [])
    return msgspec.defstruct(f"_{type_name}Columns", fields, kw_only=True)


_LIGHT = {name: msgspec.json.Decoder(list[_light(name)]) for name in SERIES}


class _Alarm(msgspec.Struct):
    t_s: float
    priority: str
    condition: str
    text: str = ""
    active: bool = True
    source: str = ""


class _Event(msgspec.Struct):
    kind: str
    key: str
    detail: str = ""


class _Answer(msgspec.Struct):
    t_s: float
    accepted: bool
    applied_rate_ml_per_h: float = 0.0
    reason: str = ""
    command_seq: int = 0


class _Operator(msgspec.Struct):
    action: str
    value: float = 0.0
    algorithm: str = ""
    alarm_id: str = ""
    source: str = ""


_TEXT_ITEMS: dict[str, type[msgspec.Struct]] = {"Alarm": _Alarm, "RecorderEvent": _Event, "PumpAnswer": _Answer,
                                                 "OperatorCommand": _Operator}
_TEXT_DECODERS = {name: msgspec.json.Decoder(list[t]) for name, t in _TEXT_ITEMS.items()}


def _operator_text(source: str, action: str, value: float, algorithm: str, alarm_id: str) -> str:
    arg = algorithm or alarm_id or (f"{value:g}" if action in ("set-target-bis", "set-target-ce", "bolus") else "")
    return f"operator {source}: {action} {arg}".rstrip()


# -- columns ------------------------------------------------------------------------------------
@dataclass
class _Text:
    case_s: list[float] = field(default_factory=list)
    wall_ns: list[int] = field(default_factory=list)
    text: list[str] = field(default_factory=list)
    level: list[str] = field(default_factory=list)

    def add(self, case_s: float, wall_ns: int, text: str, level: str) -> None:
        self.case_s.append(case_s)
        self.wall_ns.append(wall_ns)
        self.text.append(text)
        self.level.append(level)


@dataclass
class _Batch:
    """Everything one conversion (or one live drain) sends: scalar columns, text columns, styles."""

    scalars: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)
    texts: dict[str, _Text] = field(default_factory=lambda: defaultdict(_Text))
    styles: dict[str, object] = field(default_factory=dict)

    def add_scalars(self, entity: str, case_s: np.ndarray, wall_ns: np.ndarray, values: np.ndarray) -> None:
        if entity in self.scalars:  # same entity from two channels (e.g. two rooms): concatenate
            c, w, v = self.scalars[entity]
            case_s, wall_ns, values = np.r_[c, case_s], np.r_[w, wall_ns], np.r_[v, values]
        self.scalars[entity] = (np.asarray(case_s, np.float64), np.asarray(wall_ns, np.int64),
                                np.asarray(values, np.float64))

    def rows(self) -> dict[str, int]:
        out = {e: len(v[0]) for e, v in self.scalars.items()}
        out.update({e: len(t.text) for e, t in self.texts.items() if t.text})
        return out


def _line(s: Series, dev: str) -> object:
    return rr.SeriesLines(colors=[s.color], names=[s.label.format(dev=dev)], widths=[s.width],
                          interpolation_mode="StepAfter" if s.step else "Linear")


def _device_color(i: int) -> tuple[int, int, int]:
    palette = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189), (140, 86, 75),
               (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))
    return palette[i % len(palette)]


def _send(rec: rr.RecordingStream, batch: _Batch, sent_styles: set[str]) -> None:
    for entity, style in batch.styles.items():
        if entity not in sent_styles:
            rec.log(entity, style, static=True)
            sent_styles.add(entity)
    for entity, (case_s, wall_ns, values) in batch.scalars.items():
        if len(case_s):
            rec.send_columns(entity, indexes=_indexes(case_s, wall_ns), columns=rr.Scalars.columns(scalars=values))
    for entity, t in batch.texts.items():
        if t.text:
            rec.send_columns(entity, indexes=_indexes(np.asarray(t.case_s, np.float64), np.asarray(t.wall_ns, np.int64)),
                             columns=rr.TextLog.columns(text=t.text, level=t.level))


def _indexes(case_s: np.ndarray, wall_ns: np.ndarray) -> list[rr.TimeColumn]:
    return [rr.TimeColumn(CASE, duration=case_s), rr.TimeColumn(WALL, timestamp=wall_ns.astype("datetime64[ns]"))]


_WHOLE_CASE = rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())


def _plot(origin: str, name: str, y_range: tuple[float, float] | None = None, legend: str | None = None
          ) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        origin=origin, name=name,
        axis_x=rrb.TimeAxis(view_range=_WHOLE_CASE),  # zoom or pan one plot: all follow
        axis_y=rrb.ScalarAxis(range=y_range, zoom_lock=True) if y_range else None,
        plot_legend=rrb.PlotLegend(corner=legend) if legend else None)


def blueprint() -> rrb.Blueprint:
    """The anaesthesia timeline: BIS on top, drug delivery, concentrations, then events and presence,
    all on one linked case-time axis."""
    return rrb.Blueprint(
        rrb.Vertical(
            _plot("/bis", "BIS (band 40-60)", (0.0, 100.0), legend="RightTop"),
            rrb.Horizontal(
                _plot("/infusion/rate_ml_per_h", "Infusion rate (mL/h)", legend="RightTop"),
                _plot("/infusion/mg_per_s", "Drug rate (mg/s): delivered vs requested", legend="RightTop"),
                _plot("/dose", "Cumulative dose (mg)", legend="RightBottom"),
            ),
            _plot("/concentration", "Concentrations (ug/mL): Cp, Ce, controller", legend="RightTop"),
            rrb.Horizontal(
                rrb.TextLogView(origin="/events", name="Alarms and events"),
                _plot("/presence", "Device presence (1 = alive)", (-0.1, 1.1), legend="RightBottom"),
                column_shares=[3, 2],
            ),
            row_shares=[3, 2, 3, 2],
        ),
        rrb.TimePanel(state="collapsed", timeline=CASE, play_state="Paused"),
        collapse_panels=True,
    )


# -- offline conversion -------------------------------------------------------------------------
class _Devices:
    """Device label per topic: the id, prefixed with the room when a file holds several rooms."""

    def __init__(self, topics: Iterable[str]) -> None:
        self.parsed: dict[str, tuple[str, str, str, str] | None] = {}
        for t in topics:
            try:
                self.parsed[t] = keys.parse(t)
            except keys.InvalidKey:
                self.parsed[t] = None
        self.rooms = {p[0] for p in self.parsed.values() if p and p[1] != "recorder"}

    def label(self, topic: str) -> str:
        p = self.parsed.get(topic) or _parse_or_none(topic)
        if p is None:
            return rr.escape_entity_path_part(topic)
        room, _, dev, _ = p
        return dev if len(self.rooms) <= 1 else f"{room}.{dev}"


def _parse_or_none(key: str) -> tuple[str, str, str, str] | None:
    try:
        return keys.parse(key)
    except keys.InvalidKey:
        return None


class CaseClock:
    """log_time (ns) -> case time (s) from the patient's (log_time, t_s) pairs (see module doc)."""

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


def _decode_all(decoder: msgspec.json.Decoder, item: type, datas: list[bytes], topic: str) -> tuple[list, list[int]]:
    """Decode a channel in one call; a corrupt payload falls back to per-message decoding (skipped, logged)."""
    try:
        return decoder.decode(b"[" + b",".join(datas) + b"]"), list(range(len(datas)))
    except (msgspec.DecodeError, msgspec.ValidationError):
        one = msgspec.json.Decoder(item)
        out, idx = [], []
        for i, d in enumerate(datas):
            try:
                out.append(one.decode(d))
                idx.append(i)
            except (msgspec.DecodeError, msgspec.ValidationError) as e:
                log.warning("skipping undecodable message %d on %s: %s", i, topic, e)
        return out, idx


def _channels(rec: Recording) -> dict[tuple[str, str], tuple[list[int], list[bytes]]]:
    groups: dict[tuple[str, str], tuple[list[int], list[bytes]]] = {}
    for m in rec.messages:
        if m.encoding != "json":
            continue
        g = groups.get((m.channel_metadata.get("type", ""), m.topic))
        if g is None:
            g = groups[(m.channel_metadata.get("type", ""), m.topic)] = ([], [])
        g[0].append(m.log_time)
        g[1].append(m.data)
    return groups


def build(rec: Recording) -> _Batch:
    """Every column of a recording (no rerun I/O): decoded per channel with msgspec into numpy arrays."""
    groups = _channels(rec)
    devs = _Devices(t for _, t in groups)
    batch = _Batch()
    t_lo, t_hi = math.inf, -math.inf
    w_lo = rec.messages[0].log_time if rec.messages else 0
    w_hi = rec.messages[-1].log_time if rec.messages else 0

    patient = sorted(k for k in groups if k[0] == "PatientState")
    clock_pairs = (np.zeros(0, np.int64), np.zeros(0))
    for (type_name, topic) in sorted(groups):
        if type_name not in SERIES:
            continue
        log_ns, datas = groups[(type_name, topic)]
        item = _light(type_name)
        rows, idx = _decode_all(_LIGHT[type_name], item, datas, topic)
        if not rows:
            continue
        dev = devs.label(topic)
        wall = np.asarray(log_ns, np.int64)[idx]
        case = np.fromiter((r.t_s for r in rows), np.float64, len(rows))
        t_lo, t_hi = min(t_lo, float(case.min())), max(t_hi, float(case.max()))
        if patient and (type_name, topic) == patient[0]:
            clock_pairs = (wall, case)
        for s in SERIES[type_name]:
            vals = np.fromiter((math.nan if (v := getattr(r, s.field)) is None else v for r in rows), np.float64,
                               len(rows))
            if np.isnan(vals).all():
                continue  # e.g. a PID controller has no model Ce
            ent = s.entity.format(dev=dev)
            batch.add_scalars(ent, case, wall, vals)
            batch.styles[ent] = _line(s, dev)
        if type_name == "BisMeasurement":
            bad = np.fromiter((not r.valid for r in rows), bool, len(rows))
            if bad.any():
                ent = INVALID_BIS.format(dev=dev)
                batch.add_scalars(ent, case[bad], wall[bad], np.fromiter((r.bis for r in rows), np.float64)[bad])
                batch.styles[ent] = rr.SeriesPoints(colors=[(214, 39, 40)], markers=["cross"], marker_sizes=[4.0],
                                                    names=[f"BIS invalid ({dev})"])
        if type_name == "ControllerState":
            prev = None
            for r, c, w in zip(rows, case, wall):
                if r.mode != prev:
                    batch.texts[f"{EVENTS}/controller"].add(float(c), int(w), f"{dev} mode: {r.mode}", "INFO")
                    prev = r.mode

    clock = CaseClock(clock_pairs[0], clock_pairs[1], w_lo)
    if not math.isfinite(t_lo):
        t_lo, t_hi = float(clock([w_lo])[0]), float(clock([w_hi])[0])
    if t_hi > t_lo:
        for ent, level in zip(BAND, BIS_BAND):
            batch.add_scalars(ent, np.array([t_lo, t_hi]), np.array([w_lo, w_hi]), np.array([level, level]))
            batch.styles[ent] = rr.SeriesLines(colors=[(110, 110, 110)], widths=[1.0],
                                               names=[f"band {'lower' if level == BIS_BAND[0] else 'upper'} {level:g}"])
    _text_channels(batch, groups, devs, clock, w_hi)
    return batch


def _text_channels(batch: _Batch, groups: dict, devs: _Devices, clock: CaseClock, w_end: int) -> None:
    presence: dict[str, tuple[list[int], list[float]]] = {}
    for (type_name, topic), (log_ns, datas) in sorted(groups.items()):
        if type_name not in _TEXT_DECODERS:
            continue
        rows, idx = _decode_all(_TEXT_DECODERS[type_name], _TEXT_ITEMS[type_name], datas, topic)
        wall = [log_ns[i] for i in idx]
        case = clock(wall) if wall else np.zeros(0)
        dev = devs.label(topic)
        if type_name == "Alarm":
            t = batch.texts[f"{EVENTS}/alarms"]
            for r, w in zip(rows, wall):
                src = r.source or dev
                if r.active:
                    t.add(r.t_s, w, f"[{r.priority}] {src} {r.condition}: {r.text}", LEVEL.get(r.priority, "WARN"))
                else:
                    t.add(r.t_s, w, f"cleared [{r.priority}] {src} {r.condition}: {r.text}", "INFO")
        elif type_name == "PumpAnswer":
            t = batch.texts[f"{EVENTS}/pumps"]
            for r, w in zip(rows, wall):
                if not r.accepted:
                    t.add(r.t_s, w, f"{dev} refused command {r.command_seq}: {r.reason}", "WARN")
        elif type_name == "OperatorCommand":
            t = batch.texts[f"{EVENTS}/operator"]
            for r, c, w in zip(rows, case, wall):
                t.add(float(c), w, _operator_text(r.source or dev, r.action, r.value, r.algorithm, r.alarm_id), "INFO")
        elif type_name == "RecorderEvent":
            t = batch.texts[f"{EVENTS}/recorder"]
            for r, c, w in zip(rows, case, wall):
                t.add(float(c), w, f"{r.kind} {r.key}" + (f": {r.detail}" if r.detail else ""),
                      RECORDER_LEVEL.get(r.kind, "INFO"))
                if r.kind in ("device-joined", "device-left"):
                    p = presence.setdefault(r.key, ([], []))
                    p[0].append(w)
                    p[1].append(1.0 if r.kind == "device-joined" else 0.0)
    for i, (key, (wall, vals)) in enumerate(sorted(presence.items())):
        # one row per join/leave, plus a closing row at the end of the recording carrying the last state,
        # so that the staircase reaches the end even for a device that never left
        wall_a = np.asarray(wall + [max(w_end, wall[-1])], np.int64)
        vals_a = np.asarray(vals + [vals[-1]])
        ent, name = _presence_entity(key, devs)
        batch.add_scalars(ent, clock(wall_a), wall_a, vals_a)
        batch.styles[ent] = rr.SeriesLines(colors=[_device_color(i)], names=[name], widths=[2.0],
                                           interpolation_mode="StepAfter")


def _presence_entity(alive_key: str, devs: _Devices) -> tuple[str, str]:
    p = _parse_or_none(alive_key)
    if p is None:
        part = rr.escape_entity_path_part(alive_key)
        return f"presence/{part}", alive_key
    room, kind, dev, _ = p
    label = dev if len(devs.rooms) <= 1 else f"{room}.{dev}"
    return f"presence/{label}", f"{kind} {label}"


def _recording_id(rec: Recording) -> str:
    return rec.meta("session").get("session_id") or rec.path.stem


def convert(recording_or_path: Recording | str | Path, rrd_path: str | Path | None = None,
            spawn: bool = False) -> dict[str, int]:
    """Convert a session to a Rerun recording (columnar `send_columns`, so a 2-hour case takes about a
    second); write it to `rrd_path` and/or stream it to a freshly spawned viewer. Returns the number of
    temporal rows per entity. Raises `recorder.reading.RecordingError` for a missing or non-MCAP file."""
    if rrd_path is None and not spawn:
        raise ViewError("nothing to do: give an .rrd path to write, or spawn=True")
    rec = recording_or_path if isinstance(recording_or_path, Recording) else load(recording_or_path)
    batch = build(rec)
    stream = rr.RecordingStream(APP_ID, recording_id=_recording_id(rec))
    bp = blueprint()
    if rrd_path is not None and spawn:
        spawn_viewer(stream, bp, connect=False)
        stream.set_sinks(rr.FileSink(str(rrd_path)), rr.GrpcSink(_viewer_url(VIEWER_PORT)), default_blueprint=bp)
    elif rrd_path is not None:
        stream.save(rrd_path, default_blueprint=bp)
    else:
        spawn_viewer(stream, bp)
    _send_properties(stream, rec)
    _send(stream, batch, set())
    stream.flush()
    stream.disconnect()
    return batch.rows()


def _send_properties(stream: rr.RecordingStream, rec: Recording) -> None:
    session, case = rec.meta("session"), rec.meta("case")
    stream.send_recording_name(f"{session.get('room', '?')} patient {case.get('patient', '?')} "
                               f"{case.get('algorithm', '')} ({rec.path.name})".strip())
    values = {f"session.{k}": v for k, v in session.items()} | {f"case.{k}": v for k, v in case.items()}
    if values:
        stream.send_property("mcps", rr.AnyValues(**{k.replace(".", "_"): v for k, v in values.items()}))


def spawn_viewer(stream: rr.RecordingStream, bp: rrb.Blueprint, connect: bool = True) -> None:
    """Start a Rerun viewer (the one installed beside this Python, so an unactivated venv works)."""
    exe = Path(sys.executable).with_name("rerun")
    try:
        rr.spawn(port=VIEWER_PORT, connect=connect, memory_limit="75%", default_blueprint=bp if connect else None,
                 executable_path=str(exe) if exe.exists() else None, recording=stream)
    except RuntimeError as e:
        raise ViewError(f"cannot start the Rerun viewer: {str(e).strip().splitlines()[0]}") from None


def _viewer_url(port: int) -> str:
    return f"rerun+http://127.0.0.1:{port}/proxy"


# -- live ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LiveViewConfig:
    room: str = "or1"
    net: ZenohOptions = field(default_factory=ZenohOptions)
    viewer_url: str | None = None   # connect to a running viewer instead of spawning one
    save: Path | None = None        # write an .rrd instead of showing
    drain_s: float = 0.1            # rows are batched and sent with send_columns this often
    report_s: float = 1.0           # INFO log of the received count this often (when it changed)


class LiveView:
    """A Zenoh subscriber process feeding a Rerun viewer with a room's traffic as it happens.

    Zenoh callbacks only enqueue `(key, payload, receive ns)`; the main thread decodes with
    `mcps.core.messages.decode` (a refused message is logged and dropped) and sends each drain's rows
    with `send_columns`, so a lockstep case at ~300 Hz per signal keeps up. Presence comes from the
    room's liveliness tokens directly (the recorder's joined/left events would only repeat them).
    """

    def __init__(self, cfg: LiveViewConfig) -> None:
        keys.room_all(cfg.room)  # validates the room
        self.cfg = cfg
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.stop = threading.Event()
        self.received = 0
        self.refused = 0
        self.presence_changes = 0
        self._styles: set[str] = set()
        self._devs = _Devices(())
        self._last_patient: tuple[int, float] | None = None  # (receive ns, t_s)
        self._presence_lanes: dict[str, int] = {}
        self._modes: dict[str, str] = {}
        self.stream = rr.RecordingStream(APP_ID, recording_id=f"live-{cfg.room}-{time.strftime('%Y%m%d-%H%M%S')}")
        bp = blueprint()
        if cfg.save is not None:
            self.stream.save(cfg.save, default_blueprint=bp)
        elif cfg.viewer_url:
            self.stream.connect_grpc(cfg.viewer_url, default_blueprint=bp)
        else:
            spawn_viewer(self.stream, bp)
        self.stream.send_recording_name(f"{cfg.room} live")
        self.session = open_session(cfg.net)
        q = self.q
        self._subs = [
            self.session.declare_subscriber(keys.room_all(cfg.room),
                                            lambda s: q.put((str(s.key_expr), s.payload.to_bytes(), time.time_ns()))),
            self.session.liveliness().declare_subscriber(
                keys.any_alive(cfg.room), lambda s: q.put((str(s.key_expr), _alive_kind(s), time.time_ns())),
                history=True),
        ]
        log.info("view-live subscribed to %s", keys.room_all(cfg.room))

    def case_time(self, recv_ns: int) -> float:
        if self._last_patient is None:
            return 0.0
        ns, t_s = self._last_patient
        return t_s + (recv_ns - ns) / 1e9

    def _row(self, acc: dict, ent: str, case_s: float, wall_ns: int, value: float) -> None:
        acc[ent][0].append(case_s)
        acc[ent][1].append(wall_ns)
        acc[ent][2].append(value)

    def handle(self, items: list[tuple[str, bytes | bool, int]]) -> _Batch:
        """Turn one drain of samples into columns (no rerun I/O)."""
        b = _Batch()
        acc: dict[str, tuple[list, list, list]] = defaultdict(lambda: ([], [], []))
        for key, payload, recv in items:
            if isinstance(payload, bool):
                self._presence(b, acc, key, payload, recv)
                continue
            type_name = keys.message_type_name(key)
            if type_name is None:
                continue
            try:
                msg = decode(payload, _TYPES[type_name], key)
            except MessageError as e:
                self.refused += 1
                log.warning("%s", e)
                continue
            self.received += 1
            dev = self._devs.label(key)
            if type_name == "PatientState":
                self._last_patient = (recv, msg.t_s)
            for s in SERIES.get(type_name, ()):
                v = getattr(msg, s.field)
                if v is None:
                    continue
                ent = s.entity.format(dev=dev)
                self._row(acc, ent, msg.t_s, recv, float(v))
                b.styles[ent] = _line(s, dev)
            if type_name == "BisMeasurement" and not msg.valid:
                ent = INVALID_BIS.format(dev=dev)
                self._row(acc, ent, msg.t_s, recv, msg.bis)
                b.styles[ent] = rr.SeriesPoints(colors=[(214, 39, 40)], markers=["cross"], marker_sizes=[4.0],
                                                names=[f"BIS invalid ({dev})"])
            elif type_name == "ControllerState" and self._modes.get(dev) != msg.mode:
                self._modes[dev] = msg.mode
                b.texts[f"{EVENTS}/controller"].add(msg.t_s, recv, f"{dev} mode: {msg.mode}", "INFO")
            elif type_name == "Alarm":
                text = f"[{msg.priority}] {msg.source} {msg.condition}: {msg.text}"
                if msg.active:
                    b.texts[f"{EVENTS}/alarms"].add(msg.t_s, recv, text, LEVEL[msg.priority])
                else:
                    b.texts[f"{EVENTS}/alarms"].add(msg.t_s, recv, "cleared " + text, "INFO")
            elif type_name == "PumpAnswer" and not msg.accepted:
                b.texts[f"{EVENTS}/pumps"].add(msg.t_s, recv, f"{dev} refused command {msg.command_seq}: {msg.reason}",
                                               "WARN")
            elif type_name == "OperatorCommand":
                b.texts[f"{EVENTS}/operator"].add(self.case_time(recv), recv, _operator_text(
                    msg.source, msg.action, msg.value, msg.algorithm, msg.alarm_id), "INFO")
            elif type_name == "RecorderEvent" and msg.kind not in ("device-joined", "device-left"):
                b.texts[f"{EVENTS}/recorder"].add(self.case_time(recv), recv,
                                                  f"{msg.kind} {msg.key}" + (f": {msg.detail}" if msg.detail else ""),
                                                  RECORDER_LEVEL.get(msg.kind, "INFO"))
        for ent, (c, w, v) in acc.items():
            b.add_scalars(ent, np.asarray(c), np.asarray(w), np.asarray(v))
        return b

    def _presence(self, b: _Batch, acc: dict, key: str, alive: bool, recv: int) -> None:
        self.presence_changes += 1
        ent, name = _presence_entity(key, self._devs)
        lane = self._presence_lanes.setdefault(ent, len(self._presence_lanes))
        c = self.case_time(recv)
        self._row(acc, ent, c, recv, 1.0 if alive else 0.0)
        b.styles[ent] = rr.SeriesLines(colors=[_device_color(lane)], names=[name], widths=[2.0],
                                       interpolation_mode="StepAfter")
        b.texts[f"{EVENTS}/recorder"].add(c, recv, f"{'device-joined' if alive else 'device-left'} {key}", "INFO")

    def counts(self) -> str:
        return f"{self.received} messages received, {self.refused} refused, {self.presence_changes} presence changes"

    def drain(self) -> int:
        items = []
        try:
            while True:
                items.append(self.q.get_nowait())
        except queue.Empty:
            pass
        if items:
            _send(self.stream, self.handle(items), self._styles)
        return len(items)

    def run(self) -> None:
        """Until SIGINT/SIGTERM (or `self.stop`): drain, send, and report the count now and then."""
        install_stop_handlers(self.stop)
        reported, last_report = None, time.monotonic()
        try:
            while not self.stop.is_set():
                self.drain()
                now = time.monotonic()
                counts = (self.received, self.refused, self.presence_changes)
                if now - last_report >= self.cfg.report_s and counts != reported:
                    log.info("view-live: %s", self.counts())
                    reported, last_report = counts, now
                self.stop.wait(self.cfg.drain_s)
        finally:
            self.close()

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001 - undeclaring after the session closed
                pass
        self._subs = []
        self.drain()
        log.info("view-live: %s (closing)", self.counts())
        try:
            self.session.close()
        except Exception:  # noqa: BLE001 - closed twice
            pass
        self.stream.flush()
        self.stream.disconnect()


def _alive_kind(sample: zenoh.Sample) -> bool:
    return sample.kind == zenoh.SampleKind.PUT


def main_live(cfg: LiveViewConfig) -> None:
    LiveView(cfg).run()
