"""A room served to Foxglove as it happens (`mcps view-live --foxglove`): a Zenoh subscriber process
feeding foxglove-sdk's WebSocket server, never part of the loop.

One channel per key (the topic is the Zenoh key, e.g. `mcps/or1/monitor/monitor1/bis`), its schema the
message type's JSON Schema (`mcps.core.messages.json_schema`, the one the recorder writes into MCAP, under
the same name `mcps.<Name>/<version>`), each message the JSON payload exactly as it arrived, forwarded only
once it decodes with `mcps.core.messages.decode` (a refused payload is counted and logged rate-limited).

Log times: in a sim-clock room, case time (the message's `t_s` in ns; a message without `t_s` gets the
latest case time seen in its room, 0 before any), so Foxglove's timeline spans the case as a
`--use-sim-time` recording does; in a wall-clock room, the time the message was received (wall clock, ns).
A room's clock is what its devices say in their `DeviceInfo` (asked when their liveliness token appears,
or published on a `config` key); messages that arrive before any device has told it are held (bounded)
and go out once it is known, or as wall clock when no device has said within `clock_wait_s`.

Bounded everywhere: the Zenoh callbacks only put `(what, key, payload, receive ns)` on an inbox bounded in
items and bytes (a payload is cut one byte past `MAX_PAYLOAD_BYTES`, which the decoder then refuses; a full
inbox drops, counted); at most `max_channels` channels, `max_held` held messages (`max_held_bytes` bytes)
and `max_asked` devices asked for their information, and information queries are paced (`info_per_s`).

foxglove-sdk 0.30.3, as read in the installed package (foxglove/__init__.py, channel.py,
_foxglove_py/*.pyi) and github:foxglove/foxglove-sdk (rust/foxglove/src/websocket/handshake.rs,
rust/foxglove/src/protocol/{common,v1}/ and their encode snapshots), and tried on this machine:
- `foxglove.start_server(*, name, host="127.0.0.1", port=8765, capabilities, ..., context)` returns a
  `WebSocketServer`; `port=0` binds a free port and `server.port` says which; `server.stop()` ends it.
  A port in use raises RuntimeError("FoxgloveError: Failed to bind port: ...").
- `foxglove.Context()`: channels made with `context=ctx` reach only the sinks started with that context
  (the global default context is left alone).
- `foxglove.Channel(topic, *, schema=foxglove.Schema(name=, encoding="jsonschema", data=<bytes>),
  message_encoding="json", context=)`: with a `Schema` object the encoding must be given (a dict schema
  would be refused unless its root says `"type": "object"`); `Channel.log(bytes, log_time=<ns>)` sends the
  bytes as they are with that log time; `Channel.close()` unadvertises it.
- The server accepts only the WebSocket subprotocol `foxglove.sdk.v1` (HTTP 400 for a handshake offering
  only `foxglove.websocket.v1`; the Foxglove app offers both). On it: text `{"op": "serverInfo", ...}`,
  then `{"op": "advertise", "channels": [{"id", "topic", "encoding", "schemaName", "schemaEncoding",
  "schema"}]}` (a jsonschema schema as a string); a client sends `{"op": "subscribe", "subscriptions":
  [{"id", "channelId"}]}` and receives binary messageData frames: opcode 0x01, subscription id (u32 LE),
  log time (u64 LE, ns), payload. Messages logged before a client subscribes are not sent to it.
"""
from __future__ import annotations

import collections
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import foxglove
import zenoh

from mcps.core import keys
from mcps.core.messages import (
    MAX_PAYLOAD_BYTES,
    MAX_RECORDING_CHANNELS,
    MESSAGE_TYPES,
    DeviceInfo,
    Message,
    MessageError,
    decode,
    json_schema,
    schema_name,
)
from mcps.core.net import StopEvent, ZenohOptions, install_stop_handlers, open_session
from mcps.core.ratelimit import RateLimitedLog
from recorder.casetime import own_case_ns
from recorder.view.stream import ViewError

log = logging.getLogger("mcps.view.foxglove")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
SUBPROTOCOL = "foxglove.sdk.v1"  # the only one foxglove-sdk 0.30's server accepts

_TYPES: dict[str, type[Message]] = {t.__name__: t for t in MESSAGE_TYPES}

What = Literal["sample", "alive", "info"]
Item = tuple[What, str, bytes | bool, int]  # what, key, payload (or, for "alive": present), receive ns (wall)
RoomClock = Literal["wall", "sim"]


@dataclass(frozen=True)
class Out:
    """One message for Foxglove: its key (the topic), its type's name, the payload as received, its log time."""

    key: str
    type_name: str
    payload: bytes
    log_ns: int


@dataclass(frozen=True)
class FeedLimits:
    max_channels: int = MAX_RECORDING_CHANNELS  # keys given a channel; a message on any further key is dropped
    max_held: int = 8192                        # messages held while their room's clock is not known yet
    max_held_bytes: int = 16 << 20              # and their payloads' bytes
    max_asked: int = 4096                       # devices asked for their DeviceInfo
    clock_wait_s: float = 3.0                   # how long held messages wait for a device to tell the clock

    def __post_init__(self) -> None:
        if (self.max_channels < 1 or self.max_held < 0 or self.max_held_bytes < 0 or self.max_asked < 0
                or not self.clock_wait_s >= 0):
            raise ViewError("Foxglove view", f"limits must be positive, got {self}")


@dataclass
class _Room:
    clock: RoomClock | None = None
    told_by: str = ""               # the key of the DeviceInfo that told the clock ("" : assumed)
    latest_ns: int = 0              # the latest case time seen in the room (ns)
    held: collections.deque[tuple[str, str, bytes, int, int]] = field(default_factory=collections.deque)
    held_since_ns: int = 0          # receive time of the oldest held message


class Feed:
    """A Foxglove view's decoding, case times and bounds, without Zenoh or Foxglove:
    `handle(items, now_ns) -> (messages to log, devices to ask for their DeviceInfo)`."""

    def __init__(self, limits: FeedLimits = FeedLimits(), monotonic: Callable[[], float] = time.monotonic) -> None:
        self.limits = limits
        self.rooms: dict[str, _Room] = {}
        self.types: dict[str, str] = {}  # key -> type name: the keys with a channel
        self.asked: set[tuple[str, str, str]] = set()
        self.held = 0
        self.held_bytes = 0
        self.received = 0   # decoded
        self.forwarded = 0  # handed out to be logged
        self.refused = 0    # failed to decode
        self.dropped = collections.Counter[str]()  # why messages that decoded were not forwarded
        self.refusals = RateLimitedLog(log, clock=monotonic)

    # -- rooms and clocks ------------------------------------------------------------------------------
    def _room(self, room: str) -> _Room:
        r = self.rooms.get(room)
        if r is None:  # a room is made only for a key that has (or has just been given) a channel
            r = self.rooms[room] = _Room()
        return r

    def _ask(self, room: str, kind: str, dev: str, asks: list[tuple[str, str, str]]) -> None:
        """Ask a device of a room whose clock no device has told yet (once per device, at most max_asked)."""
        r = self.rooms.get(room)
        if (r is not None and r.told_by) or (room, kind, dev) in self.asked or len(self.asked) >= self.limits.max_asked:
            return
        self.asked.add((room, kind, dev))
        asks.append((room, kind, dev))

    def _told(self, key: str, info: DeviceInfo, out: list[Out]) -> None:
        """A device's DeviceInfo: the first one of a room decides its clock (and releases what was held)."""
        room = keys.parse(key)[0]
        r = self.rooms.get(room)
        if r is None:
            if len(self.rooms) >= self.limits.max_channels:
                return
            r = self._room(room)
        if r.told_by:
            if info.clock != r.clock:
                self.refusals("clock conflict", logging.WARNING, "room %s: %s says clock %s; the room is shown in "
                              "%s clock (as %s said first)", room, key, info.clock, r.clock, r.told_by)
            return
        if r.clock is not None and r.clock != info.clock:
            log.warning("room %s: %s says clock %s; shown in it from now on (assumed %s until now)", room, key,
                        info.clock, r.clock)
        r.clock, r.told_by = info.clock, key
        log.info("room %s: %s clock (told by %s): log times are %s", room, r.clock, key,
                 "case time" if r.clock == "sim" else "receive times")
        self._release(r, out)

    def _release(self, r: _Room, out: list[Out]) -> None:
        while r.held:
            key, type_name, payload, recv, case = r.held.popleft()
            self.held -= 1
            self.held_bytes -= len(payload)
            self._emit(Out(key, type_name, payload, case if r.clock == "sim" else recv), out)

    def _emit(self, o: Out, out: list[Out]) -> None:
        out.append(o)
        self.forwarded += 1

    # -- items -----------------------------------------------------------------------------------------
    def handle(self, items: list[Item], now_ns: int) -> tuple[list[Out], list[tuple[str, str, str]]]:
        """One drain of items, in order of receipt; then rooms whose held messages waited `clock_wait_s`
        for a device to tell the clock are taken to be wall clock."""
        out: list[Out] = []
        asks: list[tuple[str, str, str]] = []
        for what, key, payload, recv in items:
            dk = keys.device_key(key)
            if dk is None:
                continue
            room, kind, dev, _ = dk
            if isinstance(payload, bool):  # liveliness
                if payload:
                    self._ask(room, kind, dev, asks)
                continue
            if what == "info":
                try:
                    info = decode(payload, DeviceInfo, key)
                except MessageError as e:
                    self.refusals("invalid info", logging.WARNING, "%s", e)
                    continue
                if isinstance(info, DeviceInfo):
                    self._told(key, info, out)
                continue
            self._sample(key, room, kind, dev, payload, recv, out, asks)
        self._expire(now_ns, out)
        return out, asks

    def _sample(self, key: str, room: str, kind: str, dev: str, payload: bytes, recv: int, out: list[Out],
                asks: list[tuple[str, str, str]]) -> None:
        type_name = self.types.get(key) or keys.message_type_name(key)
        if type_name is None:
            return
        try:
            msg = decode(payload, _TYPES[type_name], key)
        except MessageError as e:
            self.refused += 1
            self.refusals("refused", logging.WARNING, "not forwarded to Foxglove: %s", e)
            return
        self.received += 1
        if key not in self.types:
            if len(self.types) >= self.limits.max_channels:
                self.dropped["channel cap"] += 1
                self.refusals("channel cap", logging.WARNING, "not forwarded to Foxglove: %s would be channel %d "
                              "(at most %d)", key, len(self.types) + 1, self.limits.max_channels)
                return
            self.types[key] = type_name
        r = self._room(room)
        own = own_case_ns(msg)  # (recorder.casetime: the recorder's rule too)
        if own is not None:
            r.latest_ns = max(r.latest_ns, own)
        at_ns = r.latest_ns if own is None else own
        if isinstance(msg, DeviceInfo):  # published on a config key: it tells the clock too
            self._told(key, msg, out)
        if r.clock is not None:
            self._emit(Out(key, type_name, payload, at_ns if r.clock == "sim" else recv), out)
            return
        if self.held >= self.limits.max_held or self.held_bytes + len(payload) > self.limits.max_held_bytes:
            self.dropped["held"] += 1
            self.refusals("held", logging.WARNING, "not forwarded to Foxglove: %d messages (%d bytes) already wait "
                          "for their room's clock (%s)", self.held, self.held_bytes, key)
            return
        if not r.held:
            r.held_since_ns = recv
        r.held.append((key, type_name, payload, recv, at_ns))
        self.held += 1
        self.held_bytes += len(payload)
        self._ask(room, kind, dev, asks)

    def _expire(self, now_ns: int, out: list[Out]) -> None:
        for room, r in self.rooms.items():
            if r.clock is None and r.held and now_ns - r.held_since_ns >= self.limits.clock_wait_s * 1e9:
                r.clock = "wall"
                log.warning("room %s: no device told its clock within %.1f s: shown in wall clock (receive times) "
                            "until one does", room, self.limits.clock_wait_s)
                self._release(r, out)

    def counts(self) -> str:
        dropped = ", ".join(f"{n} {why}" for why, n in sorted(self.dropped.items())) or "none"
        return (f"{self.forwarded} messages forwarded on {len(self.types)} channels, {self.refused} refused, "
                f"{self.held} waiting for their room's clock, dropped: {dropped}")


class Inbox:
    """What the Zenoh callbacks hand to the main thread, bounded in items and in payload bytes (an item
    beyond either bound is dropped and counted). Thread-safe."""

    def __init__(self, max_items: int, max_bytes: int) -> None:
        self.max_items, self.max_bytes = max_items, max_bytes
        self._items: list[Item] = []
        self._bytes = 0
        self._lock = threading.Lock()
        self.dropped = 0

    def put(self, item: Item) -> bool:
        n = len(item[2]) if isinstance(item[2], bytes) else 0
        with self._lock:
            if len(self._items) >= self.max_items or self._bytes + n > self.max_bytes:
                self.dropped += 1
                return False
            self._items.append(item)
            self._bytes += n
            return True

    def take(self) -> list[Item]:
        """Every item put since the last take, in order."""
        with self._lock:
            items, self._items, self._bytes = self._items, [], 0
        return items


@dataclass(frozen=True)
class FoxgloveViewConfig:
    room: str = "or1"               # '*': every room (each key names its room)
    net: ZenohOptions = field(default_factory=ZenohOptions)
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT        # 0: a free port (FoxgloveView.port says which)
    limits: FeedLimits = field(default_factory=FeedLimits)
    inbox_max: int = 16_384         # items waiting for the main thread; beyond, dropped (counted)
    inbox_max_bytes: int = 64 << 20  # and their payloads' bytes
    info_per_s: float = 20.0        # DeviceInfo queries at most this often
    info_timeout_s: float = 1.0
    drain_s: float = 0.05           # the inbox is drained and forwarded this often
    report_s: float = 1.0           # INFO log of the counts this often (when they changed)

    def __post_init__(self) -> None:
        keys.room_all(self.room)  # validates the room
        if not 0 <= self.port <= 65535:
            raise ViewError("Foxglove view", f"port must be 0..65535, got {self.port}")
        if self.inbox_max < 1 or self.inbox_max_bytes < 1 or not self.info_per_s > 0 or not self.drain_s > 0:
            raise ViewError("Foxglove view", "inbox_max, inbox_max_bytes, info_per_s and drain_s must be positive")


class FoxgloveView:
    """A Zenoh subscriber process serving a room to Foxglove over foxglove-sdk's WebSocket server."""

    def __init__(self, cfg: FoxgloveViewConfig) -> None:
        self.cfg = cfg
        self.feed = Feed(cfg.limits)
        self.inbox = Inbox(cfg.inbox_max, cfg.inbox_max_bytes)
        self.stop = StopEvent()
        self.ctx = foxglove.Context()
        self.channels: dict[str, foxglove.Channel] = {}
        self._schemas: dict[str, foxglove.Schema] = {}
        self._pending_asks: collections.deque[tuple[str, str, str]] = collections.deque(maxlen=cfg.limits.max_asked or 1)
        self._ask_budget, self._ask_at = 1.0, time.monotonic()
        try:
            self.server = foxglove.start_server(name=f"mcps {cfg.room}", host=cfg.host, port=cfg.port, context=self.ctx)
        except RuntimeError as e:  # foxglove-sdk: "FoxgloveError: Failed to bind port: ..."
            raise ViewError(f"Foxglove server on {cfg.host}:{cfg.port}", str(e)) from None
        try:
            self.session = open_session(cfg.net)
        except BaseException:
            self.server.stop()
            raise
        self._subs = [
            self.session.declare_subscriber(keys.room_all(cfg.room), self._on_sample),
            self.session.liveliness().declare_subscriber(keys.any_alive(cfg.room), self._on_alive, history=True),
        ]
        log.info("view-live --foxglove: %s served on %s", keys.room_all(cfg.room), self.url)

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.cfg.host}:{self.port}"

    # -- Zenoh callbacks: enqueue only -------------------------------------------------------------------
    def _on_sample(self, s: zenoh.Sample) -> None:
        self.inbox.put(("sample", str(s.key_expr), s.payload.to_bytes()[:MAX_PAYLOAD_BYTES + 1], time.time_ns()))

    def _on_alive(self, s: zenoh.Sample) -> None:
        self.inbox.put(("alive", str(s.key_expr), s.kind == zenoh.SampleKind.PUT, time.time_ns()))

    def _on_reply(self, r: zenoh.Reply) -> None:
        if r.ok is not None:
            self.inbox.put(("info", str(r.ok.key_expr), r.ok.payload.to_bytes()[:MAX_PAYLOAD_BYTES + 1], time.time_ns()))

    # -- the main thread ----------------------------------------------------------------------------------
    def _channel(self, key: str, type_name: str) -> foxglove.Channel:
        ch = self.channels.get(key)
        if ch is None:
            schema = self._schemas.get(type_name)
            if schema is None:
                t = _TYPES[type_name]
                schema = self._schemas[type_name] = foxglove.Schema(
                    name=schema_name(t), encoding="jsonschema", data=json.dumps(json_schema(t)).encode())
            ch = self.channels[key] = foxglove.Channel(key, schema=schema, message_encoding="json", context=self.ctx,
                                                       metadata={"type": type_name})
        return ch

    def _ask_infos(self, asks: list[tuple[str, str, str]]) -> None:
        self._pending_asks.extend(asks)
        now = time.monotonic()
        self._ask_budget = min(self.cfg.info_per_s, self._ask_budget + (now - self._ask_at) * self.cfg.info_per_s)
        self._ask_at = now
        while self._pending_asks and self._ask_budget >= 1.0:
            room, kind, dev = self._pending_asks.popleft()
            self._ask_budget -= 1.0
            key = keys.info(room, kind, dev)
            try:
                self.session.get(key, self._on_reply, timeout=self.cfg.info_timeout_s)
            except zenoh.ZError as e:
                self.feed.refusals("info query", logging.WARNING, "could not ask %s for its information: %s", key, e)

    def drain(self) -> int:
        """Forward what has arrived; the number of items taken from the inbox."""
        items = self.inbox.take()
        out, asks = self.feed.handle(items, time.time_ns())
        for o in out:
            self._channel(o.key, o.type_name).log(o.payload, log_time=o.log_ns)
        if asks or self._pending_asks:
            self._ask_infos(asks)
        return len(items)

    def _counts(self) -> str:
        return f"{self.feed.counts()}, {self.inbox.dropped} lost to a full inbox"

    def run(self) -> None:
        """Until SIGINT/SIGTERM (or `self.stop`): drain, forward, and report the counts now and then."""
        install_stop_handlers(self.stop)
        reported, last_report = "", time.monotonic()
        try:
            while not self.stop.is_set():
                self.drain()
                now = time.monotonic()
                if now - last_report >= self.cfg.report_s and self._counts() != reported:
                    reported, last_report = self._counts(), now
                    log.info("view-live --foxglove: %s", reported)
                self.stop.wait(self.cfg.drain_s)
        finally:
            self.close()

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except zenoh.ZError:  # undeclaring after the session closed
                pass
        self._subs = []
        self.drain()
        log.info("view-live --foxglove: %s (closing)", self._counts())
        for ch in self.channels.values():
            ch.close()
        self.server.stop()
        self.session.close()


def main_foxglove(cfg: FoxgloveViewConfig, announce: Callable[[str], Any] = print) -> None:
    """Serve the room until stopped; `announce` is told the server's URL once it listens."""
    view = FoxgloveView(cfg)
    announce(f"Foxglove: {view.url} (Open connection -> Foxglove WebSocket)")
    view.run()
