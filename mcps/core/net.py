"""Zenoh sessions and the thin node scaffold every device process shares.

Default (embedded): peers on loopback, multicast scouting off, no router. A process started with no
endpoints listens on tcp/127.0.0.1:7447 if it is free, else on a free port while connecting to 7447;
Zenoh's gossip then meshes the peers directly. `--connect/--listen/--mode/--config` follow zenoh's
own examples for deployments across hosts.
"""
from __future__ import annotations

import collections
import dataclasses
import gc
import json
import logging
import signal
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from mcps.core import __version__, keys
from mcps.core.messages import (
    Alarm,
    DeliveryHistory,
    DeviceInfo,
    Message,
    MessageError,
    decode,
    encode,
    join_history,
    schema_versions,
)

log = logging.getLogger("mcps")

DEFAULT_PORT = 7447
CONNECT_WAIT_S = 30.0


class NetError(RuntimeError):
    """A Zenoh configuration or session that cannot be used."""


@dataclass(frozen=True)
class ZenohOptions:
    """How a process joins the Zenoh network (zenoh's usual options)."""

    mode: str | None = None  # None: the config file's mode, else peer
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    multicast: bool = False
    lease_ms: int | None = None
    # Zenoh's low-latency transport (see zenoh_config); off for a session that takes bulk traffic rather
    # than the loop's (the recorder: batching keeps its throughput), its peers then talk to it batched
    low_latency: bool = True

    def __post_init__(self) -> None:
        if self.mode not in (None, "peer", "client", "router"):
            raise NetError(f"unknown zenoh mode {self.mode!r}: use peer, client or router")

    def to_args(self) -> list[str]:
        """Command-line form, to hand the same network to a child process."""
        out = ["--mode", self.mode] if self.mode else []
        for c in self.connect:
            out += ["--connect", c]
        for lst in self.listen:
            out += ["--listen", lst]
        if self.config_file:
            out += ["--config", self.config_file]
        return out


def zenoh_config(opts: ZenohOptions, listen_override: list[str] | None = None) -> zenoh.Config:
    if opts.config_file:
        path = Path(opts.config_file)
        if not path.exists():
            raise NetError(f"zenoh config file not found: {path}")
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as e:
            raise NetError(f"invalid zenoh config {path}: {e}") from None
    else:
        conf = zenoh.Config()
    try:
        if opts.mode or not opts.config_file:
            conf.insert_json5("mode", json.dumps(opts.mode or "peer"))
        if not opts.config_file:
            conf.insert_json5("scouting/multicast/enabled", json.dumps(opts.multicast))
            conf.insert_json5("scouting/delay", "0")
            conf.insert_json5("connect/retry", "{period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2}")
            # Zenoh's low-latency unicast transport: a put is written to the link from the caller's thread,
            # with no batching queue in between. It needs QoS off and does not fragment, hence every message
            # <= 64 KiB (MAX_PAYLOAD_BYTES; histories travel in chunks). A peer or router configured without
            # it negotiates the ordinary transport with us.
            if opts.low_latency:
                conf.insert_json5("transport/unicast/lowlatency", "true")
                conf.insert_json5("transport/unicast/qos/enabled", "false")
        listen = listen_override if listen_override is not None else list(opts.listen)
        if not opts.config_file and listen:
            # Of two listening peers only the one with the greater id dials the other: with the low-latency
            # transport, two peers dialling each other at once sometimes end up with a link that carries
            # nothing (seen here: 1 start in 6 of a 5-process mesh never closed the loop; 0 in 40 with
            # this). A peer that does not listen (e.g. `mcps cmd`) cannot be dialled, so it dials everyone.
            conf.insert_json5("scouting/gossip/autoconnect_strategy",
                              '{peer: {to_router: "always", to_peer: "greater-zid"}}')
        if listen or not opts.config_file:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        if opts.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
        if opts.lease_ms:
            conf.insert_json5("transport/link/tx/lease", str(int(opts.lease_ms)))
    except zenoh.ZError as e:
        raise NetError(f"invalid zenoh option: {e}") from None
    return conf


def open_session(opts: ZenohOptions) -> zenoh.Session:
    """Open a session; with no endpoints given, the embedded loopback default (see module doc)."""
    if opts.connect or opts.listen or opts.config_file or opts.multicast:
        conf = zenoh_config(opts)
        deadline = time.monotonic() + CONNECT_WAIT_S
        while True:
            try:
                return zenoh.open(conf)
            except zenoh.ZError as e:
                # a client whose router is not up yet: retry for a while, then fail clearly
                if "Unable to connect" not in str(e) or time.monotonic() > deadline:
                    raise NetError(f"cannot open zenoh session: {e}") from None
                log.info("waiting for %s", ", ".join(opts.connect))
                time.sleep(0.2)
                conf = zenoh_config(opts)
    hub = f"tcp/127.0.0.1:{DEFAULT_PORT}"
    try:
        return zenoh.open(zenoh_config(opts, [hub]))
    except zenoh.ZError:
        opts2 = dataclasses.replace(opts, connect=(hub,), listen=("tcp/127.0.0.1:0",), config_file=None,
                                    multicast=False)
        return zenoh.open(zenoh_config(opts2))


def replies(session: zenoh.Session, key: str, msg_type: type[Message], timeout_s: float):
    """The valid replies of `msg_type` to a get on `key`, as they come (an invalid one is logged and skipped).

    No consolidation: Zenoh's default keeps one reply per key, and a history comes as several chunks on
    the same key."""
    for r in session.get(key, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None:
            try:
                yield decode(r.ok.payload.to_bytes(), msg_type, key)
            except MessageError as e:
                log.warning("%s", e)


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGINT/SIGTERM set `stop`, so the node closes its session and exits."""
    def handler(signum, frame):  # noqa: ARG001
        stop.set()
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


@dataclass
class Node:
    """One device's presence on Zenoh: session, liveliness token, info queryable, numbered publishers,
    validating subscribers and alarms. Handlers run under one lock, so a node's logic is sequential.

    Sending is not under that lock: a message published by a handler (or a tick) is numbered and queued
    under it, and put on the network once the handler has returned, in publishing order per key, under
    that key's own send lock. A slow put (the low-latency transport writes to the link in the caller's
    thread) then holds up later messages of its own key only, never another handler's logic or keys:
    the pump's answer to a command does not wait for its periodic status to finish sending. The one
    exception is `publish(now=True)`, for the message the loop waits on: it is put at once, still under
    the node's lock."""

    kind: str
    dev_id: str
    room: str
    net: ZenohOptions
    clock: str = "wall"
    dt_s: float = 1.0
    info_fields: dict = field(default_factory=dict)
    await_recorder: bool = False

    def __post_init__(self) -> None:
        keys.info(self.room, self.kind, self.dev_id)  # validates room and id
        self.lock = threading.RLock()
        self.stop = threading.Event()
        self.session = open_session(self.net)
        self._seq: dict[str, int] = {}
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._outbox: dict[str, collections.deque] = {}  # per key: encoded messages not yet put, in seq order
        self._send_locks: dict[str, threading.Lock] = {}
        self._due: list[str] = []  # keys with queued messages, in the order they were first queued
        self._handling = threading.local()  # depth of handler/tick calls on this thread
        self._inflight = 0  # _send calls putting a key's messages right now (close waits for them)
        self._closing = False
        self._idle = threading.Condition(self.lock)
        self._subs: list = []
        self.refused = 0
        self._info_q = self.session.declare_queryable(keys.info(self.room, self.kind, self.dev_id), self._on_info)
        self._token = None
        self.alarms: dict[str, dict] = {}
        if self.kind != "operator":
            from mcps.core.messages import OperatorCommand
            self.subscribe(keys.operator_command(self.room, "*"), OperatorCommand, self._on_ack)

    # -- presence -------------------------------------------------------------------------------
    def announce(self) -> None:
        """Declare the liveliness token (after the subscribers, so peers see a ready device).

        With `await_recorder`, first wait until the room's recorder is visible: its subscription was
        declared before its token, so from then on nothing this node publishes misses the recording.
        """
        if self.await_recorder:
            key = keys.alive(self.room, "recorder", "*")
            deadline = time.monotonic() + 60.0
            while not any(r.ok is not None for r in self.session.liveliness().get(key, timeout=1.0)):
                if time.monotonic() > deadline or self.stop.is_set():
                    raise NetError(f"no recorder visible in room {self.room}")
                time.sleep(0.05)
        # What was built so far (modules, numba's compiled kernels, the cores) lives as long as the process:
        # keep it out of the cyclic garbage collector, which otherwise walks it all again and again (seen
        # here: a fifth of a lockstep monitor's CPU time went to gc). Later garbage is collected as usual.
        gc.collect()
        gc.freeze()
        self._token = self.session.liveliness().declare_token(keys.alive(self.room, self.kind, self.dev_id))

    def info(self) -> DeviceInfo:
        return DeviceInfo(source=self.dev_id, seq=0, stamp_ns=time.time_ns(), kind=self.kind, room=self.room,
                          software_version=__version__, clock=self.clock, dt_s=self.dt_s,
                          schema_versions=schema_versions(), **self.info_fields)

    def _on_info(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, encode(self.info()))

    # -- publishing -----------------------------------------------------------------------------
    def publish(self, key: str, msg_type: type[Message], now: bool = False, **fields) -> Message:
        """Number, stamp and queue a message; it is put when the current handler returns (at once when
        not called from one). `now`: put it (and what was queued before it) at once, still holding the
        node's lock: for the message the loop waits on, sent before the handler builds the rest."""
        with self.lock:
            seq = self._seq.get(key, 0)
            self._seq[key] = seq + 1
            msg = msg_type(source=self.dev_id, seq=seq, stamp_ns=time.time_ns(), **fields)
            if key not in self._pubs:
                self._pubs[key] = self.session.declare_publisher(
                    key, reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK,
                    express=True)
                self._outbox[key] = collections.deque()
                self._send_locks[key] = threading.Lock()
            self._outbox[key].append(encode(msg))
            if key not in self._due:
                self._due.append(key)
        if now or not getattr(self._handling, "depth", 0):
            self._send()
        return msg

    def _send(self) -> None:
        """Put every queued message, key by key in the order the keys were first queued (a handler's
        first message first), each key's in publishing order under that key's send lock."""
        while True:
            with self.lock:
                if not self._due:
                    return
                key = self._due.pop(0)
                self._inflight += 1
            try:
                with self._send_locks[key]:
                    q, pub = self._outbox[key], self._pubs[key]
                    while q:
                        data = q.popleft()
                        try:
                            pub.put(data)
                        except zenoh.ZError as e:
                            if self.session.is_closed():  # closed under us (only after close() timed out)
                                log.warning("session closed: %d message(s) on %s not sent", len(q) + 1, key)
                                return
                            log.error("put on %s failed, message not sent: %s", key, e)  # the rest still go
            finally:
                with self.lock:
                    self._inflight -= 1
                    if self._closing:
                        self._idle.notify_all()

    @contextmanager
    def handling(self):
        """Run a handler: under the node's lock, its messages put after it returns."""
        h = self._handling
        h.depth = getattr(h, "depth", 0) + 1
        try:
            with self.lock:
                yield
        finally:
            h.depth -= 1
            if not h.depth:
                self._send()

    @property
    def received_ns(self) -> int:
        """When the message being handled on this thread had arrived and passed validation (wall clock, ns)."""
        return getattr(self._handling, "received_ns", 0)

    def _handle(self, handler: Callable, *args, foreign_keys_ok: bool = False) -> None:
        """`handler(*args)` as `handling()` runs it (without a generator: the per-sample path); a failing
        handler stops the node rather than kill the zenoh callback thread silently (`foreign_keys_ok`:
        a key that is not one of ours is only logged)."""
        h = self._handling
        depth = getattr(h, "depth", 0)
        h.depth = depth + 1
        try:
            with self.lock:
                if not self.stop.is_set():
                    handler(*args)
        except keys.InvalidKey:
            if not foreign_keys_ok:
                log.exception("handler failed on %s", args[:1])
                self.stop.set()
            else:
                log.warning("ignoring a foreign key in %s", args[:1])
        except Exception:
            log.exception("handler failed on %s", args[:1])
            self.stop.set()
        finally:
            h.depth = depth
            if not depth:
                self._send()

    def raise_alarm(self, alarm_id: str, priority: str, condition: str, text: str, t_s: float,
                    active: bool = True) -> None:
        """Publish an alarm (IEC 60601-1-8 priority); it stays listed until cleared, and can be acknowledged."""
        (log.warning if active else log.info)("alarm %s [%s] %s: %s", alarm_id, priority, condition, text)
        if active:
            self.alarms[alarm_id] = dict(priority=priority, condition=condition, text=text[:2000])
        else:
            self.alarms.pop(alarm_id, None)
        self.publish(keys.alarm(self.room, self.kind, self.dev_id), Alarm, t_s=max(0.0, t_s), alarm_id=alarm_id,
                     priority=priority, condition=condition, text=text[:2000], active=active)

    def _on_ack(self, key: str, op) -> None:
        if op.action == "ack-alarm" and op.alarm_id in self.alarms:
            a = self.alarms[op.alarm_id]
            log.info("alarm %s acknowledged by %s", op.alarm_id, op.source)
            self.publish(keys.alarm(self.room, self.kind, self.dev_id), Alarm, t_s=0.0, alarm_id=op.alarm_id,
                         acknowledged=True, **a)

    # -- subscribing ----------------------------------------------------------------------------
    def subscribe(self, key_expr: str, msg_type: type[Message], handler: Callable[[str, Message], None],
                  remote_only: bool = False) -> None:
        """Decode and validate every sample; a bad one is logged with its key and reason, never handled.

        `remote_only`: not this session's own publications (e.g. a controller watching its peers' states)."""
        def cb(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                msg = decode(sample.payload.to_bytes(), msg_type, key)
            except MessageError as e:
                self.refused += 1
                log.warning("%s", e)
                return
            self._handling.received_ns = time.time_ns()  # arrived and valid (the handler may wait for the lock)
            self._handle(handler, key, msg)
        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        self._subs.append(self.session.declare_subscriber(key_expr, cb, allowed_origin=origin))

    def watch_presence(self, key_expr: str, handler: Callable[[str, bool], None]) -> None:
        """handler(key, alive) for every liveliness token matching key_expr (existing ones too)."""
        def cb(sample: zenoh.Sample) -> None:
            self._handle(handler, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, foreign_keys_ok=True)
        self._subs.append(self.session.liveliness().declare_subscriber(key_expr, cb, history=True))

    def serve(self, key: str, make_reply: Callable[[], Message | list[Message]]) -> None:
        """A queryable answering with a freshly built message, or several (taken under the node's lock)."""
        def cb(query: zenoh.Query) -> None:
            try:
                with self.lock:
                    msgs = make_reply()
                for msg in msgs if isinstance(msgs, list) else [msgs]:
                    query.reply(query.key_expr, encode(msg))
            except Exception:  # answer nothing rather than kill the zenoh thread; the asker times out
                log.exception("queryable %s failed", key)
        self._subs.append(self.session.declare_queryable(key, cb))

    def query(self, key: str, msg_type: type[Message], timeout_s: float = 2.0) -> Message | None:
        """First valid reply of `msg_type` to a get on `key`, or None."""
        for m in self._replies(key, msg_type, timeout_s):
            return m
        return None

    def query_all(self, key: str, msg_type: type[Message], timeout_s: float = 2.0) -> list[Message]:
        """Every valid reply of `msg_type` to a get on `key` (e.g. the chunks of a history)."""
        return list(self._replies(key, msg_type, timeout_s))

    def query_history(self, key: str, timeout_s: float = 2.0) -> DeliveryHistory | None:
        """A pump's whole delivery history, joined from the chunks it answers with (see `join_history`)."""
        chunks = self.query_all(key, DeliveryHistory, timeout_s)
        hist = join_history(chunks)
        if chunks and hist is None:
            log.warning("delivery history on %s came with gaps or overlaps: not used", key)
        return hist

    def _replies(self, key: str, msg_type: type[Message], timeout_s: float):
        return replies(self.session, key, msg_type, timeout_s)

    def query_info(self, room: str, kind: str, dev: str, timeout_s: float = 2.0) -> DeviceInfo | None:
        return self.query(keys.info(room, kind, dev), DeviceInfo, timeout_s)

    # -- life cycle -----------------------------------------------------------------------------
    def run_until_stopped(self, tick: Callable[[], float | None] | None = None) -> None:
        """Block until SIGINT/SIGTERM or self.stop; `tick()` returns seconds to wait before the next call."""
        install_stop_handlers(self.stop)
        wait = 0.1
        while not self.stop.is_set():
            if tick is not None:
                with self.handling():
                    w = tick()
                wait = 0.1 if w is None else max(0.0, w)
            self.stop.wait(wait)

    def close(self) -> None:
        self.stop.set()
        try:
            if not self.session.is_closed():
                self._send()  # what handlers queued last (e.g. a final state) still goes out
                # and what another thread is putting right now (e.g. the last BIS sample), for at most ~2 s
                if self.lock.acquire(timeout=2.0):
                    try:
                        self._closing = True
                        self._idle.wait_for(lambda: not self._inflight and not self._due, timeout=2.0)
                    finally:
                        self.lock.release()
            self.session.close()
        except zenoh.ZError:  # already closed
            pass
