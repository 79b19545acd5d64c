"""A recorded session converted to a Rerun recording (`mcps view FILE [--save out.rrd]`).

Every message comes through the project's one typed decoder (`Recording.typed`); each channel goes
through its type's column function (`columns.py`, shared with the live view) and the whole case is
sent with `send_columns`, so a 2-hour case converts in about the time mcap takes to read it.

The wall-clock timeline is the receive time (the MCAP log time) of a wall-clock recording; a lockstep
recording's log times are case time, so there it is each message's own stamp (its sender's wall clock;
the recorder's for its events).
"""
from __future__ import annotations

import logging
from collections import defaultdict
from pathlib import Path
from typing import Any, cast

import numpy as np
import rerun as rr

from mcps.core.messages import DeviceInfo, PatientState, PumpStatus, RecorderEvent
from recorder.info import recorded_case
from recorder.reading import Decoded, Recording, load
from recorder.view import layout
from recorder.view.columns import (
    COLUMNS,
    PRESENCE_CHANGES,
    Batch,
    CaseClock,
    Channel,
    Context,
    PresenceChange,
    add_channel,
    header_columns,
    metrics_document,
    presence_columns,
)
from recorder.view.layout import APP_ID, Device, blueprint
from recorder.view.stream import VIEWER_PORT, ViewError, check_display, send, spawn_viewer, viewer_url

log = logging.getLogger("mcps.view")


def _by_topic(items: list[Decoded]) -> dict[str, list[Decoded]]:
    out: dict[str, list[Decoded]] = defaultdict(list)
    for d in items:
        out[d.rec.topic].append(d)
    return out


def _wall_ns(d: Decoded, case: bool) -> int:
    """A recorded message's wall-clock time: its receive time, or in a lockstep (case-time) file its stamp."""
    return d.msg.stamp_us * 1000 if case else d.rec.log_time


def _walls(items: list[Decoded], case: bool) -> np.ndarray:
    return np.fromiter((_wall_ns(d, case) for d in items), np.int64, len(items))


def _channel(topic: str, items: list[Decoded], case: bool) -> Channel | None:
    device = Device.of_key(topic)
    if device is None:
        log.warning("skipping %d messages on %s: not a key of this system", len(items), topic)
        return None
    return Channel(device, [d.msg for d in items], _walls(items, case))


def several_rooms(rec: Recording) -> bool:
    """Whether the recording holds devices of more than one room (the recorder itself aside)."""
    rooms = {d.room for d in map(Device.of_key, {m.topic for m in rec.messages}) if d is not None and d.kind != "recorder"}
    return len(rooms) > 1


def device_infos(rec: Recording) -> dict[Device, DeviceInfo]:
    """The devices' information as the recorder kept it (`device/<room>/<kind>/<id>` metadata, the answers
    to its information queries), back as DeviceInfo for the column functions (shown, never validated)."""
    out: dict[Device, DeviceInfo] = {}
    for name, meta in rec.metadata:
        parts = name.split("/")
        if len(parts) != 4 or parts[0] != "device" or meta.get("kind") != parts[2]:
            continue
        try:
            info = DeviceInfo(
                source=meta.get("source", parts[3]), seq=0, stamp_us=0, kind=cast(Any, parts[2]),
                room=parts[1], software_version=meta.get("software_version", ""), clock=cast(Any, meta.get("clock", "wall")),
                dt_s=float(meta.get("dt_s", "1")), schema_versions={}, drug=meta.get("drug", ""),
                concentration_mg_per_ml=float(meta.get("concentration_mg_per_ml", "0")),
                max_rate_ml_per_h=float(meta.get("max_rate_ml_per_h", "0")),
                max_bolus_ml=float(meta.get("max_bolus_ml", "0")),
                detail={k.removeprefix("detail."): v for k, v in meta.items() if k.startswith("detail.")})
        except ValueError:
            log.warning("skipping the device information %s: a number does not read", name)
            continue
        out[Device(parts[1], parts[2], parts[3])] = info
    return out


def build(rec: Recording) -> Batch:
    """Every column of a recording (no rerun I/O)."""
    case = rec.time_base == "case"
    decoded = {t: _by_topic(rec.typed(t)) for t in COLUMNS}
    if case:
        walls = [w for ds in decoded.values() for items in ds.values() for w in _walls(items, case)]
        w_lo = int(min(walls)) if walls else 0
    else:
        w_lo = rec.messages[0].log_time if rec.messages else 0
    patients = sorted(decoded[PatientState])
    if patients:
        first = decoded[PatientState][patients[0]]
        clock = CaseClock(_walls(first, case), np.fromiter((d.msg.t_s for d in first), np.float64, len(first)), w_lo)
    else:
        clock = CaseClock(np.zeros(0, np.int64), np.zeros(0), w_lo)
    infos = device_infos(rec)
    ctx = Context(several_rooms(rec), clock, case_meta=rec.meta("case"), infos=dict(infos), setup=dict(infos))
    for topic, items in decoded[PumpStatus].items():  # each pump's drug before any rate: a two-drug room is one
        if (device := Device.of_key(topic)) is not None:  # from its first propofol row on
            ctx.pump_drug(device, items[-1].msg.drug)
    batch = Batch()
    for msg_type, topics in decoded.items():
        for topic in sorted(topics):
            ch = _channel(topic, topics[topic], case)
            if ch is not None:
                add_channel(batch, msg_type, ch, ctx)
    changes = []
    for d in (d for ds in decoded[RecorderEvent].values() for d in ds):
        device = Device.of_key(d.msg.key)
        if d.msg.kind in PRESENCE_CHANGES and device is not None:
            changes.append(PresenceChange(d.msg.key, device, d.msg.kind == PRESENCE_CHANGES[0], _wall_ns(d, case)))
    changes.sort(key=lambda c: c.wall_ns)
    presence_columns(batch, changes, ctx)
    header_columns(batch, ctx)
    series = recorded_case(rec)
    batch.statics[layout.METRICS] = metrics_document(series.metrics(), series.basis,
                                                     float(series.target_bis[0]) if series.target_bis.size else None)
    return batch


def _recording_id(rec: Recording) -> str:
    return rec.meta("session").get("session_id") or rec.path.stem


def _send_properties(stream: rr.RecordingStream, rec: Recording) -> None:
    session, case = rec.meta("session"), rec.meta("case")
    stream.send_recording_name(f"{session.get('room', '?')} patient {case.get('patient', '?')} "
                               f"{case.get('algorithm', '')} ({rec.path.name})".strip())
    values = {f"session.{k}": v for k, v in session.items()} | {f"case.{k}": v for k, v in case.items()}
    if values:
        stream.send_property("mcps", rr.AnyValues(**{k.replace(".", "_"): v for k, v in values.items()}))


def convert(recording_or_path: Recording | str | Path, rrd_path: str | Path | None = None,
            spawn: bool = False) -> dict[str, int]:
    """Convert a session to a Rerun recording; write it to `rrd_path` and/or stream it to a freshly
    spawned viewer. Returns the number of temporal rows per entity. Raises `ViewError` when there is
    nothing to do, `recorder.reading.RecordingError` for a missing or non-MCAP file."""
    if rrd_path is None and not spawn:
        raise ViewError("nothing to do", "give an .rrd path to write, or spawn=True")
    if spawn:
        check_display()  # before the conversion: say so at once
    rec = recording_or_path if isinstance(recording_or_path, Recording) else load(recording_or_path)
    batch = build(rec)
    stream = rr.RecordingStream(APP_ID, recording_id=_recording_id(rec))
    bp = blueprint(several_rooms(rec), two_drugs=layout.has_remifentanil([*batch.scalars, *batch.docs]))
    if rrd_path is not None and spawn:
        spawn_viewer(stream, bp, connect=False)
        stream.set_sinks(rr.FileSink(str(rrd_path)), rr.GrpcSink(viewer_url(VIEWER_PORT)), default_blueprint=bp)
    elif rrd_path is not None:
        stream.save(rrd_path, default_blueprint=bp)
    else:
        spawn_viewer(stream, bp)
    _send_properties(stream, rec)
    send(stream, batch, {})
    stream.flush()
    stream.disconnect()
    return batch.rows()
