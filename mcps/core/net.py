"""Zenoh sessions and the thin node scaffold every device process shares.

Default (embedded): peers on loopback, multicast scouting off, no router. A process started with no
endpoints listens on tcp/127.0.0.1:7447 if it is free, else on a free port while connecting to 7447;
Zenoh's gossip then meshes the peers directly. `--connect/--listen/--mode/--config` and
`--cfg KEY:VALUE` follow zenoh's own examples for deployments across hosts (`ZenohOptions`; the
command line's one option group is `mcps.app.cli_options.zenoh_options`).
"""
from __future__ import annotations

import collections
import contextlib
import gc
import json
import logging
import os
import re
import select
import signal
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import Any, TypeVar, cast

import zenoh

from mcps.core import __version__, keys
from mcps.core.errors import McpsError
from mcps.core.messages import (
    Alarm,
    DeliveryHistory,
    DeviceInfo,
    Message,
    MessageError,
    OperatorCommand,
    decode,
    encode,
    join_history,
    now_us,
    schema_versions,
)
from mcps.core.ratelimit import RateLimitedLog
from mcps.core.signing import Verifier

log = logging.getLogger("mcps")
M = TypeVar("M", bound=Message)

DEFAULT_PORT = 7447
CONNECT_WAIT_S = 30.0
DEFAULT_DT_S = 1.0  # the system's sample period (s): what every device steps and announces unless told otherwise
DEFAULT_OPERATORS = ("operator1",)  # who may acknowledge a node's alarms unless told otherwise
ZENOH_MODES = ("peer", "client", "router")
# The largest message Zenoh reassembles for us (transport/link/rx/max_message_size). Every message of the
# system is <= 64 KiB (MAX_PAYLOAD_BYTES); Zenoh's own default is 1 GiB, which lets one peer make any
# process buffer a gigabyte before the decoder can refuse it. A larger message is dropped by Zenoh.
MAX_MESSAGE_BYTES = 1 << 20
ZENOH_DEFAULT_MAX_MESSAGE_BYTES = 1 << 30
MAX_MESSAGE_KEY = "transport/link/rx/max_message_size"


class NetError(McpsError, RuntimeError):
    """A Zenoh configuration or session that cannot be used."""


class EndpointUnreachable(NetError):
    """A session (a client's) that could not connect to any of its endpoints within its wait."""


class ZenohConfigError(NetError, ValueError):
    """A `--cfg KEY:VALUE` entry that is malformed or that Zenoh's configuration refuses."""

    def __init__(self, entry: str, reason: str) -> None:
        self.entry, self.reason = entry, reason
        super().__init__(f"invalid zenoh option --cfg {entry!r}: {reason}")


class UndeclaredQueryable(McpsError, ValueError):
    """A queryable a node may not serve: not on its own key space, or not listed in `keys.QUERYABLES`."""

    def __init__(self, key: str, kind: str, why: str) -> None:
        self.key, self.kind = key, kind
        super().__init__(f"a {kind} node cannot serve {key}: {why}")


def zenoh_reason(e: Exception) -> str:
    """Zenoh's error text without its Rust wrapping (`Str("unknown key") at .../config.rs:86.` -> `unknown key`)."""
    text = re.sub(r"\s+at \S+\.rs:\d+\.?\s*$", "", str(e))
    m = re.search(r'(?:Str\(|msg: )"((?:[^"\\]|\\.)*)"', text)
    return " ".join((m.group(1) if m else text).replace("\\n", " ").split())


def parse_cfg(entries: Iterable[str]) -> tuple[tuple[str, str], ...]:
    """`KEY:VALUE` strings (zenoh's examples' `--cfg`; VALUE is JSON5) -> (key, value) pairs."""
    out = []
    for entry in entries:
        key, sep, value = entry.partition(":")
        if not sep or not key.strip() or not value.strip():
            raise ZenohConfigError(entry, "use KEY:VALUE with a JSON5 value, e.g. transport/link/tx/lease:1000")
        out.append((key.strip(), value.strip()))
    return tuple(out)


@dataclass(frozen=True, kw_only=True)
class ZenohOptions:
    """How a process joins the Zenoh network: zenoh's usual options, checked when built.

    `cfg`: (key, JSON5 value) pairs inserted into the configuration last, over everything else, as
    zenoh-python's examples' `--cfg KEY:VALUE` (e.g. `transport/link/tx/lease:1000`)."""

    mode: str | None = None  # None: the config file's mode, else peer
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    cfg: tuple[tuple[str, str], ...] = ()
    # Zenoh's low-latency transport (see zenoh_config); off for a session that takes bulk traffic rather
    # than the loop's (the recorder: batching keeps its throughput), its peers then talk to it batched.
    # Chosen by the process, not by its user: no command-line form.
    low_latency: bool = True

    def __post_init__(self) -> None:
        if self.mode not in (None, *ZENOH_MODES):
            raise NetError(f"unknown zenoh mode {self.mode!r}: use peer, client or router")
        if self.config_file and not Path(self.config_file).exists():
            raise NetError(f"zenoh config file not found: {self.config_file}")
        probe = zenoh.Config()
        for key, value in self.cfg:
            try:
                probe.insert_json5(key, value)
            except zenoh.ZError as e:
                raise ZenohConfigError(f"{key}:{value}", zenoh_reason(e)) from None

    @classmethod
    def from_cli(cls, *, mode: str | None = None, connect: Iterable[str] = (), listen: Iterable[str] = (),
                 config_file: str | None = None, cfg: Iterable[str] = ()) -> ZenohOptions:
        """The options as the command line gives them (`--cfg` entries as `KEY:VALUE` strings)."""
        return cls(mode=mode, connect=tuple(connect), listen=tuple(listen), config_file=config_file,
                   cfg=parse_cfg(cfg))

    def to_args(self) -> list[str]:
        """Command-line form, to hand the same network to a child process (`from_cli` reads it back)."""
        out = ["--mode", self.mode] if self.mode else []
        for c in self.connect:
            out += ["--connect", c]
        for lst in self.listen:
            out += ["--listen", lst]
        if self.config_file:
            out += ["--config", self.config_file]
        for key, value in self.cfg:
            out += ["--cfg", f"{key}:{value}"]
        return out


# What a router lets each client put into a room per second, per signal (Zenoh's ingress downsampling; a router
# keeps one limit per client link and rule, so one flooding client does not slow anyone else's traffic):
# the signals a device, controller or operator sends into the loop. Alarms, configurations and the pump's
# answers are not limited (a burst of them is legitimate; none of them drives the pump).
INGRESS_LIMITED = (("monitor", "bis"), ("pump", "command"), ("operator", "command"), ("controller", "state"),
                   ("patient", "state"))
DEFAULT_INGRESS_LIMIT_HZ = 50.0  # wall-clock rooms: one sample per second at --speed 1, 10 per second at 10


def ingress_limits(hz: float) -> list[dict[str, Any]]:
    """The `downsampling` section of a router's Zenoh configuration that limits every client to `hz` puts a
    second on each signal of INGRESS_LIMITED (a put closer than 1/hz to the last one passed is dropped).
    Not for lockstep through a router, which runs thousands of steps a second."""
    return [{"id": "mcps-ingress-limit", "flows": ["ingress"], "messages": ["put"],
             "rules": [{"key_expr": f"{keys.PREFIX}/*/{kind}/*/{signal}", "freq": float(hz)}
                       for kind, signal in INGRESS_LIMITED]}]


def zenoh_config(opts: ZenohOptions, listen_override: list[str] | None = None) -> zenoh.Config:
    """The session configuration of `opts` (the embedded loopback defaults unless a config file is given).

    The largest message Zenoh reassembles is MAX_MESSAGE_BYTES in every configuration, a config file's
    too, unless the file sets its own (any value other than Zenoh's 1 GiB default) or a `--cfg` entry does."""
    if opts.config_file:
        path = Path(opts.config_file)
        if not path.exists():
            raise NetError(f"zenoh config file not found: {path}")
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as e:
            raise NetError(f"invalid zenoh config {path}: {zenoh_reason(e)}") from None
    else:
        conf = zenoh.Config()
    try:
        if json.loads(conf.get_json(MAX_MESSAGE_KEY)) == ZENOH_DEFAULT_MAX_MESSAGE_BYTES:
            conf.insert_json5(MAX_MESSAGE_KEY, str(MAX_MESSAGE_BYTES))
        if opts.mode or not opts.config_file:
            conf.insert_json5("mode", json.dumps(opts.mode or "peer"))
        if not opts.config_file:
            conf.insert_json5("scouting/multicast/enabled", "false")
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
    except zenoh.ZError as e:
        raise NetError(f"invalid zenoh option: {zenoh_reason(e)}") from None
    for key, value in opts.cfg:  # the user's own entries, over everything above
        try:
            conf.insert_json5(key, value)
        except zenoh.ZError as e:
            raise ZenohConfigError(f"{key}:{value}", zenoh_reason(e)) from None
    return conf


def open_session(opts: ZenohOptions, connect_wait_s: float = CONNECT_WAIT_S) -> zenoh.Session:
    """Open a session; with no endpoints given, the embedded loopback default (see module doc). A client
    whose endpoints do not answer is retried for `connect_wait_s` (then EndpointUnreachable)."""
    if opts.connect or opts.listen or opts.config_file:
        conf = zenoh_config(opts)
        deadline = time.monotonic() + connect_wait_s
        while True:
            try:
                return zenoh.open(conf)
            except zenoh.ZError as e:
                # a client whose router is not up yet: retry for a while, then fail clearly
                if "Unable to connect" not in str(e):
                    raise NetError(f"cannot open zenoh session: {zenoh_reason(e)}") from None
                if time.monotonic() > deadline:
                    raise EndpointUnreachable(f"cannot open zenoh session: {zenoh_reason(e)}") from None
                log.info("waiting for %s", ", ".join(opts.connect))
                time.sleep(0.2)
                conf = zenoh_config(opts)
    hub = f"tcp/127.0.0.1:{DEFAULT_PORT}"
    try:
        return zenoh.open(zenoh_config(opts, [hub]))
    except zenoh.ZError:  # 7447 is taken: the first process listens there, the others connect to it
        try:
            return zenoh.open(zenoh_config(replace(opts, connect=(hub,), listen=("tcp/127.0.0.1:0",))))
        except zenoh.ZError as e:
            raise NetError(f"cannot open zenoh session: {zenoh_reason(e)}") from None


_refused_replies = RateLimitedLog(log)  # invalid replies to gets, whoever sends them: bounded lines


def token_seen(session: zenoh.Session, key: str, deadline_monotonic: float,
               stop: threading.Event | None = None) -> bool:
    """Wait until a liveliness token on `key` is known to `session`, or the deadline (or `stop`): a liveliness
    subscriber with history, polled, so that the wait ends at this deadline, not at the end of a get's
    replies (the one wait of `mcps cmd`, `mcps check`, a device awaiting the recorder, a patient its pump)."""
    sub = session.liveliness().declare_subscriber(key, history=True)
    try:
        while not (stop is not None and stop.is_set()):
            sample = sub.try_recv()
            if sample is not None and sample.kind == zenoh.SampleKind.PUT:
                return True
            if sample is None:
                if time.monotonic() > deadline_monotonic:
                    return False
                time.sleep(0.02)
        return False
    finally:
        sub.undeclare()


def matched(pub: zenoh.Publisher, deadline_monotonic: float) -> bool:
    """Wait until `pub` matches a subscriber this session has been told of, or the deadline: a fresh session
    drops, without an error, a put made before it has heard of any subscriber."""
    while not pub.matching_status.matching:  # type: ignore[attr-defined]  # (the stub says bool; it is a MatchingStatus)
        if time.monotonic() > deadline_monotonic:
            return False
        time.sleep(0.01)
    return True


def replies(session: zenoh.Session, key: str, msg_type: type[M], timeout_s: float,
            refused: list[str] | None = None) -> Iterator[M]:
    """The valid replies of `msg_type` to a get on `key`, as they come (an invalid one is logged, rate-limited,
    and skipped; its reason appended to `refused` when given).

    No consolidation: Zenoh's default keeps one reply per key, and a history comes as several chunks on
    the same key."""
    for r in session.get(key, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None:
            try:
                yield cast(M, decode(r.ok.payload.to_bytes(), msg_type, key))  # decode checked its type
            except MessageError as e:
                _refused_replies(f"reply to {key}", logging.WARNING, "%s", e)
                if refused is not None:
                    refused.append(e.reason)


class StopEvent(threading.Event):
    """A stop flag that a signal handler may set: `set` takes no lock. Python runs a handler in the main
    thread between any two bytecodes, also while that thread holds a threading.Event's own lock inside
    `wait()`; a handler setting such an Event then waits for that lock for ever. Here the flag is a plain
    attribute and waiters sleep in `select` on a pipe that `set` writes one byte to (never read, so every
    waiter, in any thread, wakes). Once set it stays set."""

    def __init__(self) -> None:
        super().__init__()
        self._stopped = False
        self._r, self._w = os.pipe()
        os.set_blocking(self._w, False)
        weakref.finalize(self, _close_fds, self._r, self._w)

    def set(self) -> None:
        if not self._stopped:
            self._stopped = True
            with contextlib.suppress(OSError):
                os.write(self._w, b"\0")

    def is_set(self) -> bool:
        return self._stopped

    def wait(self, timeout: float | None = None) -> bool:
        if not self._stopped:
            select.select([self._r], [], [], timeout)  # restarted after a handler that returns (PEP 475)
        return self._stopped

    def clear(self) -> None:
        raise NetError("a stop event stays set")


def _close_fds(*fds: int) -> None:
    for fd in fds:
        with contextlib.suppress(OSError):
            os.close(fd)


def install_stop_handlers(stop: StopEvent) -> None:
    """SIGINT/SIGTERM set `stop`, so the node closes its session and exits."""
    def handler(signum, frame):  # noqa: ARG001
        stop.set()
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


# DeviceInfo fields a node fills in itself; a device adds others (a pump's drug and limits) through `fields`
_MANAGED_INFO = frozenset({"source", "seq", "stamp_us", "kind", "room", "software_version", "clock", "dt_s",
                           "schema_versions", "detail"})


RECORDER_WAIT_S, RECORDER_WARN_S = 60.0, 5.0  # --await-recorder: give up after, say so after


class Node:
    """One device's presence on Zenoh: session, liveliness token, info queryable, numbered publishers,
    validating subscribers, queryables and alarms. Handlers run under one lock, so a node's logic is
    sequential. A context manager: `with Node(...) as node:` closes its session on the way out.

    Who it is: `kind`, `dev_id`, `room`; `net` how it joins the network. What it tells others in its
    DeviceInfo: `clock`, `dt_s`, device `fields` (e.g. a pump's drug, concentration and limits) and
    `detail` (free key/value strings, e.g. a patient's demographics; changed later with `set_detail`).
    `await_recorder`: `announce` first waits until the room's recorder is visible.

    Sending is not under the lock: a message published by a handler (or a tick) is numbered and queued
    under it, and put on the network once the handler has returned, in publishing order per key, under
    that key's own send lock. A slow put (the low-latency transport writes to the link in the caller's
    thread) then holds up later messages of its own key only, never another handler's logic or keys:
    the pump's answer to a command does not wait for its periodic status to finish sending. The one
    exception is `publish(now=True)`, for the message the loop waits on: it is put at once, still under
    the node's lock."""

    def __init__(self, kind: str, dev_id: str, room: str = keys.DEFAULT_ROOM, net: ZenohOptions | None = None, *,
                 clock: str = "wall", dt_s: float = DEFAULT_DT_S, fields: Mapping[str, object] | None = None,
                 detail: Mapping[str, str] | None = None, await_recorder: bool = False,
                 operators: Sequence[str] = DEFAULT_OPERATORS, verifier: Verifier | None = None) -> None:
        self.kind, self.dev_id, self.room = kind, dev_id, room
        self.operators, self.verifier = frozenset(operators), verifier  # who may acknowledge this node's alarms
        self.net = net if net is not None else ZenohOptions()
        self.clock, self.dt_s = clock, dt_s
        self.await_recorder = await_recorder
        unknown = set(fields or ()) - (set(DeviceInfo.__struct_fields__) - _MANAGED_INFO)
        if unknown:
            raise NetError(f"not device information fields of a {kind}: {', '.join(sorted(unknown))}")
        self._fields = dict(fields or {})
        keys.info(self.room, self.kind, self.dev_id)  # validates room and id
        self.lock = threading.RLock()
        self._detail: dict[str, str] = {}
        self.set_detail(detail or {})
        self.stop = StopEvent()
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
        self._served: list[str] = []  # keys of the queryables this node declared, in order
        self.refused = 0  # samples not handled: not on a key of ours, or not a valid message
        # refusals of what the network sent, logged at most once per reason (subscription) per 10 s
        self.refusals = RateLimitedLog(log)
        self._token: zenoh.LivelinessToken | None = None
        self.alarms: dict[str, dict] = {}
        self.acknowledged: set[str] = set()  # active alarms acknowledged (a repeated ack is not published again)
        with self.closing_on_error():
            self.serve(keys.info(self.room, self.kind, self.dev_id), self.info, locked=False)
            if self.kind != "operator":
                self.subscribe(keys.operator_command(self.room, "*"), OperatorCommand, self._on_ack)

    # -- life cycle -----------------------------------------------------------------------------
    def __enter__(self) -> Node:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    @contextlib.contextmanager
    def closing_on_error(self) -> Iterator[Node]:
        """Close the node if what is being built on it fails: a session left open keeps the process alive."""
        try:
            yield self
        except BaseException:
            self.close()
            raise

    # -- presence -------------------------------------------------------------------------------
    def announce(self) -> None:
        """Declare the liveliness token (after the subscribers, so peers see a ready device).

        With `await_recorder`, first wait until the room's recorder is visible: its subscription was
        declared before its token, so from then on nothing this node publishes misses the recording.
        """
        if self.await_recorder:
            key = keys.alive(self.room, "recorder", "*")
            start = time.monotonic()
            if not token_seen(self.session, key, start + RECORDER_WARN_S, self.stop):
                if not self.stop.is_set():  # a device that waits says what for
                    log.warning("no recorder visible in room %s yet: waiting up to %g s before starting (peers "
                                "this session is linked to: %d)", self.room, RECORDER_WAIT_S,
                                len(list(self.session.info.peers_zid())))
                if not token_seen(self.session, key, start + RECORDER_WAIT_S, self.stop):
                    raise NetError(f"no recorder visible in room {self.room} within {RECORDER_WAIT_S:g} s")
        # What was built so far (modules, numba's compiled kernels, the cores) lives as long as the process:
        # keep it out of the cyclic garbage collector, which otherwise walks it all again and again (seen
        # here: a fifth of a lockstep monitor's CPU time went to gc). Later garbage is collected as usual.
        gc.collect()
        gc.freeze()
        self._token = self.session.liveliness().declare_token(keys.alive(self.room, self.kind, self.dev_id))

    @property
    def detail(self) -> Mapping[str, str]:
        """The device detail its DeviceInfo carries now (read-only; change it with `set_detail`)."""
        return MappingProxyType(self._detail)

    def has_detail(self, name: str) -> bool:
        """Whether the device detail names `name` (what `name in node.detail` says, without building a view)."""
        return name in self._detail

    def set_detail(self, items: Mapping[str, str] | None = None, /, *, replace: bool = False, **more: str) -> None:
        """Add (or with `replace`, set exactly) the detail strings of the device's DeviceInfo."""
        new = {**(items or {}), **more}
        bad = [k for k, v in new.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise NetError(f"device detail is text: {', '.join(map(repr, bad))} not a string")
        self._detail = new if replace else {**self._detail, **new}  # swapped whole: `info` reads it unlocked

    @property
    def queryables(self) -> tuple[str, ...]:
        """Keys of the queryables this node declared (its info first)."""
        return tuple(self._served)

    def info(self) -> DeviceInfo:
        fields: dict[str, Any] = dict(kind=self.kind, room=self.room, software_version=__version__, clock=self.clock,
                                      dt_s=self.dt_s, schema_versions=schema_versions(), detail=dict(self._detail),
                                      **self._fields)
        return DeviceInfo(source=self.dev_id, seq=0, stamp_us=now_us(), **fields)

    # -- publishing -----------------------------------------------------------------------------
    def publish(self, key: str, msg_type: type[Message], now: bool = False, **fields) -> Message:
        """Number, stamp and queue a message; it is put when the current handler returns (at once when
        not called from one). `now`: put it (and what was queued before it) at once, still holding the
        node's lock: for the message the loop waits on, sent before the handler builds the rest."""
        with self.lock:
            seq = self._seq.get(key, 0)
            self._seq[key] = seq + 1
            msg = msg_type(source=self.dev_id, seq=seq, stamp_us=now_us(), **fields)
            queue = self._outbox.get(key)
            if queue is None:
                self._pubs[key] = self.session.declare_publisher(
                    key, reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK,
                    express=True)
                queue = self._outbox[key] = collections.deque()
                self._send_locks[key] = threading.Lock()
            queue.append(encode(msg))
            if key not in self._due:
                self._due.append(key)
        if now or not getattr(self._handling, "depth", 0):
            self._send()
        return msg

    def next_seq(self, key: str) -> int:
        """The sequence number the next message published on `key` will carry (0: none published yet)."""
        with self.lock:
            return self._seq.get(key, 0)

    def _send(self) -> None:
        """Put every queued message, key by key in the order the keys were first queued (a handler's
        first message first), each key's in publishing order under that key's send lock."""
        while self._due:  # read without the lock: whoever queues after this look puts its own (publish, handlers)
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

    @contextlib.contextmanager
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
    def received_us(self) -> int:
        """When the message being handled on this thread had arrived and passed validation (wall clock, us
        since the Unix epoch, as a stamp)."""
        return getattr(self._handling, "received_us", 0)

    def _handle(self, handler: Callable, *args) -> None:
        """`handler(*args)` as `handling()` runs it (without a generator: the per-sample path); a failing
        handler stops the node rather than kill the zenoh callback thread silently. Handlers only ever see
        keys of ours (`subscribe` and `watch_presence` refuse the others), so a failing handler is a bug of
        ours: the node goes to its safe state."""
        h = self._handling
        depth = getattr(h, "depth", 0)
        h.depth = depth + 1
        try:
            with self.lock:
                if not self.stop.is_set():
                    handler(*args)
        except Exception:
            log.exception("handler failed on %s", args[:1])
            self.stop.set()
        finally:
            h.depth = depth
            if not depth:
                self._send()

    def raise_alarm(self, alarm_id: str, priority: str, condition: str, text: str, t_s: float,
                    active: bool = True, count: int = 1) -> None:
        """Publish an alarm (IEC 60601-1-8 priority); it stays listed until cleared, and can be acknowledged.
        `count`: occurrences of the condition while active (a latched alarm is published when raised and
        cleared, not at every occurrence)."""
        (log.warning if active else log.info)("alarm %s [%s] %s: %s", alarm_id, priority, condition, text)
        if active:
            self.alarms[alarm_id] = dict(priority=priority, condition=condition, text=text[:2000], count=count)
        else:
            self.alarms.pop(alarm_id, None)
        self.acknowledged.discard(alarm_id)  # raised again (or ended): a new acknowledgement is due
        self.publish(keys.alarm(self.room, self.kind, self.dev_id), Alarm, t_s=max(0.0, t_s), alarm_id=alarm_id,
                     priority=priority, condition=condition, text=text[:2000], active=active, count=count)

    def _on_ack(self, key: str, op: OperatorCommand) -> None:
        """An operator's acknowledgement of one of this node's active alarms: published once per alarm raised.
        Taken only from a configured operator (`operators`) on its own key and, with a `verifier`, only signed
        by that operator; anything else is refused and logged rate-limited, so a flood of acks costs neither
        publications nor log lines."""
        if op.action != "ack-alarm":
            return
        why = ""
        if op.source not in self.operators:
            why = f"{op.source!r} is not an operator of this node"
        elif keys.parse(key)[2] != op.source:
            why = f"sent by {op.source!r} on another's key ({key})"
        elif self.verifier is not None:
            why = self.verifier.verify(op) or ""
        if why:
            self.refusals("ack refused", logging.WARNING, "ignoring an alarm acknowledgement: %s", why)
            return
        if op.alarm_id not in self.alarms or op.alarm_id in self.acknowledged:
            return  # not active here, or acknowledged already
        self.acknowledged.add(op.alarm_id)
        a = self.alarms[op.alarm_id]
        log.info("alarm %s acknowledged by %s", op.alarm_id, op.source)
        self.publish(keys.alarm(self.room, self.kind, self.dev_id), Alarm, t_s=0.0, alarm_id=op.alarm_id,
                     acknowledged=True, **a)

    # -- subscribing ----------------------------------------------------------------------------
    def subscribe(self, key_expr: str, msg_type: type[M], handler: Callable[[str, M], None],
                  remote_only: bool = False,
                  on_refused: Callable[[str, bytes, MessageError], None] | None = None) -> None:
        """Decode and validate every sample; a bad one is logged with its key and reason, never handled.

        A sample on a key that is not a concrete key of ours (a wildcard such as `mcps/**`, another shape, an
        invalid id) is refused the same way: no handler ever sees it. Refusals are counted (`refused`) and
        logged at most once per subscription and reason per 10 s (`refusals`).

        `remote_only`: not this session's own publications (e.g. a controller watching its peers' states).
        `on_refused(key, payload, error)`: also told of every sample on a key of ours that failed to decode,
        under the node's lock like a handler (e.g. the pump answers a command it could not read)."""
        device_key, handling = keys.device_key, self._handling

        def cb(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            if device_key(key) is None:
                self.refused += 1
                self.refusals(f"foreign key on {key_expr}", logging.WARNING,
                              "ignoring a sample on %r (subscribed to %s): not a key of this system", key[:200],
                              key_expr)
                return
            payload = sample.payload.to_bytes()
            try:
                msg = decode(payload, msg_type, key)
            except MessageError as e:
                self.refused += 1
                self.refusals(f"invalid message on {key_expr}", logging.WARNING, "%s", e)
                if on_refused is not None:
                    self._handle(on_refused, key, payload, e)
                return
            handling.received_us = now_us()  # arrived and valid (the handler may wait for the lock)
            self._handle(handler, key, msg)
        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        self._subs.append(self.session.declare_subscriber(key_expr, cb, allowed_origin=origin))

    def watch_presence(self, key_expr: str, handler: Callable[[str, bool], None]) -> None:
        """handler(key, alive) for every liveliness token matching key_expr (existing ones too).

        A token that is not `mcps/<room>/<kind>/<id>/alive` with a valid room and id (e.g. `.../monitor/bad:id/
        alive`) is ignored, counted and logged rate-limited: no handler ever sees it."""
        def cb(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            parsed = keys.device_key(key)
            if parsed is None or parsed[3] != "alive":
                self.refused += 1
                self.refusals(f"invalid token on {key_expr}", logging.WARNING,
                              "ignoring liveliness token %r (watching %s): not a device token of this system",
                              key[:200], key_expr)
                return
            self._handle(handler, key, sample.kind == zenoh.SampleKind.PUT)
        self._subs.append(self.session.liveliness().declare_subscriber(key_expr, cb, history=True))

    def serve(self, key: str, make_reply: Callable[[], Message | Sequence[Message]], locked: bool = True) -> None:
        """A queryable answering with a freshly built message, or several (taken under the node's lock, unless
        not `locked`: the info queryable, which reads nothing a handler changes in place).

        Only on the node's own key space and only what `keys.QUERYABLES` lists for its kind (what the
        secured deployment's access control allows): anything else raises UndeclaredQueryable."""
        try:
            room, kind, dev, name = keys.parse(key)
        except keys.InvalidKey as e:
            raise UndeclaredQueryable(key, self.kind, str(e)) from None
        if (room, kind, dev) != (self.room, self.kind, self.dev_id):
            raise UndeclaredQueryable(key, self.kind, f"not its own key space {keys.PREFIX}/{self.room}/{self.kind}/"
                                                      f"{self.dev_id}/")
        if name not in keys.QUERYABLES[self.kind]:
            raise UndeclaredQueryable(key, self.kind, f"keys.QUERYABLES lists {', '.join(keys.QUERYABLES[self.kind])}")

        def cb(query: zenoh.Query) -> None:
            try:
                if locked:
                    with self.lock:
                        msgs = make_reply()
                else:
                    msgs = make_reply()
                for msg in [msgs] if isinstance(msgs, Message) else msgs:
                    query.reply(key, encode(msg))  # on our own concrete key, whatever the asker's expression
            except Exception as e:  # answer nothing rather than kill the zenoh thread; the asker times out
                self.refusals(f"queryable {key} failed", logging.ERROR, "queryable %s failed on a get on %r: %r",
                              key, str(query.key_expr)[:200], e)
        self._subs.append(self.session.declare_queryable(key, cb))
        self._served.append(key)

    def query(self, key: str, msg_type: type[M], timeout_s: float = 2.0) -> M | None:
        """First valid reply of `msg_type` to a get on `key`, or None."""
        for m in self._replies(key, msg_type, timeout_s):
            return m
        return None

    def query_all(self, key: str, msg_type: type[M], timeout_s: float = 2.0) -> list[M]:
        """Every valid reply of `msg_type` to a get on `key` (e.g. the chunks of a history)."""
        return list(self._replies(key, msg_type, timeout_s))

    def query_history(self, key: str, timeout_s: float = 2.0) -> DeliveryHistory | None:
        """A pump's whole delivery history, joined from the chunks it answers with (see `join_history`)."""
        chunks = self.query_all(key, DeliveryHistory, timeout_s)
        hist = join_history(chunks)
        if chunks and hist is None:
            log.warning("delivery history on %s came with gaps or overlaps: not used", key)
        return hist

    def _replies(self, key: str, msg_type: type[M], timeout_s: float) -> Iterator[M]:
        return replies(self.session, key, msg_type, timeout_s)

    def query_info(self, room: str, kind: str, dev: str, timeout_s: float = 2.0,
                   refused: list[str] | None = None) -> DeviceInfo | None:
        """The device's DeviceInfo, or None; why each invalid reply was refused is appended to `refused`."""
        for m in replies(self.session, keys.info(room, kind, dev), DeviceInfo, timeout_s, refused):
            return m
        return None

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
