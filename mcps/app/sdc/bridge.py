"""`mcps sdc-bridge`: IEEE 11073 SDC providers (BICEPS over DPWS, found by WS-Discovery) as devices of a room.

For each provider whose MDIB holds a BIS metric or a SetValue on an infusion-rate setting (`nomenclature`),
the bridge opens one `Node` of its own, so the provider is a monitor or a pump of the room like any other:

- presence: the node's liveliness token lives while the bridge's subscription to the provider does. It goes
  on a WS-Discovery Bye, and when a subscription renewal fails: the bridge renews every `renew_s` (a
  killed provider refuses the connection, so it is gone within about `renew_s`); a provider that hangs is
  gone when the renewal's request times out (within `renew_s` + `socket_timeout_s`);
- DeviceInfo: the provider's ThisModel/ThisDevice (manufacturer, model, serial number, friendly name,
  firmware) and EPR in `detail`, the BIS range from the metric's technical range, the sample period from
  its determination period; a pump's drug library is the bridge's (`drug`), its maximum rate the smaller
  of the library's and the setting's technical range;
- monitor: every metric report of the BIS metric becomes a BisMeasurement (`valid` from the value's
  BICEPS MetricQuality/@Validity, signal quality 100 % when valid, else 0 %) at its DeterminationTime on
  the bridge's case clock (`CaseClock`: seconds since the bridge started, or a simulated patient's case time);
- pump: a PumpCommand passes the project pump's command gate (`devices.pump.safety.CommandGate`: form,
  signature in signed mode, liveliness, lease, staleness, drug-library limits, sequence, hourly dose), then
  becomes a SetValue on the rate setting; the final invocation state is the PumpAnswer (Fin/FinMod
  accepted with the applied rate, Fail and the others refused with the provider's error text). A refusal
  by the gate never reaches the provider. The watchdog is the project pump's too: a silent lease holder
  holds the rate for `hold_s`, then the bridge sets the fallback rate. Each report of the delivered-rate
  metric becomes a PumpStatus (the volume delivered from MDC_VOL_FLUID_DELIV). A bolus is refused: a
  SetValue on a rate has no bolus.

Providers are found by their Hello and by a probe every `probe_s` (a provider that was there before the
bridge, or one whose Hello was lost). sdc11073 is not for clinical use.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from decimal import Decimal
from types import TracebackType
from typing import Any

from devices.pump.model import DrugLibraryEntry
from devices.pump.safety import CommandGate, SafetyConfig, Watchdog
from mcps.app.sdc.nomenclature import Descriptor, MonitorRole, NoRole, PumpRole, device_id, is_valid, role_of
from mcps.core import keys
from mcps.core.errors import McpsError
from mcps.core.messages import (
    BisMeasurement,
    PatientState,
    PumpAnswer,
    PumpCommand,
    PumpStatus,
    history_chunks,
    now_us,
)
from mcps.core.net import Node, ZenohOptions

log = logging.getLogger("mcps.sdc.bridge")

CONNECTING = 4  # providers connected to at once
MAX_PENDING = 256  # offered providers waiting for a connection (more: the oldest offers are dropped)
MAX_FAILED = 1024  # providers whose last failure is remembered (logged once per reason)


class SdcBridgeError(McpsError, ValueError):
    """A bridge that cannot be built as configured."""

    def __init__(self, what: str) -> None:
        super().__init__(f"SDC bridge: {what}")


@dataclass(frozen=True, kw_only=True)
class SdcBridgeConfig:
    """Where the bridge puts the providers it finds (room, Zenoh), where it looks for them (`ip`: the one IPv4
    address WS-Discovery binds), how often it probes (s) and renews its subscriptions (s), mutual TLS
    (`certs`: a folder with userkey.pem, usercert.pem, cacert.pem; "" plain HTTP), the drug library and safety
    settings of the pumps it drives, their syringe volume (mL), and device ids by EPR (`names`: (EPR, id)
    pairs; others are named `sdcmon-`/`sdcpump-` and the EPR's tail)."""

    room: str = keys.DEFAULT_ROOM
    net: ZenohOptions = field(default_factory=ZenohOptions)
    ip: str = "127.0.0.1"
    probe_s: float = 5.0
    renew_s: int = 1  # whole seconds (sdc11073 renews in whole-second steps)
    socket_timeout_s: int = 2  # a request to a provider (a renewal too) fails after this long
    certs: str = ""
    drug: DrugLibraryEntry = field(default_factory=DrugLibraryEntry)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    syringe_ml: float = 500.0
    names: tuple[tuple[str, str], ...] = ()
    answer_timeout_s: float = 5.0
    speed: float = 1.0  # simulated providers only: case seconds per wall second (as a pump's --speed)
    follow_patient: bool = False  # simulated case: case time from the room's PatientState (CaseClock)

    def __post_init__(self) -> None:
        if not (self.probe_s > 0 and isinstance(self.renew_s, int) and self.renew_s >= 1 and self.answer_timeout_s > 0
                and isinstance(self.socket_timeout_s, int) and self.socket_timeout_s >= 1):
            raise SdcBridgeError("probe and answer times must be positive, the renewal and socket timeout whole "
                                 f"numbers of seconds >= 1 (got {self.renew_s!r}, {self.socket_timeout_s!r})")
        if not self.speed > 0:
            raise SdcBridgeError(f"speed must be positive, got {self.speed!r}")
        if not self.syringe_ml > 0:
            raise SdcBridgeError(f"syringe volume must be positive, got {self.syringe_ml!r}")
        for _epr, dev in self.names:
            keys.alive(self.room, "monitor", dev)  # a valid id (raises keys.InvalidKey)


def _text(v: Any) -> str:
    """A DPWS metadata value (a string, or a list of localized strings) as one short string."""
    if isinstance(v, list | tuple):
        v = v[0] if v else ""
    v = getattr(v, "text", v)
    return "" if v is None else str(v)[:200]


def _why(e: BaseException) -> str:
    """An exception and what caused it (e.g. the TLS error under a library's NotConnected), one line."""
    parts, seen = [], set()
    x: BaseException | None = e
    while x is not None and id(x) not in seen:
        seen.add(id(x))
        parts.append(str(x) if isinstance(x, McpsError) else repr(x))
        x = x.__cause__ or x.__context__
    return " <- ".join(parts)[:1000]


def _seconds(v: Any) -> float:
    if v is None:
        return 0.0
    return float(v.total_seconds()) if hasattr(v, "total_seconds") else float(v)


def descriptors(mdib: Any) -> list[Descriptor]:
    """The descriptors of a sdc11073 MDIB as `nomenclature.Descriptor`s."""
    out = []
    for handle, ent in mdib.entities.items():
        d = ent.descriptor
        code = getattr(getattr(d, "Type", None), "Code", None) or ""
        unit = getattr(getattr(d, "Unit", None), "Code", None) or ""
        ranges = getattr(d, "TechnicalRange", None) or []
        lower = next((float(r.Lower) for r in ranges if r.Lower is not None), None)
        upper = next((float(r.Upper) for r in ranges if r.Upper is not None), None)
        out.append(Descriptor(handle=handle, node_type=ent.node_type.localname, code=str(code), unit=str(unit),
                              lower=lower, upper=upper, period_s=_seconds(getattr(d, "DeterminationPeriod", None)),
                              target=getattr(d, "OperationTarget", None) or ""))
    return out


def metric(state: Any) -> tuple[float | None, str | None]:
    """(value, validity) of a numeric metric state (None for what it lacks)."""
    mv = getattr(state, "MetricValue", None)
    if mv is None:
        return None, None
    value = None if mv.Value is None else float(mv.Value)
    quality = getattr(mv, "MetricQuality", None)
    validity = getattr(quality, "Validity", None)
    return value, None if validity is None else str(getattr(validity, "value", validity))


class CaseClock:
    """The case time the bridge puts on what its devices publish: seconds since the bridge started (times
    `speed`), or, following the room's patient (`follow_patient`), the latest PatientState's t_s plus the
    time since it arrived (times `speed`): a simulated case's own clock, as the project's monitor uses it
    (0 until the first state: the case has not started)."""

    def __init__(self, speed: float, follow_patient: bool = False) -> None:
        self.speed = speed
        self.lock = threading.Lock()
        self.anchor_s, self.anchor_mono = 0.0, time.monotonic()
        self.waiting = follow_patient  # no patient state yet: the case has not started, its time is 0

    def follow(self, t_s: float) -> None:
        with self.lock:
            self.anchor_s, self.anchor_mono, self.waiting = t_s, time.monotonic(), False

    def at(self, mono: float | None = None) -> float:
        with self.lock:
            if self.waiting:
                return 0.0
            return max(0.0, self.anchor_s + ((time.monotonic() if mono is None else mono) - self.anchor_mono) * self.speed)

    def determined(self, epoch_s: float | None) -> float:
        """A metric value's DeterminationTime (s since the epoch, the provider's clock) on the case clock."""
        if epoch_s is None:
            return self.at()
        return self.at(time.monotonic() - (time.time() - epoch_s))


class Device:
    """One provider on Zenoh: its consumer, MDIB and node. Subclasses map its reports and commands."""

    kind = ""

    def __init__(self, bridge: SdcBridge, epr: str, consumer: Any, mdib: Any, dev_id: str, detail: dict[str, str],
                 dt_s: float, fields: dict[str, object] | None = None) -> None:
        self.bridge, self.epr, self.consumer, self.mdib, self.dev_id = bridge, epr, consumer, mdib, dev_id
        cfg = bridge.cfg
        self.k = 0
        self.node = Node(self.kind, dev_id, cfg.room, cfg.net, clock="wall", dt_s=dt_s, fields=fields, detail=detail)
        self._bound: list[Callable[..., None]] = []  # sdc11073 binds weakly: the callbacks live as long as this

    def now_s(self) -> float:
        return self.bridge.clock.at()

    def start(self) -> None:
        with self.node.closing_on_error():
            if self.bridge.cfg.follow_patient:
                self.node.subscribe(keys.any_of(self.bridge.cfg.room, "patient", "state"), PatientState,
                                    self._on_patient_state)
            self.wire()
            self._bind(self.mdib, "metrics_by_handle", self._on_metrics)
            self._bind(self.consumer, "is_connected", self._on_connected)
            self.node.announce()
        log.info("SDC %s %s (%s) is %s in room %s", self.kind, self.epr, self.node.detail.get("model", "?"),
                 self.dev_id, self.bridge.cfg.room)

    def _bind(self, obj: Any, prop: str, cb: Callable[..., None]) -> None:
        from sdc11073 import observableproperties

        self._bound.append(cb)
        observableproperties.bind(obj, **{prop: cb})

    def wire(self) -> None:
        """Declare the node's subscriptions (before its token)."""

    def _on_patient_state(self, key: str, st: PatientState) -> None:
        self.bridge.clock.follow(st.t_s)

    def _on_metrics(self, states: dict[str, Any]) -> None:
        try:
            with self.node.handling():
                self.on_metrics(states)
        except Exception:  # a report the bridge cannot map: logged, the device goes (never a stale value)
            log.exception("SDC %s %s: metric report not mapped; dropping the device", self.kind, self.epr)
            self.bridge.drop(self.epr, "unmappable metric report")

    def on_metrics(self, states: dict[str, Any]) -> None:
        raise NotImplementedError

    def _on_connected(self, connected: bool) -> None:
        if not connected:
            self.bridge.drop(self.epr, "subscription lost")

    def tick(self) -> None:
        """Periodic work (the bridge's loop, every 0.2 s)."""

    def close(self) -> None:
        self.node.close()
        try:
            self.consumer.stop_all(unsubscribe=False)
        except Exception as e:  # the provider may be gone: nothing to unsubscribe from
            log.debug("SDC %s %s: consumer stop: %r", self.kind, self.epr, e)


class Monitor(Device):
    kind = "monitor"

    def __init__(self, bridge: SdcBridge, epr: str, consumer: Any, mdib: Any, dev_id: str, detail: dict[str, str],
                 role: MonitorRole) -> None:
        self.role = role
        super().__init__(bridge, epr, consumer, mdib, dev_id,
                         {**detail, "bis_min": repr(role.bis_min), "bis_max": repr(role.bis_max)}, role.period_s)
        self.key = keys.bis(bridge.cfg.room, dev_id)

    def on_metrics(self, states: dict[str, Any]) -> None:
        state = states.get(self.role.bis_handle)
        if state is None:
            return
        value, validity = metric(state)
        determined = getattr(state.MetricValue, "DeterminationTime", None) if state.MetricValue is not None else None
        valid = value is not None and is_valid(validity) and self.role.bis_min <= value <= self.role.bis_max
        bis = min(100.0, max(0.0, value)) if value is not None else 0.0
        self.node.publish(self.key, BisMeasurement, t_s=self.bridge.clock.determined(determined), step=self.k, bis=bis,
                          signal_quality_pct=100.0 if valid else 0.0, valid=valid)
        if valid and "baseline_bis" not in self.node.detail:
            self.node.set_detail(baseline_bis=repr(bis))
        self.k += 1


class Pump(Device):
    kind = "pump"

    def __init__(self, bridge: SdcBridge, epr: str, consumer: Any, mdib: Any, dev_id: str, detail: dict[str, str],
                 role: PumpRole) -> None:
        cfg = bridge.cfg
        self.role = role
        d = cfg.drug
        if role.max_rate_ml_per_h is not None and role.max_rate_ml_per_h < d.max_rate_ml_per_h:
            d = DrugLibraryEntry(drug=d.drug, concentration_mg_per_ml=d.concentration_mg_per_ml,
                                 max_rate_ml_per_h=role.max_rate_ml_per_h, max_bolus_ml=d.max_bolus_ml,
                                 max_dose_mg_per_h=d.max_dose_mg_per_h)
        self.drug = d
        self.gate = CommandGate(d, cfg.safety)
        self.watchdog = Watchdog(cfg.safety, alarms=self.gate.alarms)
        self.alive_controllers: set[str] = set()
        self.supervised = False
        self.last_valid_s = 0.0
        self.rate_ml_per_h = 0.0  # delivered, as the provider reports it
        self.infused_ml = 0.0
        self.history: list[float] = []  # delivered mg/s per status
        self.fallback_sent = False
        self.last_status_s = 0.0
        self.calls = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"sdc-set-{dev_id}")  # in command order
        super().__init__(bridge, epr, consumer, mdib, dev_id, {
            **detail, "max_dose_mg_per_h": repr(d.max_dose_mg_per_h), "lease_s": repr(cfg.safety.lease_s),
            "watchdog_s": repr(cfg.safety.watchdog_s)}, 1.0, fields={
            "drug": d.drug, "concentration_mg_per_ml": d.concentration_mg_per_ml,
            "max_rate_ml_per_h": d.max_rate_ml_per_h, "max_bolus_ml": d.max_bolus_ml})
        room = cfg.room
        self.status_key, self.answer_key = keys.pump_status(room, dev_id), keys.pump_answer(room, dev_id)

    def wire(self) -> None:
        room = self.bridge.cfg.room
        self.node.subscribe(keys.pump_command(room, self.dev_id), PumpCommand, self._on_command)
        self.node.watch_presence(keys.alive(room, "controller", "*"), self._on_controller)
        self.node.serve(keys.pump_history(room, self.dev_id), lambda: history_chunks(
            self.dev_id, 1.0, list(self.history), "wall", self.now_s(), now_us()))

    def _on_controller(self, key: str, alive: bool) -> None:
        dev = keys.parse(key)[2]
        (self.alive_controllers.add if alive else self.alive_controllers.discard)(dev)
        if alive:
            self.gate.new_incarnation(dev)
        elif dev == self.gate.lease_holder:
            log.warning("lease holder %s disappeared", dev)
            self.gate.expire(self.now_s())
            self._publish_alarms()

    def _publish_alarms(self) -> None:
        for c in self.gate.alarms.drain():
            self.node.raise_alarm(f"{self.dev_id}.{c.condition}", c.priority, c.condition,
                                  c.text if c.count == 1 else f"{c.text} ({c.count} occurrences)", c.t_s, c.active)

    def _answer(self, cmd: PumpCommand, accepted: bool, reason: str = "", rate: float | None = None) -> None:
        self.node.publish(self.answer_key, PumpAnswer, command_source=cmd.controller_id, command_seq=cmd.seq,
                          t_s=self.now_s(), step=cmd.step, accepted=accepted,
                          applied_rate_ml_per_h=self.rate_ml_per_h if rate is None else rate, reason=reason[:2000])

    def _on_command(self, key: str, cmd: PumpCommand) -> None:
        now = self.now_s()
        age = (now_us() - cmd.stamp_us) / 1e6 * self.bridge.cfg.speed  # in case seconds, as the pump's
        dec = self.gate.check_command(cmd, age_s=age, now_s=now, token_alive=cmd.controller_id in self.alive_controllers)
        self._publish_alarms()
        if not dec.accepted:
            log.warning("refused command %d from %s: %s", cmd.seq, cmd.controller_id[:64], dec.reason)
            self._answer(cmd, False, dec.reason)
            return
        self.last_valid_s = now
        self.watchdog.restore(now, cmd.controller_id)
        self._publish_alarms()
        if cmd.action == "bolus":
            self._answer(cmd, False, "this SDC pump offers no bolus: its MDIB has a SetValue on the rate only")
            return
        self.supervised = cmd.action != "release"
        self.fallback_sent = False
        self.set_rate(cmd.rate_ml_per_h if cmd.action == "rate" else 0.0, cmd)

    def set_rate(self, rate_ml_per_h: float, cmd: PumpCommand | None) -> None:
        """SetValue on the provider's rate setting; its final invocation state answers `cmd` (if any)."""
        def call() -> None:
            try:
                fut: Future = self.consumer.set_service_client.set_numeric_value(self.role.set_operation,
                                                                                 Decimal(repr(rate_ml_per_h)))
                result = fut.result(timeout=self.bridge.cfg.answer_timeout_s)
            except Exception as e:  # no final state: the command is not known to have taken effect
                self._final(cmd, rate_ml_per_h, "", f"no final invocation state from the SDC provider: {e!r}")
                return
            info = result.InvocationInfo
            text = "; ".join(t.text for t in (info.InvocationErrorMessage or []) if t.text)
            self._final(cmd, rate_ml_per_h, str(info.InvocationState.value), text)
        self.calls.submit(call)

    def _final(self, cmd: PumpCommand | None, rate: float, state: str, text: str) -> None:
        with self.node.handling():
            if state in ("Fin", "FinMod"):
                applied = rate
                if state == "FinMod":
                    applied = metric(self.mdib.entities.by_handle(self.role.setting_handle).state)[0] or 0.0
                if cmd is not None:
                    self._answer(cmd, True, "" if state == "Fin" else "set to the provider's nearest value",
                                 rate=applied)
                return
            why = f"SDC provider: {state or 'no answer'}" + (f": {text}" if text else "")
            log.warning("SetValue %g mL/h on %s: %s", rate, self.epr, why)
            if cmd is not None:
                self._answer(cmd, False, why)

    def on_metrics(self, states: dict[str, Any]) -> None:
        rate_h = self.role.rate_handle or self.role.setting_handle
        if rate_h not in states and self.role.volume_handle not in states:
            return
        if rate_h in states:
            self.rate_ml_per_h = metric(states[rate_h])[0] or 0.0
        if self.role.volume_handle in states:
            self.infused_ml = metric(states[self.role.volume_handle])[0] or 0.0
        if rate_h not in states:
            return
        conc = self.drug.concentration_mg_per_ml
        rate_mg_s = self.rate_ml_per_h * conc / 3600.0
        now = self.now_s()
        self.gate.record_delivery(now, rate_mg_s * max(0.0, now - self.last_status_s))
        self.last_status_s = now
        self.history.append(rate_mg_s)
        w = self.watchdog.state
        state = w if w in ("safe-hold", "fallback") else ("alarm" if self.gate.dose_limited else
                                                           "infusing" if self.rate_ml_per_h > 0 else "idle")
        self.node.publish(self.status_key, PumpStatus, t_s=now, step=self.k, state=state,
                          rate_ml_per_h=self.rate_ml_per_h, delivered_mg_per_s=rate_mg_s, infused_ml=self.infused_ml,
                          infused_mg=self.infused_ml * conc,
                          remaining_ml=max(self.bridge.cfg.syringe_ml - self.infused_ml, 0.0), bolus_remaining_ml=0.0,
                          lease_holder=self.gate.lease_holder if self.gate.lease_valid(now) else "",
                          alarms=sorted(self.gate.alarms.active), drug=self.drug.drug, concentration_mg_per_ml=conc)
        self._publish_alarms()
        self.k += 1

    def tick(self) -> None:
        with self.node.handling():
            now = self.now_s()
            holder = self.gate.lease_holder
            present = (not holder) or holder in self.alive_controllers
            state = self.watchdog.update(now, self.last_valid_s, present, self.supervised, holder=holder)
            if state == "fallback" and not self.fallback_sent:
                rate = self.bridge.cfg.safety.fallback_rate_ml_per_h
                log.warning("watchdog: fallback rate %.1f mL/h", rate)
                self.fallback_sent = True
                self.gate.expire(now)
                self.set_rate(rate, None)
            self._publish_alarms()

    def close(self) -> None:
        super().close()
        self.calls.shutdown(wait=False, cancel_futures=True)


class SdcBridge:
    """Finds SDC providers and keeps each one's Zenoh device while it is there; a context manager."""

    def __init__(self, cfg: SdcBridgeConfig) -> None:
        import sdc11073.definitions_sdc  # noqa: F401  (the BICEPS schema version, before any MDIB is read)
        from sdc11073 import certloader
        from sdc11073.wsdiscovery import WSDiscovery

        self.cfg = cfg
        self.names = dict(cfg.names)
        self.clock = CaseClock(cfg.speed, cfg.follow_patient)
        self.ssl = certloader.mk_ssl_contexts_from_folder(cfg.certs, cyphers_file=None) if cfg.certs else None
        self.devices: dict[str, Device] = {}
        self.failed: dict[str, str] = {}  # EPR -> why the last attempt failed (logged once per reason)
        self.lock = threading.RLock()
        self.stop = threading.Event()
        self.pending: dict[str, Any] = {}  # EPR -> service to connect
        self.connecting: set[str] = set()  # EPRs being connected to right now
        self.wake = threading.Event()
        self.wsd = WSDiscovery(cfg.ip)
        self._cbs = (self._on_hello, self._on_bye)  # kept: the library holds plain references, we keep ours too
        self.wsd.set_remote_service_hello_callback(self._on_hello)
        self.wsd.set_remote_service_bye_callback(self._on_bye)
        self.wsd.start()
        self.threads = [threading.Thread(target=self._connector, name="sdc-connect", daemon=True),
                        threading.Thread(target=self._prober, name="sdc-probe", daemon=True)]
        for t in self.threads:
            t.start()

    def __enter__(self) -> SdcBridge:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- discovery --------------------------------------------------------------------------------
    def _on_hello(self, addr_from: str, service: Any) -> None:
        self._offer(service)

    def _on_bye(self, addr_from: str, epr: str) -> None:
        self.drop(epr, "Bye")

    def _offer(self, service: Any) -> None:
        with self.lock:
            if service.epr in self.devices or service.epr in self.connecting or not service.x_addrs:
                return
            self.pending[service.epr] = service
            while len(self.pending) > MAX_PENDING:
                self.pending.pop(next(iter(self.pending)))
        self.wake.set()

    def _prober(self) -> None:
        while not self.stop.is_set():
            try:
                self.wsd.clear_remote_services()  # what answers this probe is there now
                for s in self.wsd.search_services(timeout=min(1.0, self.cfg.probe_s), repeat_probe_interval=1):
                    self._offer(s)
            except Exception:
                log.exception("WS-Discovery probe failed")
            self.stop.wait(self.cfg.probe_s)

    def _connector(self) -> None:
        """Connect to each offered provider in a thread of its own, at most CONNECTING at once (a provider that
        never answers holds one of them until the library's timeout, never the discovery of the others)."""
        while not self.stop.is_set():
            self.wake.wait(0.5)
            self.wake.clear()
            while not self.stop.is_set():
                with self.lock:
                    todo = [e for e in self.pending if e not in self.connecting and e not in self.devices]
                    if not todo or len(self.connecting) >= CONNECTING:
                        break
                    epr = todo[0]
                    service = self.pending.pop(epr)
                    self.connecting.add(epr)
                threading.Thread(target=self._connect, args=(epr, service), name="sdc-attach", daemon=True).start()

    def _connect(self, epr: str, service: Any) -> None:
        try:
            dev = self._attach(epr, service)
        except Exception as e:  # a provider we cannot use: logged (once per reason), retried at the next probe
            why = _why(e)
            with self.lock:
                self.connecting.discard(epr)
                if len(self.failed) >= MAX_FAILED:  # a flood of made-up providers costs bounded memory
                    self.failed.clear()
                known = self.failed.get(epr) == why
                self.failed[epr] = why
            if not known:
                log.warning("SDC provider %s not bridged: %s", epr[:200], why)
            self.wake.set()
            return
        with self.lock:
            self.connecting.discard(epr)
            self.failed.pop(epr, None)
            if self.stop.is_set():
                keep = False
            else:
                keep = True
                self.devices[epr] = dev
        if not keep:
            dev.close()
        self.wake.set()

    def _attach(self, epr: str, service: Any) -> Device:
        from sdc11073.consumer.consumerimpl import SdcConsumer
        from sdc11073.definitions_base import ProtocolsRegistry
        from sdc11073.mdib import ConsumerMdib

        defs = next((d for d in ProtocolsRegistry.protocols if d.types_match(service.types)), None)
        if defs is None:
            raise SdcBridgeError(f"provider {epr[:200]} announces no SDC types ({service.types!r:.200})")
        consumer = SdcConsumer(provider_address=service.x_addrs[0], sdc_definitions=defs, ssl_context_container=self.ssl,
                               socket_timeout=self.cfg.socket_timeout_s)
        consumer.start_all(fixed_renew_interval=self.cfg.renew_s)
        try:
            mdib = ConsumerMdib(consumer)
            mdib.init_mdib()
            role = role_of(descriptors(mdib), epr)
            hd: Any = consumer.host_description
            model = getattr(hd.this_model, "MetadataReference", hd.this_model)
            device = getattr(hd.this_device, "MetadataReference", hd.this_device)
            detail = {"sdc_epr": epr[:200], "manufacturer": _text(getattr(model, "Manufacturer", "")),
                      "model": _text(getattr(model, "ModelName", "")),
                      "model_number": _text(getattr(model, "ModelNumber", "")),
                      "serial_number": _text(getattr(device, "SerialNumber", "")),
                      "friendly_name": _text(getattr(device, "FriendlyName", "")),
                      "firmware": _text(getattr(device, "FirmwareVersion", "")), "bridge": "sdc11073"}
            dev: Device
            if isinstance(role, MonitorRole):
                dev = Monitor(self, epr, consumer, mdib, self.names.get(epr) or device_id(epr, "sdcmon"), detail, role)
            else:
                dev = Pump(self, epr, consumer, mdib, self.names.get(epr) or device_id(epr, "sdcpump"), detail, role)
            dev.start()
        except BaseException:
            consumer.stop_all(unsubscribe=False)
            raise
        return dev

    def drop(self, epr: str, why: str) -> None:
        """The provider is gone (Bye, lost subscription): its device leaves the room."""
        with self.lock:
            dev = self.devices.pop(epr, None)
            self.pending.pop(epr, None)
        if dev is not None:
            log.warning("SDC %s %s (%s) gone: %s", dev.kind, dev.dev_id, epr, why)
            threading.Thread(target=dev.close, name="sdc-drop", daemon=True).start()  # not in the library's thread

    # -- running ----------------------------------------------------------------------------------
    def run(self) -> None:
        """Until SIGINT/SIGTERM or `stop`: supervise the pumps."""
        from mcps.core.net import StopEvent, install_stop_handlers

        stop = StopEvent()
        install_stop_handlers(stop)
        while not (stop.is_set() or self.stop.is_set()):
            self.tick()
            stop.wait(0.2)

    def tick(self) -> None:
        with self.lock:
            devs = list(self.devices.values())
        for d in devs:
            try:
                d.tick()
            except Exception:
                log.exception("SDC %s %s: supervision failed; dropping the device", d.kind, d.epr)
                self.drop(d.epr, "supervision failed")

    def close(self) -> None:
        self.stop.set()
        self.wake.set()
        with self.lock:
            devs = list(self.devices.values())
            self.devices.clear()
        for d in devs:
            d.close()
        self.wsd.stop()


def main(cfg: SdcBridgeConfig) -> None:
    with SdcBridge(cfg) as bridge:
        bridge.run()


__all__ = ["NoRole", "SdcBridge", "SdcBridgeConfig", "main"]
