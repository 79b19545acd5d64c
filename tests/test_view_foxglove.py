"""The Foxglove live view (`mcps view-live --foxglove`): its feed's case times, holding and bounds as plain unit
tests; and a lockstep case in real processes read by a WebSocket client the way the Foxglove app reads it
(subprotocol foxglove.sdk.v1: serverInfo, advertise, subscribe, binary messageData), every payload validated
against the schema its channel advertised, every log time the message's case time."""
from __future__ import annotations

import json
import re
import socket
import struct
import time

import pytest
from conftest import wait_alive, wait_for
from jsonschema import Draft202012Validator
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from mcps.core import keys
from mcps.core.messages import (
    BisMeasurement,
    DeviceInfo,
    Message,
    OperatorCommand,
    PumpStatus,
    encode,
    json_schema,
    now_us,
    schema_name,
    schema_versions,
)
from recorder.casetime import case_ns
from recorder.view import ViewError
from recorder.view.foxglove import SUBPROTOCOL, Feed, FeedLimits, Inbox

ROOM = "fx"
NS = 1_000_000_000


def info(dev: str, kind: str, clock: str) -> bytes:
    return encode(DeviceInfo(source=dev, seq=0, stamp_us=now_us(), kind=kind, room=ROOM,  # type: ignore[arg-type]
                             software_version="test", clock=clock, dt_s=1.0,  # type: ignore[arg-type]
                             schema_versions=schema_versions()))


def bis(seq: int, t_s: float) -> bytes:
    return encode(BisMeasurement(source="monitor1", seq=seq, stamp_us=now_us(), t_s=t_s, step=seq, bis=50.0,
                                 signal_quality_pct=90.0, valid=True))


def operator(seq: int) -> bytes:
    return encode(OperatorCommand(source="op1", seq=seq, stamp_us=now_us(), action="pause", value=0.0))


BIS_KEY = keys.bis(ROOM, "monitor1")
OP_KEY = keys.operator_command(ROOM, "op1")
INFO_KEY = keys.info(ROOM, "monitor", "monitor1")


def test_sim_room_messages_wait_for_the_clock_then_carry_case_time():
    feed = Feed()
    now = time.time_ns()
    first = bis(0, 12.0)
    out, asks = feed.handle([("alive", keys.alive(ROOM, "monitor", "monitor1"), True, now),
                             ("sample", BIS_KEY, first, now + 1), ("sample", OP_KEY, operator(0), now + 2)], now + 3)
    assert out == [] and asks == [(ROOM, "monitor", "monitor1"), (ROOM, "operator", "op1")]  # held; each asked once
    assert feed.held == 2
    out, asks = feed.handle([("info", INFO_KEY, info("monitor1", "monitor", "sim"), now + 4),
                             ("sample", BIS_KEY, bis(1, 13.0), now + 5), ("sample", OP_KEY, operator(1), now + 6)], now + 7)
    assert asks == []
    assert [(o.key, o.type_name, o.log_ns) for o in out] == [
        (BIS_KEY, "BisMeasurement", 12 * NS), (OP_KEY, "OperatorCommand", 12 * NS),  # no t_s: the latest case time
        (BIS_KEY, "BisMeasurement", 13 * NS), (OP_KEY, "OperatorCommand", 13 * NS)]
    assert out[0].payload is first  # the payload as it arrived
    assert (feed.forwarded, feed.held, feed.received) == (4, 0, 4)


def test_wall_room_messages_carry_their_receive_time():
    feed = Feed()
    now = time.time_ns()
    feed.handle([("info", INFO_KEY, info("monitor1", "monitor", "wall"), now)], now)
    out, _ = feed.handle([("sample", BIS_KEY, bis(0, 12.0), now + 5), ("sample", OP_KEY, operator(0), now + 6)], now + 7)
    assert [o.log_ns for o in out] == [now + 5, now + 6]


def test_a_room_no_device_tells_is_wall_clock_after_the_wait_and_a_late_device_corrects_it():
    feed = Feed(FeedLimits(clock_wait_s=2.0))
    now = time.time_ns()
    out, _ = feed.handle([("sample", BIS_KEY, bis(0, 1.0), now)], now + 1 * NS)
    assert out == [] and feed.held == 1
    out, _ = feed.handle([], now + 2 * NS)  # waited long enough: received times
    assert [o.log_ns for o in out] == [now]
    out, asks = feed.handle([("alive", keys.alive(ROOM, "pump", "pump1"), True, now)], now + 3 * NS)
    assert asks == [(ROOM, "pump", "pump1")]  # the clock was only assumed: a device joining is still asked
    out, _ = feed.handle([("info", keys.info(ROOM, "pump", "pump1"), info("pump1", "pump", "sim"), now),
                          ("sample", BIS_KEY, bis(1, 2.5), now + 3 * NS)], now + 3 * NS)
    assert [o.log_ns for o in out] == [case_ns(2.5)]
    out, _ = feed.handle([("info", INFO_KEY, info("monitor1", "monitor", "wall"), now)], now)  # told first: kept
    assert feed.rooms[ROOM].clock == "sim" and feed.refusals.count("clock conflict") == 1


def test_refused_payloads_and_keys_beyond_the_channel_cap_are_not_forwarded():
    feed = Feed(FeedLimits(max_channels=2))
    now = time.time_ns()
    feed.handle([("info", INFO_KEY, info("monitor1", "monitor", "sim"), now)], now)
    bad = bis(0, 1.0).replace(b'"bis":50.0', b'"bis":150.0')
    status = keys.pump_status(ROOM, "pump1")
    out, _ = feed.handle([("sample", BIS_KEY, bad, now), ("sample", BIS_KEY, b"{not json", now),
                          ("sample", BIS_KEY, bis(0, 1.0), now), ("sample", OP_KEY, operator(0), now),
                          ("sample", status, bis(0, 1.0), now),  # a BisMeasurement on a pump status key
                          ("sample", keys.bis(ROOM, "monitor2"), bis(0, 1.0), now),  # a third channel
                          ("sample", BIS_KEY, bis(1, 2.0), now), ("sample", "other/key", b"{}", now)], now)
    assert [(o.key, o.log_ns) for o in out] == [(BIS_KEY, 1 * NS), (OP_KEY, 1 * NS), (BIS_KEY, 2 * NS)]
    assert feed.refused == 3 and feed.dropped["channel cap"] == 1 and set(feed.types) == {BIS_KEY, OP_KEY}
    assert feed.refusals.count("refused") == 3


def test_every_room_keeps_its_own_clock_and_case_time():
    feed = Feed()
    now = time.time_ns()
    other = keys.bis("or2", "monitor1")
    feed.handle([("info", INFO_KEY, info("monitor1", "monitor", "sim"), now),
                 ("info", keys.info("or2", "monitor", "monitor1"), info("monitor1", "monitor", "wall"), now)], now)
    out, _ = feed.handle([("sample", BIS_KEY, bis(0, 7.0), now + 1), ("sample", other, bis(0, 9.0), now + 2),
                          ("sample", keys.operator_command("or2", "op1"), operator(0), now + 3),
                          ("sample", OP_KEY, operator(0), now + 4)], now + 5)
    assert [(o.key, o.log_ns) for o in out] == [(BIS_KEY, 7 * NS), (other, now + 2),
                                                (keys.operator_command("or2", "op1"), now + 3), (OP_KEY, 7 * NS)]


def test_an_invalid_device_info_tells_nothing_and_limits_are_checked():
    feed = Feed()
    now = time.time_ns()
    bad = info("monitor1", "monitor", "sim").replace(b'"clock":"sim"', b'"clock":"lunar"')
    out, asks = feed.handle([("info", INFO_KEY, bad, now), ("sample", BIS_KEY, bis(0, 1.0), now),
                             ("alive", keys.alive(ROOM, "monitor", "monitor1"), False, now)], now)
    assert out == [] and feed.held == 1 and feed.refusals.count("invalid info") == 1
    assert asks == [(ROOM, "monitor", "monitor1")]  # asked for the held message, not again for its token leaving
    for bad_limits in (dict(max_channels=0), dict(max_held=-1), dict(clock_wait_s=float("nan"))):
        with pytest.raises(ViewError, match="limits must be positive"):
            FeedLimits(**bad_limits)


def test_held_messages_are_bounded():
    feed = Feed(FeedLimits(max_held=2))
    now = time.time_ns()
    feed.handle([("sample", BIS_KEY, bis(i, float(i)), now) for i in range(5)], now)
    assert feed.held == 2 and feed.dropped["held"] == 3
    out, _ = feed.handle([("info", INFO_KEY, info("monitor1", "monitor", "sim"), now)], now)
    assert [o.log_ns for o in out] == [0, 1 * NS]  # each at its own case time, not the latest
    assert (feed.held, feed.held_bytes) == (0, 0)

    one = len(bis(0, 0.0))
    feed = Feed(FeedLimits(max_held_bytes=2 * one + 1))
    feed.handle([("sample", BIS_KEY, bis(i, 0.0), now) for i in range(3)], now)
    assert (feed.held, feed.held_bytes, feed.dropped["held"]) == (2, 2 * one, 1)


def test_the_inbox_is_bounded_in_items_and_bytes():
    inbox = Inbox(max_items=3, max_bytes=10)
    assert inbox.put(("sample", BIS_KEY, b"12345", 0)) and inbox.put(("alive", BIS_KEY, True, 1))
    assert not inbox.put(("sample", BIS_KEY, b"123456", 2))  # 11 bytes
    assert inbox.put(("sample", BIS_KEY, b"12345", 3))
    assert not inbox.put(("alive", BIS_KEY, True, 4))  # a fourth item
    assert [i[3] for i in inbox.take()] == [0, 1, 3] and inbox.dropped == 2
    assert inbox.put(("sample", BIS_KEY, b"1234567890", 5)) and inbox.take()[0][3] == 5  # room again once taken


# -- the live view in real processes --------------------------------------------------------------------------

class FoxgloveClient:
    """The Foxglove app's side of the protocol, as far as the test needs it."""

    def __init__(self, ws: ClientConnection) -> None:
        self.ws = ws
        self.channels: dict[int, dict] = {}  # id -> the advertised channel
        self.subscribed: dict[int, int] = {}  # subscription id -> channel id
        self.data: list[tuple[int, int, bytes]] = []  # (channel id, log time, payload)
        self.server_info: dict = {}

    def read(self, timeout_s: float = 1.0) -> None:
        """One frame: text control messages are kept by op, binary messageData by channel."""
        try:
            frame = self.ws.recv(timeout=timeout_s)
        except TimeoutError:
            return
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg["op"] == "serverInfo":
                self.server_info = msg
            elif msg["op"] == "advertise":
                self.channels.update({c["id"]: c for c in msg["channels"]})
            return
        assert frame[0] == 0x01, f"binary opcode {frame[0]:#x}"  # messageData
        sub_id, log_ns = struct.unpack_from("<IQ", frame, 1)
        self.data.append((self.subscribed[sub_id], log_ns, frame[13:]))

    def channel(self, topic: str) -> dict | None:
        return next((c for c in self.channels.values() if c["topic"] == topic), None)

    def subscribe(self, *channel_ids: int) -> None:
        subs = [{"id": 100 + cid, "channelId": cid} for cid in channel_ids]
        self.subscribed.update({s["id"]: s["channelId"] for s in subs})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def until(self, cond, timeout_s: float, what: str):  # noqa: ANN001
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = cond()
            if got:
                return got
            self.read(0.2)
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def start_view(procs, room: str) -> int:  # noqa: ANN001
    """`mcps view-live --foxglove --foxglove-port 0` on a room; the port it printed."""
    view = procs.start("view", "view-live", "--foxglove", "--foxglove-port", "0", "--room", room, "-v")

    def announced() -> re.Match[str] | None:
        assert view.poll() is None, procs.log("view")
        return re.search(r"ws://127\.0\.0\.1:(\d+)", procs.log("view"))
    url = wait_for(announced, 60, "the view's URL")  # --foxglove-port 0: a free port, printed
    assert url is not None
    return int(url.group(1))


def test_view_live_foxglove_serves_a_lockstep_case_in_case_time(procs, hub):
    session = hub[1]
    port = start_view(procs, ROOM)

    with pytest.raises(InvalidStatus):  # the old ws-protocol name alone is refused by foxglove-sdk 0.30's server
        connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v1"], proxy=None,  # type: ignore[list-item]
                open_timeout=10)
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
                 proxy=None, max_queue=4096, open_timeout=10) as ws:
        client = FoxgloveClient(ws)
        assert client.ws.subprotocol == SUBPROTOCOL
        client.until(lambda: client.server_info, 10, "serverInfo")
        assert client.server_info["name"] == f"mcps {ROOM}"

        sim = ["--clock", "sim", "--room", ROOM]
        procs.start("monitor", "monitor", *sim)
        procs.start("pump", "pump", *sim)
        procs.start("controller", "controller", *sim)
        for kind, dev in (("monitor", "monitor1"), ("pump", "pump1"), ("controller", "controller1")):
            wait_alive(session, keys.alive(ROOM, kind, dev), proc=procs.procs[kind])
        procs.start("patient", "patient", *sim, "--patient", "13", "--duration-min", "60")

        topics: dict[str, type[Message]] = {keys.bis(ROOM, "monitor1"): BisMeasurement,
                                            keys.pump_status(ROOM, "pump1"): PumpStatus}
        chans = client.until(lambda: all(client.channel(t) for t in topics) and [client.channel(t) for t in topics],
                             60, "the BIS and pump status channels advertised")
        client.subscribe(*(c["id"] for c in chans))
        validators = {}
        for c, t in zip(chans, topics.values()):
            assert (c["encoding"], c["schemaEncoding"], c["schemaName"]) == ("json", "jsonschema", schema_name(t))
            schema = json.loads(c["schema"])
            assert schema == json_schema(t)  # the project's schema, as written into MCAP
            validators[c["id"]] = Draft202012Validator(schema)

        def enough() -> bool:
            per = {cid: sum(1 for ch, _, _ in client.data if ch == cid) for cid in validators}
            return min(per.values()) >= 30
        client.until(enough, 120, "30 messages on each subscribed channel")
        session.put(keys.bis(ROOM, "monitor9"), bis(0, 1.0).replace(b'"bis":50.0', b'"bis":150.0'))  # refused
        client.until(lambda: ", 1 refused" in procs.log("view"), 20, "the view to count the refused payload")

    for cid, log_ns, payload in client.data:
        msg = json.loads(payload)
        errors = [e.message for e in validators[cid].iter_errors(msg)]
        assert not errors, (msg, errors)
        assert log_ns == case_ns(msg["t_s"]), (log_ns, msg)  # case time, not the wall clock
        assert msg["step"] == round(msg["t_s"])  # lockstep, dt 1 s: step and case time agree
    steps = sorted({json.loads(p)["step"] for _, _, p in client.data})
    assert len(steps) >= 30 and steps[-1] < 3600

    assert procs.stop("view") == 0
    log = procs.log("view")
    assert re.search(r"room fx: sim clock \(told by mcps/fx/\w+/\w+/(info|config)\)", log), log[-2000:]
    assert re.search(r"\d+ messages forwarded on \d+ channels, 1 refused, .*\(closing\)", log), log[-2000:]
    assert "monitor9" not in {c["topic"].split("/")[3] for c in client.channels.values()}


def test_view_live_refuses_what_it_cannot_serve():
    from typer.testing import CliRunner

    from mcps.app.cli import app
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        for args, message in (
                (["--foxglove", "--foxglove-port", str(port)], f"Foxglove server on 127.0.0.1:{port}: FoxgloveError: "
                                                              "Failed to bind port"),
                (["--foxglove", "--foxglove-port", "70000"], "port must be 0..65535, got 70000"),
                (["--foxglove-port", "0"], "--foxglove-port needs --foxglove"),
                (["--foxglove", "--save", "x.rrd"], "--connect-viewer and --save are Rerun's"),
                (["--foxglove", "--room", "a/b"], "invalid room 'a/b'")):
            res = CliRunner().invoke(app, ["view-live", *args])
            assert res.exit_code == 2, (args, res.output)
            assert "error: " in res.output and message in res.output, (args, res.output)


def test_view_live_foxglove_stamps_a_wall_clock_room_with_receive_times(procs, hub):
    room = "fw"
    port = start_view(procs, room)
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
                 proxy=None, max_queue=4096, open_timeout=10) as ws:
        client = FoxgloveClient(ws)
        procs.start("pump", "pump", "--clock", "wall", "--speed", "10", "--room", room)  # a status every 0.1 s
        ch = client.until(lambda: client.channel(keys.pump_status(room, "pump1")), 60, "the pump status channel")
        client.subscribe(ch["id"])
        validator = Draft202012Validator(json.loads(ch["schema"]))
        had: list[int] = []  # when the client had each message (wall clock ns, taken after it was read)

        def ten() -> bool:
            had.extend(time.time_ns() for _ in client.data[len(had):])
            return len(had) >= 10
        client.until(ten, 60, "ten pump status messages")
    for (_, log_ns, payload), had_ns in zip(client.data, had):
        msg = json.loads(payload)
        assert not list(validator.iter_errors(msg))
        assert msg["stamp_us"] * 1000 <= log_ns <= had_ns  # received after it was sent, before the client had it
    assert procs.stop("view") == 0
    assert re.search(r"room fw: wall clock \(told by mcps/fw/pump/pump1/info\)", procs.log("view"))
