"""The live view on a real Zenoh session: two rooms, each with a `pump1`, stay two lines (and two device
strips), as the converter keeps them; the stream is saved to an .rrd and read back with Rerun's own reader.
A device that comes is asked for its information: the patient's weight gives the pump's mg/kg/h."""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import pyarrow as pa
import pytest
from conftest import free_port, wait_for
from rerun.chunk import RrdReader

from mcps.core import keys
from mcps.core.messages import DeviceInfo, PumpStatus, encode, now_us
from mcps.core.net import ZenohOptions, open_session
from recorder.view import CASE, Device, LiveView, LiveViewConfig


def status(seq: int, rate: float) -> bytes:
    return encode(PumpStatus(source="pump1", seq=seq, stamp_us=now_us(), t_s=float(seq), step=seq,
                             state="infusing", rate_ml_per_h=rate, delivered_mg_per_s=rate / 360.0, infused_ml=0.0,
                             infused_mg=0.0, remaining_ml=50.0, bolus_remaining_ml=0.0, lease_holder="controller1",
                             alarms=[], drug="propofol", concentration_mg_per_ml=10.0))


def lanes(rrd: Path) -> dict[str, list[str]]:
    """entity -> the states of every lane row in the file, in case-time order."""
    out: dict[str, list[tuple[float, str]]] = defaultdict(list)
    for ch in RrdReader(rrd).stream():
        rb = ch.to_record_batch()
        if ch.is_static or "StateChange:state" not in rb.schema.names:
            continue
        t = rb.column(CASE).cast(pa.int64()).to_numpy() / 1e9
        out[ch.entity_path] += [(float(a), (v or [""])[0]) for a, v in zip(t, rb.column("StateChange:state").to_pylist())]
    return {e: [s for _, s in sorted(rows)] for e, rows in out.items()}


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
    strips = lanes(out)  # each room its device strip: or1's pump stays, or2's leaves
    assert strips["/devices/or1"] == ["1 device present"]
    assert strips["/devices/or2"] == ["1 device present", "no device present"]


def test_live_view_asks_a_device_that_comes_for_its_information(tmp_path):
    """The patient's information (its weight) arrives as the reply to the view's query when its token appears;
    from then on the pump's rate is shown in mg/kg/h too, and the case header names the patient."""
    port = free_port()
    out = tmp_path / "live.rrd"
    view = LiveView(LiveViewConfig(room="or1", net=ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), save=out))
    session = open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)))
    info = DeviceInfo(source="patient1", seq=0, stamp_us=now_us(), kind="patient", room="or1", software_version="0.1.0",
                      clock="wall", dt_s=1.0, schema_versions={"PatientState": 3},
                      detail={"patient": "13", "age_yr": "38", "height_cm": "169", "weight_kg": "65", "sex": "F"})
    key = keys.info("or1", "patient", "patient1")
    try:
        queryable = session.declare_queryable(key, lambda q: q.reply(key, encode(info)))
        pub = session.declare_publisher(keys.pump_status("or1", "pump1"))
        wait_for(lambda: pub.matching_status.matching, 20, "the view's subscriber")  # type: ignore[attr-defined]
        token = session.liveliness().declare_token(keys.alive("or1", "patient", "patient1"))

        def informed() -> bool:
            view.drain()
            return Device("or1", "patient", "patient1") in view.rows.ctx.infos
        wait_for(informed, 20, "the view to ask the patient for its information")
        for i in range(3):
            pub.put(status(i, 360.0))  # 10 mg/mL at 360 mL/h: 1 mg/s

        def drained() -> bool:
            view.drain()
            return view.rows.received == 4  # the information and three statuses
        wait_for(drained, 20, "the view to receive the statuses")
        token.undeclare()
        queryable.undeclare()
    finally:
        try:
            view.close()
        finally:
            session.close()
    got = scalars(out)
    assert [v for _, v in got["/infusion/mg_per_kg_per_h/delivered/pump1"]] == pytest.approx([3600.0 / 65.0] * 3)
    headers = [str(c.to_record_batch().to_pylist()) for c in RrdReader(out).stream()
               if c.is_static and c.entity_path == "/header/or1"]
    assert headers and "**Patient 13** F, 38 yr, 169 cm, 65 kg" in headers[-1]
