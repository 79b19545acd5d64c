"""A room streamed to Rerun as it happens (`mcps view-live`, `mcps up --rerun`): its own Zenoh
subscriber process, never part of the loop.

Zenoh callbacks only enqueue `(key, payload, receive ns)`; the main thread decodes every payload with
`mcps.core.messages.decode` (a refused message is logged, counted and dropped), groups a drain's
messages per key and hands each group to its type's column function, the same one the offline
converter uses (`columns.py`); each drain goes out with `send_columns`, so a lockstep case at
~300 Hz per signal keeps up. Presence comes from the room's liveliness tokens directly (the
recorder's joined/left events would only repeat them); when a device's token appears the view asks the
device for its information (its `info` queryable: the patient's weight for mg/kg/h, the case header), as
the recorder does. The view opens with the propofol-only display; the first remifentanil signal (a
remifentanil pump's status, a two-drug patient's or controller's remifentanil) sends the two-drug one
(`layout.blueprint(two_drugs=True)`), once.
"""
from __future__ import annotations

import logging
import queue
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import numpy as np
import rerun as rr
import zenoh

from mcps.core import keys
from mcps.core.messages import MESSAGE_TYPES, Message, MessageError, PatientState, PumpStatus, decode
from mcps.core.net import StopEvent, ZenohOptions, install_stop_handlers, open_session
from recorder.view import layout
from recorder.view.columns import (
    COLUMNS,
    METRICS_LIVE,
    AnyStyle,
    Batch,
    CaseClock,
    Channel,
    Context,
    PresenceChange,
    add_channel,
    header_columns,
    presence_columns,
)
from recorder.view.layout import APP_ID, Device, blueprint
from recorder.view.stream import send, spawn_viewer

log = logging.getLogger("mcps.view")

_TYPES: dict[str, type[Message]] = {t.__name__: t for t in MESSAGE_TYPES}
INFO_TIMEOUT_S = 2.0


@dataclass(frozen=True)
class LiveViewConfig:
    room: str = "or1"               # '*': every room (devices are then named <room>.<id>)
    net: ZenohOptions = field(default_factory=ZenohOptions)
    viewer_url: str | None = None   # connect to a running viewer instead of spawning one
    save: Path | None = None        # write an .rrd instead of showing
    drain_s: float = 0.1            # rows are batched and sent with send_columns this often
    report_s: float = 1.0           # INFO log of the received count this often (when it changed)


Item = tuple[str, bytes | bool, int]  # key, payload (or liveliness: alive), receive ns


class LiveRows:
    """A live view's decoding and columns, without Zenoh or rerun: `handle(items) -> Batch`. What carries no
    case time of its own is placed on the patient's states of its drain (and the last one before), as the
    converter places it on all of them; before the first state, at the case's start (0 s)."""

    def __init__(self, several_rooms: bool) -> None:
        self.ctx = Context(several_rooms, CaseClock.before_case())
        self.received = 0
        self.refused = 0
        self.presence_changes = 0
        self._last_pair: list[tuple[int, float]] = []  # the latest (receive ns, t_s) of a patient state
        self._metrics_said = False  # the metrics panel's note (metrics come with the recording) sent

    def handle(self, items: list[Item]) -> Batch:
        """One drain of samples as columns: decoded, grouped per key in order of receipt."""
        groups: dict[tuple[type[Message], str], tuple[list[Message], list[int]]] = defaultdict(lambda: ([], []))
        changes: list[PresenceChange] = []
        for key, payload, recv in items:
            device = Device.of_key(key)
            if isinstance(payload, bool):
                if device is not None:
                    changes.append(PresenceChange(key, device, payload, recv))
                continue
            type_name = "DeviceInfo" if key.endswith("/info") else keys.message_type_name(key)
            if type_name is None:
                continue
            try:
                msg = decode(payload, _TYPES[type_name], key)
            except MessageError as e:
                self.refused += 1
                log.warning("%s", e)
                continue
            self.received += 1
            g = groups[(type(msg), key)]
            g[0].append(msg)
            g[1].append(recv)
        patients = [(recv, msg.t_s) for (t, _), (msgs, recvs) in groups.items() if t is PatientState
                    for msg, recv in zip(msgs, recvs) if isinstance(msg, PatientState)]
        if patients:  # case time of what carries none: on this drain's patient states (and the last one before
            pairs = sorted({*patients, *self._last_pair})  # them), as the converter's; beyond, at wall-clock rate
            self.ctx.clock = CaseClock(np.array([p[0] for p in pairs], np.int64), np.array([p[1] for p in pairs]), pairs[0][0])
            self._last_pair = [pairs[-1]]
        b = Batch()
        for (msg_type, key), (msgs, _) in groups.items():  # each pump's drug before any rate (as the converter)
            if msg_type is PumpStatus and (device := Device.of_key(key)) is not None:
                self.ctx.pump_drug(device, cast(PumpStatus, msgs[-1]).drug)
        order = {t: i for i, t in enumerate(COLUMNS)}  # the converter's order: information before the rates
        for (msg_type, key), (msgs, recvs) in sorted(groups.items(), key=lambda g: order.get(g[0][0], len(order))):
            device = Device.of_key(key)
            if device is not None:
                add_channel(b, msg_type, Channel(device, msgs, np.asarray(recvs, np.int64)), self.ctx)
        self.presence_changes += len(changes)
        presence_columns(b, changes, self.ctx)
        header_columns(b, self.ctx)
        if not self._metrics_said:
            b.statics[layout.METRICS] = METRICS_LIVE
            self._metrics_said = True
        return b

    def counts(self) -> str:
        return f"{self.received} messages received, {self.refused} refused, {self.presence_changes} presence changes"


class LiveView:
    """A Zenoh subscriber process feeding a Rerun viewer (or an .rrd file) with a room's traffic."""

    def __init__(self, cfg: LiveViewConfig) -> None:
        keys.room_all(cfg.room)  # validates the room
        self.cfg = cfg
        self.q: queue.SimpleQueue[Item] = queue.SimpleQueue()
        self.stop = StopEvent()
        self.rows = LiveRows(several_rooms=cfg.room == "*")
        self._styles: dict[str, AnyStyle] = {}
        self.two_drugs = False  # the remifentanil panels are shown (from the first remifentanil signal on)
        self.stream = rr.RecordingStream(APP_ID, recording_id=f"live-{cfg.room}-{time.strftime('%Y%m%d-%H%M%S')}")
        bp = blueprint(several_rooms=cfg.room == "*")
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
                keys.any_alive(cfg.room),
                lambda s: q.put((str(s.key_expr), s.kind == zenoh.SampleKind.PUT, time.time_ns())), history=True),
        ]
        log.info("view-live subscribed to %s", keys.room_all(cfg.room))

    def _ask_info(self, key: str) -> None:
        """Ask a device that came for its information (from the main thread, never in a Zenoh callback); the
        reply is queued like a sample."""
        dev = keys.device_key(key)
        if dev is None or dev[1] not in keys.QUERYABLES or "info" not in keys.QUERYABLES[dev[1]]:
            return
        q = self.q

        def reply(r: zenoh.Reply) -> None:
            if r.ok is not None:
                q.put((str(r.ok.key_expr), r.ok.payload.to_bytes(), time.time_ns()))
        try:
            self.session.get(keys.info(dev[0], dev[1], dev[2]), reply, timeout=INFO_TIMEOUT_S)
        except zenoh.ZError as e:  # the session is closing
            log.info("could not ask %s for its information: %s", key, e)

    def drain(self) -> int:
        items: list[Item] = []
        try:
            while True:
                items.append(self.q.get_nowait())
        except queue.Empty:
            pass
        if items:
            for key, payload, _ in items:
                if payload is True:
                    self._ask_info(key)
            batch = self.rows.handle(items)
            if not self.two_drugs and layout.has_remifentanil([*batch.scalars, *batch.docs]):
                self.two_drugs = True  # a remifentanil pump (or a two-drug patient) came: its panels beside propofol's
                self.stream.send_blueprint(blueprint(several_rooms=self.cfg.room == "*", two_drugs=True),
                                           make_active=True, make_default=True)
            send(self.stream, batch, self._styles)
        return len(items)

    def _counts(self) -> tuple[int, int, int]:
        return self.rows.received, self.rows.refused, self.rows.presence_changes

    def run(self) -> None:
        """Until SIGINT/SIGTERM (or `self.stop`): drain, send, and report the count now and then."""
        install_stop_handlers(self.stop)
        reported, last_report = None, time.monotonic()
        try:
            while not self.stop.is_set():
                self.drain()
                now = time.monotonic()
                if now - last_report >= self.cfg.report_s and self._counts() != reported:
                    log.info("view-live: %s", self.rows.counts())
                    reported, last_report = self._counts(), now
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
        log.info("view-live: %s (closing)", self.rows.counts())
        self.session.close()
        self.stream.flush()
        self.stream.disconnect()


def main_live(cfg: LiveViewConfig) -> None:
    LiveView(cfg).run()
