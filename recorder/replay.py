"""`mcps replay`: republish a recording on Zenoh with its original timing, scaled by `speed`.

Payload bytes go out exactly as recorded; `room` moves every key into another room so a replay
never collides with a live case. The recorded devices are announced in the target room (liveliness
token and an info queryable answering their recorded DeviceInfo) so a live controller or recorder
can attach to the replayed stream.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass

import zenoh

from mcps.core import keys
from mcps.core.messages import DeviceInfo, encode
from mcps.core.net import ZenohOptions, open_session
from recorder.reading import Recording


@dataclass(frozen=True)
class ReplayOptions:
    speed: float = 1.0
    start_s: float = 0.0
    end_s: float | None = None
    key_filter: str | None = None
    room: str | None = None
    loop: bool = False
    announce: bool = True


def _selected(rec: Recording, opts: ReplayOptions):
    if not rec.messages:
        return []
    t0 = rec.messages[0].log_time
    ke = zenoh.KeyExpr(opts.key_filter) if opts.key_filter else None
    out = []
    for m in rec.messages:
        rel = (m.log_time - t0) / 1e9
        if rel < opts.start_s or (opts.end_s is not None and rel > opts.end_s):
            continue
        if ke is not None and not ke.intersects(zenoh.KeyExpr(m.topic)):
            continue
        try:
            key = keys.with_room(m.topic, opts.room) if opts.room else m.topic
        except keys.InvalidKey:
            continue
        out.append((rel, key, m.data))
    return out


def _device_info(meta: dict, room: str) -> DeviceInfo:
    detail = {k[7:]: v for k, v in meta.items() if k.startswith("detail.")}
    return DeviceInfo(source=meta["source"], seq=0, stamp_ns=time.time_ns(), kind=meta["kind"], room=room,
                      software_version=meta["software_version"], clock=meta["clock"], dt_s=float(meta["dt_s"]),
                      schema_versions=json.loads(meta["schema_versions"]), drug=meta["drug"],
                      concentration_mg_per_ml=float(meta["concentration_mg_per_ml"]),
                      max_rate_ml_per_h=float(meta["max_rate_ml_per_h"]), max_bolus_ml=float(meta["max_bolus_ml"]),
                      detail=detail)


def replay(rec: Recording, opts: ReplayOptions, net: ZenohOptions, progress=None, stop=None) -> int:
    """Publish the selection; returns the number of messages sent."""
    if not opts.speed > 0:
        raise ValueError("speed must be positive")
    items = _selected(rec, opts)
    session = open_session(net)
    held = []
    try:
        if opts.announce:
            for name, meta in rec.metadata:
                if not name.startswith("device/") or meta.get("kind") not in ("patient", "monitor", "pump"):
                    continue
                room = opts.room or meta["room"]
                info = encode(_device_info(meta, room))
                held.append(session.liveliness().declare_token(keys.alive(room, meta["kind"], meta["source"])))
                held.append(session.declare_queryable(keys.info(room, meta["kind"], meta["source"]),
                                                      lambda q, data=info: q.reply(q.key_expr, data)))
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
