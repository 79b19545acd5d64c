"""The live view on a real Zenoh session: two rooms, each with a `pump1`, stay two lines, as the
converter keeps them; the stream is saved to an .rrd and read back with Rerun's own reader."""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import pyarrow as pa
from conftest import free_port, wait_for
from rerun.chunk import RrdReader

from mcps.core import keys
from mcps.core.messages import PumpStatus, encode, now_us
from mcps.core.net import ZenohOptions, open_session
from recorder.view import CASE, LiveView, LiveViewConfig


def status(seq: int, rate: float) -> bytes:
    return encode(PumpStatus(source="pump1", seq=seq, stamp_us=now_us(), t_s=float(seq), step=seq,
                             state="infusing", rate_ml_per_h=rate, delivered_mg_per_s=rate / 360.0, infused_ml=0.0,
                             infused_mg=0.0, remaining_ml=50.0, bolus_remaining_ml=0.0, lease_holder="controller1",
                             alarms=[]))


def scalars(rrd: Path) -> dict[str, list[tuple[float, float]]]:
    """entity -> [(case time s, value)] of every temporal scalar row in the file, in case-time order."""
    out: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for ch in RrdReader(rrd).stream():
        if ch.is_static:
            continue
        rb = ch.to_record_batch()
        if "Scalars:scalars" not in rb.schema.names:
            continue
        t = rb.column(CASE).cast(pa.int64()).to_numpy() / 1e9
        out[ch.entity_path] += [(float(a), float(v[0])) for a, v in zip(t, rb.column("Scalars:scalars").to_pylist())]
    return {e: sorted(rows) for e, rows in out.items()}


def test_live_view_of_every_room_keeps_two_rooms_pump1_apart(tmp_path):
    port = free_port()
    out = tmp_path / "live.rrd"
    view = LiveView(LiveViewConfig(room="*", net=ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), save=out))
    session = open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        pubs = {room: session.declare_publisher(keys.pump_status(room, "pump1")) for room in ("or1", "or2")}
        # (zenoh's stub types matching_status as bool; it is a MatchingStatus)
        wait_for(lambda: all(p.matching_status.matching for p in pubs.values()),  # type: ignore[attr-defined]
                 20, "the view's subscriber")
        tokens = [session.liveliness().declare_token(keys.alive(room, "pump", "pump1")) for room in ("or1", "or2")]
        for i in range(5):
            pubs["or1"].put(status(i, 100.0 + i))
            pubs["or2"].put(status(i, 500.0 + i))
        tokens[1].undeclare()  # or2's pump leaves, or1's stays

        def drained() -> bool:
            view.drain()
            return (view.rows.received, view.rows.presence_changes) == (10, 3)
        wait_for(drained, 20, "the view to receive every sample and presence change")
    finally:
        try:
            view.close()  # first: or1's pump1 is still there when the view stops
        finally:
            session.close()
    got = scalars(out)
    assert [v for _, v in got["/infusion/rate_ml_per_h/or1.pump1"]] == [100.0 + i for i in range(5)]
    assert [v for _, v in got["/infusion/rate_ml_per_h/or2.pump1"]] == [500.0 + i for i in range(5)]
    assert [t for t, _ in got["/infusion/rate_ml_per_h/or2.pump1"]] == [float(i) for i in range(5)]
    assert "/infusion/rate_ml_per_h/pump1" not in got
    assert [v for _, v in got["/presence/pump/or1.pump1"]] == [1.0]
    assert [v for _, v in got["/presence/pump/or2.pump1"]] == [1.0, 0.0]
