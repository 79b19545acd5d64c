"""`mcps replay`: republish a recording on Zenoh with its original timing, scaled by `speed`.

Timing and the `start_s`/`end_s` window follow the file's time base (`Recording.time_base`): in a lockstep
recording case seconds (the window in case time, paced at case time / speed: the messages of one case step
go out together), in a wall-clock recording receive time (the window in seconds from the first message).

Payload bytes of every valid message go out exactly as recorded; `room` moves every key into another room so a replay
never collides with a live case. The recorded devices are announced in the target room (liveliness
token and an info queryable answering their recorded DeviceInfo) so a live controller or recorder
can attach to the replayed stream.
"""
from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from mcps.core import keys
from mcps.core.errors import McpsError
from mcps.core.messages import MESSAGE_TYPES, DeviceInfo, decode, encode, now_us, schema_name
from mcps.core.net import ZenohOptions, open_session
from recorder.reading import Recording

log = logging.getLogger("mcps.replay")


@dataclass(frozen=True)
class ReplayOptions:
    speed: float = 1.0
    start_s: float = 0.0
    end_s: float | None = None
    key_filter: str | None = None
    room: str | None = None
    loop: bool = False
    announce: bool = True


def _selected(rec: Recording, opts: ReplayOptions) -> list[tuple[float, str, bytes]]:
    """(seconds: case time in a lockstep recording, else from the recording's first message; key to publish
    on; payload) of every message to replay, in recorded order: the messages that decode as their channel's
    type (`Recording.typed`), in the time window and key filter. Refused or damaged records are left out
    (logged)."""
    if not rec.messages:
        return []
    valid = {id(d.rec) for t in MESSAGE_TYPES for d in rec.typed(t)}
    t0 = 0 if rec.time_base == "case" else rec.messages[0].log_time
    ke = zenoh.KeyExpr(opts.key_filter) if opts.key_filter else None
    out, skipped = [], 0
    for m in rec.messages:
        rel = (m.log_time - t0) / 1e9
        if rel < opts.start_s or (opts.end_s is not None and rel > opts.end_s):
            continue
        if ke is not None and not ke.intersects(zenoh.KeyExpr(m.topic)):
            continue
        if id(m) not in valid:
            skipped += 1
            continue
        try:
            key = keys.with_room(m.topic, opts.room) if opts.room else m.topic
        except keys.InvalidKey:
            skipped += 1
            continue
        out.append((rel, key, m.data))
    if skipped:
        log.warning("not replaying %d recorded records that are not valid messages of this system", skipped)
    return out


def _device_info(meta: dict[str, str], room: str) -> DeviceInfo | None:
    """A device's recorded information (`device/...` metadata, flattened by the recorder) as the DeviceInfo
    it announced, validated by the one decoder; None (logged) when the metadata does not make one."""
    fields: dict[str, object] = {"schema": schema_name(DeviceInfo), "seq": 0, "stamp_us": now_us(), "room": room,
                                 "detail": {k[7:]: v for k, v in meta.items() if k.startswith("detail.")}}
    try:
        fields.update({k: meta[k] for k in ("source", "kind", "software_version", "clock", "drug")})
        fields.update({k: float(meta[k]) for k in ("dt_s", "concentration_mg_per_ml", "max_rate_ml_per_h",
                                                   "max_bolus_ml")})
        fields["schema_versions"] = json.loads(meta["schema_versions"])
        msg = decode(json.dumps(fields).encode(), DeviceInfo, f"device/{meta.get('kind')}/{meta.get('source')}")
    except (KeyError, ValueError) as e:  # MessageError and JSONDecodeError are ValueErrors
        log.warning("not announcing a recorded device: %s", e)
        return None
    assert isinstance(msg, DeviceInfo)
    return msg


def _answer(data: bytes) -> Callable[[zenoh.Query], None]:
    return lambda q: q.reply(q.key_expr, data)


class ReplayError(McpsError, ValueError):
    """Replay options that cannot be carried out."""

    def __init__(self, why: str) -> None:
        super().__init__(f"cannot replay: {why}")


def replay(rec: Recording, opts: ReplayOptions, net: ZenohOptions, progress: Callable[[int, int], None] | None = None,
           stop: threading.Event | None = None) -> int:
    """Publish the selection; returns the number of messages sent. `progress(i, n)` every 200 messages;
    `stop` ends it early."""
    if not opts.speed > 0:
        raise ReplayError(f"speed must be positive, got {opts.speed}")
    items = _selected(rec, opts)
    session = open_session(net)
    held: list[zenoh.LivelinessToken | zenoh.Queryable[None]] = []
    try:
        if opts.announce:
            for name, meta in rec.metadata:
                if not name.startswith("device/") or meta.get("kind") not in ("patient", "monitor", "pump"):
                    continue
                room = opts.room or meta["room"]
                dev = _device_info(meta, room)
                if dev is None:
                    continue
                info = encode(dev)
                held.append(session.liveliness().declare_token(keys.alive(room, meta["kind"], meta["source"])))
                held.append(session.declare_queryable(keys.info(room, meta["kind"], meta["source"]),
                                                      _answer(info)))
        pubs: dict[str, zenoh.Publisher] = {}
        for key in {k for _, k, _ in items}:
            pubs[key] = session.declare_publisher(key, reliability=zenoh.Reliability.RELIABLE,
                                                  congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        time.sleep(0.3)  # let subscribers' declarations arrive before the first sample
        sent = 0
        while True:
            base = items[0][0] if items else 0.0
            start = time.perf_counter()
            for i, (rel, key, data) in enumerate(items):
                due = start + (rel - base) / opts.speed
                while True:
                    left = due - time.perf_counter()
                    if left <= 0:
                        break
                    time.sleep(left - 0.001 if left > 0.002 else 0)
                pubs[key].put(data)
                sent += 1
                if progress is not None and i % 200 == 0:
                    progress(i, len(items))
                if stop is not None and stop.is_set():
                    return sent
            if not opts.loop:
                break
        time.sleep(0.1)
        return sent
    finally:
        session.close()
