"""Two-drug (MISO) controller process: one BIS monitor in, a propofol pump and a remifentanil pump out.

`mcps controller --algorithm miso-pid` (any name of `controller.miso.MISO_CONTROLLERS`) runs this node. It
finds the room's patient and the monitor that announces it as the single-drug controller does
(`controller.discovery`), and its two pumps by the drug their DeviceInfo names (`PumpRoutes`): the pump
configured for a drug (`--pump` for propofol, `--remifentanil-pump`), else the first pump in id order that
announces that drug. A pump is refused (an `incompatible-device` alarm and a log line naming the pump, its drug
and concentration and what the controller expects) when its drug is neither, when it is configured for one drug
and announces the other, or when its concentration is not the one the controller doses for (propofol 10 mg/mL,
remifentanil 0.05 mg/mL = 50 ug/mL by default: `EXPECTED_MG_PER_ML`); its schema versions, clock and sample
time are checked as for the single-drug loop (`check_compatible`).

Each pump is under its own control lease (the lease is the pump's: every command of this controller renews it;
`controller.lease.Lease` per pump says whether another controller holds it, and a pump held by another is not
commanded). On each BIS sample (judged by `controller.inputs.SampleGate`, as the single-drug node judges it)
the MISO law steps (`step(obs, propofol_pump=..., remifentanil_pump=...)`) and both pumps are commanded in
mL/h from the law's rates at each pump's own concentration (propofol mg/s; remifentanil ug/s / 1000 -> mg/s),
never above a pump's maximum (`pump_rates_ml_per_h`). Every decision is a ControllerState with both requested
rates and both deliveries the decision saw (`requested_remifentanil_rate_mg_per_s`,
`input_remifentanil_delivered_mg_per_s`), so the recording replays it.

Lockstep (sim clock): step k is decided on the BIS sample of step k and the deliveries of step k - 1 of every
pump in the loop (`MisoPairing`), each step once; a pump that left is no longer waited for. Wall clock: the
latest delivery of each pump.

Losing a pump (its liveliness token gone, e.g. kill -9; in wall clock also no status for `pump_silent_s`)
follows the law's rules (`controller.miso_pid`): remifentanil pump lost -> propofol alone on the propofol-only
gains (a medium `pump-absent-remifentanil` alarm); propofol pump lost -> both rates 0, remifentanil stopped (its
pump is commanded to 0: no opioid without the hypnotic), mode waiting-for-devices and a high
`pump-absent-propofol` alarm. A pump that comes back (a status again, or a new token with valid information)
is taken back into the loop, the alarm cleared. What a pump does when this controller falls silent is the
pump's own watchdog (`devices.pump.safety`), for either drug. In lockstep the patient is the case's clock and
steps only once every pump it follows has delivered (`devices.patient.node`), so a killed pump halts a lockstep
case there; this node's side is the same in both clocks (the alarm, and no step waits for that pump's delivery).
The loop is built once the patient, its monitor and both pumps were found (a case starts with both drugs).

Operator commands: `set-target-bis` within the clinical range is taken; any other is refused with the
`operator-refused` alarm (a two-drug loop has no bolus, pause or switch yet). Keys (`trusted_keys_dir`) as for
the single-drug node: operator commands obeyed only when signed by a configured operator, and in wall clock a
BIS sample, when the directory holds the bound monitor's key, acted on only if it verifies as that monitor's;
with `signing_key` every pump command is signed. There is no standby for a MISO
controller (`controller.lease` tells it only not to command a pump another holds). The end of the case (its
patient's `case-end`) ends it as it ends the single-drug controller.
"""
from __future__ import annotations

import dataclasses
import inspect
import json
import logging
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, cast

import numpy as np
from msgspec import UNSET

from controller import modes
from controller import operator as ops
from controller.base import ControllerError, Observation, encode_state
from controller.discovery import (
    DEFAULT_TRAITS,
    NEEDS,
    Binding,
    Choice,
    Discovery,
    Incompatible,
    LoopNeeds,
    check_compatible,
    monitor_range,
    traits_from_record,
)
from controller.inputs import InputLimits, SampleGate, Verdict
from controller.lease import Lease
from controller.miso import MISO_CONTROLLERS, MisoController, make_miso
from controller.miso_mpc import demographics_of
from controller.miso_pid import REMIFENTANIL_CONCENTRATION_UG_PER_ML
from controller.node import BIS_AUTH_QUIET_S, BIS_AUTH_SUFFIX
from controller.pairing import WINDOW_STEPS, Arrival, LockstepPairing
from controller.wiring import END_LINGER_S, ControllerWiring, invalid_sample
from mcps.core import keys
from mcps.core.messages import (
    DEFAULT_TTL_S,
    BisMeasurement,
    CaseEvent,
    ControllerState,
    DeviceInfo,
    Message,
    Mode,
    Modes,
    OperatorCommand,
    PumpAnswer,
    PumpCommand,
    PumpStatus,
    now_us,
)
from mcps.core.net import DEFAULT_DT_S, Node, ZenohOptions
from mcps.core.pkpd import DEFAULT_CONCENTRATION_MG_PER_ML, PatientTraits, mg_per_s_to_ml_per_h, ml_per_h_to_mg_per_s
from mcps.core.ratelimit import RateLimitedLog
from mcps.core.signing import SigningKey, Verifier

log = logging.getLogger("mcps.controller")

PROPOFOL, REMIFENTANIL = "propofol", "remifentanil"
DRUGS: Final = (PROPOFOL, REMIFENTANIL)
# the syringes this controller doses for (issue 16): propofol 10 mg/mL, remifentanil 50 ug/mL
EXPECTED_MG_PER_ML: Final = {PROPOFOL: DEFAULT_CONCENTRATION_MG_PER_ML,
                             REMIFENTANIL: REMIFENTANIL_CONCENTRATION_UG_PER_ML / 1000.0}
PUMP_SILENT_S = 3.0  # wall clock: a pump without a status for this long (monotonic s) is out of the loop


class MisoNodeError(ControllerError):
    """A two-drug controller process that cannot be built as configured."""

    def __init__(self, what: str) -> None:
        super().__init__(f"two-drug controller: {what}")


# -- pure parts ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PumpOffer:
    """The outcome of offering a pump's information: the drug it is taken for, or the reason it is refused
    (both empty: not a candidate now, e.g. its drug's place is taken)."""

    dev: str
    drug: str = ""
    refusal: str = ""


@dataclass
class PumpRoutes:
    """Which pump delivers which drug (module docstring): configured ids per drug (`bound`, "" : the first pump
    announcing the drug), pumps seen alive, the one selected per drug and the refused ones (until they leave)."""

    bound: Mapping[str, str] = field(default_factory=dict)  # drug -> configured pump id
    expected_mg_per_ml: Mapping[str, float] = field(default_factory=lambda: dict(EXPECTED_MG_PER_ML))
    seen: dict[str, str] = field(default_factory=dict)  # id -> liveliness key
    selected: dict[str, DeviceInfo] = field(default_factory=dict)  # drug -> its pump's information
    rejected: dict[str, str] = field(default_factory=dict)  # id -> reason

    def __post_init__(self) -> None:
        unknown = [d for d in self.bound if d not in DRUGS]
        ids = [v for v in self.bound.values() if v]
        if unknown or len(ids) != len(set(ids)):
            raise MisoNodeError(f"pump binding {dict(self.bound)}: one pump id per drug of {', '.join(DRUGS)}")

    def presence(self, dev: str, key: str, alive: bool) -> str:
        """A pump's liveliness; returns the drug whose selected pump has just left ("" otherwise)."""
        if alive:
            self.seen[dev] = key
            return ""
        self.seen.pop(dev, None)
        self.rejected.pop(dev, None)
        for drug, info in list(self.selected.items()):
            if info.source == dev:
                del self.selected[drug]
                return drug
        return ""

    def drug_of(self, dev: str) -> str:
        """The drug the selected pump `dev` delivers ("" : not a selected pump)."""
        return next((d for d, i in self.selected.items() if i.source == dev), "")

    def source(self, drug: str) -> str | None:
        info = self.selected.get(drug)
        return None if info is None else info.source

    def candidates(self) -> list[str]:
        """Pump ids to ask for their information: alive, neither selected nor refused, not configured for a drug
        whose pump is selected, and (when every drug's pump is configured) one of them; in id order."""
        taken = {i.source for i in self.selected.values()}
        configured = {v for v in self.bound.values() if v}
        all_bound = all(self.bound.get(d) for d in DRUGS)
        return [dev for dev in sorted(self.seen) if dev not in taken and dev not in self.rejected
                and (dev in configured or not all_bound)
                and not any(self.bound.get(d) == dev and d in self.selected for d in DRUGS)]

    def offer(self, info: DeviceInfo, needs: LoopNeeds) -> PumpOffer:
        """Take a pump for its drug, or refuse it with the reason (remembered until it leaves)."""
        dev = info.source
        expected = ", ".join(f"{d} {self.expected_mg_per_ml[d]:g} mg/mL" for d in DRUGS)
        for_drug = next((d for d in DRUGS if self.bound.get(d) == dev), "")
        why = ""
        if info.drug not in DRUGS:
            why = f"pump {dev} announces {info.drug!r}; this controller doses {expected}"
        elif for_drug and info.drug != for_drug:
            why = f"pump {dev} is configured as the {for_drug} pump but announces {info.drug!r}"
        elif info.concentration_mg_per_ml != self.expected_mg_per_ml[info.drug]:
            why = (f"pump {dev} holds {info.drug} at {info.concentration_mg_per_ml:g} mg/mL; this controller "
                   f"expects {info.drug} at {self.expected_mg_per_ml[info.drug]:g} mg/mL")
        else:
            try:
                check_compatible(info, LoopNeeds(clock=needs.clock, dt_s=needs.dt_s, drug=info.drug))
            except Incompatible as e:
                why = str(e)
        if why:
            self.rejected[dev] = why
            return PumpOffer(dev, refusal=why)
        if info.drug in self.selected or self.bound.get(info.drug, "") not in ("", dev):
            return PumpOffer(dev)  # its drug's place is taken (or kept for the configured pump)
        self.selected[info.drug] = info
        return PumpOffer(dev, drug=info.drug)


@dataclass
class MisoPairing:
    """Lockstep pairing of two pumps (pure): step k is decided on the BIS sample of step k and, for every drug
    whose pump is in the loop, its delivery of step k - 1 (none before step 0), in step order, each step once.
    The BIS samples are kept as `controller.pairing.LockstepPairing` keeps them (re-sent, stale, ahead), the
    deliveries within the same window (`WINDOW_STEPS`)."""

    samples: LockstepPairing = field(default_factory=LockstepPairing)  # its BIS half (its deliveries unused)
    delivered: dict[str, dict[int, float]] = field(default_factory=lambda: {d: {} for d in DRUGS})

    @property
    def k_next(self) -> int:
        return self.samples.k_next

    def on_delivery(self, drug: str, step: int, delivered_mg_per_s: float) -> Arrival:
        if step < self.k_next - 1:
            return Arrival.STALE
        if step > self.k_next + WINDOW_STEPS:
            return Arrival.AHEAD
        self.delivered[drug][step] = delivered_mg_per_s
        return Arrival.NEW

    def on_bis(self, m: BisMeasurement) -> Arrival:
        return self.samples.on_bis(m)

    def ready(self, drugs: tuple[str, ...]) -> Iterator[tuple[BisMeasurement, dict[str, float]]]:
        """The steps that can be decided now with the pumps of `drugs` in the loop, in order: (BIS sample,
        delivered mg/s per drug over the step before; 0.0 for a drug not in the loop). Each is consumed."""
        s = self.samples
        while s.k_next in s.bis_wait and (s.k_next == 0 or all(s.k_next - 1 in self.delivered[d] for d in drugs)):
            k = s.k_next
            m = s.bis_wait.pop(k)
            got = {d: 0.0 if k == 0 or d not in drugs else self.delivered[d][k - 1] for d in DRUGS}
            for d in DRUGS:
                for old in [j for j in self.delivered[d] if j < k]:
                    del self.delivered[d][old]
            s.k_next = k + 1
            yield m, got


@dataclass(frozen=True)
class PumpLimits:
    """A pump as the loop uses it: its concentration (mg/mL) and maximum rate (mL/h)."""

    concentration_mg_per_ml: float
    max_rate_ml_per_h: float

    @property
    def max_rate_mg_per_s(self) -> float:
        return float(ml_per_h_to_mg_per_s(self.max_rate_ml_per_h, self.concentration_mg_per_ml))


def limits_parameters(ctrl_cls: type[Any], propofol: PumpLimits, remifentanil: PumpLimits) -> dict[str, float]:
    """The pump-derived keyword arguments of a MISO controller class (those its constructor takes): both pumps'
    maximum rates (mL/h) and concentrations (propofol mg/mL, remifentanil ug/mL = 1000 x mg/mL)."""
    given = {"propofol_max_ml_per_h": propofol.max_rate_ml_per_h,
             "remifentanil_max_ml_per_h": remifentanil.max_rate_ml_per_h,
             "propofol_concentration_mg_per_ml": propofol.concentration_mg_per_ml,
             "remifentanil_concentration_ug_per_ml": remifentanil.concentration_mg_per_ml * 1000.0}
    accepted = inspect.signature(ctrl_cls).parameters
    return {k: float(v) for k, v in given.items() if k in accepted}


def patient_parameters(ctrl_cls: type[Any], traits: Sequence[Any]) -> dict[str, Any]:
    """The patient-derived keyword arguments of a MISO controller class: the patients' demographics for a law
    built on models of them (one taking `demographics`, as miso-mpc), from records with age_yr, weight_kg,
    height_cm and sex; {} for one that takes none (miso-pid)."""
    if "demographics" not in inspect.signature(ctrl_cls).parameters:
        return {}
    return {"demographics": demographics_of(traits)}


def takes_remifentanil_delivery(ctrl: Any) -> bool:
    """Whether a MISO law's step takes the remifentanil delivered over the last period (ug/s, keyword
    `remifentanil_delivered_ug_per_s`, as miso-mpc's internal model does): then the node gives it the pump's."""
    return "remifentanil_delivered_ug_per_s" in inspect.signature(ctrl.step).parameters


def pump_rates_ml_per_h(propofol_mg_per_s: float, remifentanil_ug_per_s: float, propofol: PumpLimits,
                        remifentanil: PumpLimits) -> tuple[float, float]:
    """The commanded rates (mL/h) of both pumps for the law's rates: mg/s at each pump's concentration (the
    remifentanil ug/s / 1000), never above the pump's maximum (the round trip may land a hair above it)."""
    return (min(float(mg_per_s_to_ml_per_h(propofol_mg_per_s, propofol.concentration_mg_per_ml)),
                propofol.max_rate_ml_per_h),
            min(float(mg_per_s_to_ml_per_h(remifentanil_ug_per_s / 1000.0, remifentanil.concentration_mg_per_ml)),
                remifentanil.max_rate_ml_per_h))


def pump_lost(drug: str, dev: str, why: str, active: bool = True) -> modes.AlarmChange:
    """The alarm of a lost pump: propofol (high: no hypnotic, remifentanil stopped) or remifentanil (medium:
    propofol alone); cleared when it is back."""
    if not active:
        return modes.AlarmChange(f".pump-absent-{drug}", "high" if drug == PROPOFOL else "medium", "pump-absent",
                                 f"{drug} pump {dev} back in the loop", False)
    if drug == PROPOFOL:
        return modes.AlarmChange(".pump-absent-propofol", "high", "pump-absent",
                                 f"propofol pump {dev} {why}: both rates 0 (remifentanil stopped: no opioid without "
                                 f"the hypnotic)")
    return modes.AlarmChange(".pump-absent-remifentanil", "medium", "pump-absent",
                             f"remifentanil pump {dev} {why}: propofol alone")


# -- the node ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class MisoNodeConfig:
    """The two-drug controller process: its law and parameters, where it runs, and its devices."""

    algorithm: str = "miso-pid"
    params: dict[str, Any] = field(default_factory=dict)
    room: str = keys.DEFAULT_ROOM
    dev_id: str = "controller1"
    clock: str = "wall"
    dt_s: float = DEFAULT_DT_S
    ttl_s: float = DEFAULT_TTL_S
    net: ZenohOptions = field(default_factory=ZenohOptions)
    await_recorder: bool = False
    binding: Binding = field(default_factory=Binding)  # patient, monitor and the propofol pump (`pump`)
    remifentanil_pump: str = ""  # the remifentanil pump's id ("": the first announcing remifentanil)
    expected_mg_per_ml: Mapping[str, float] = field(default_factory=lambda: dict(EXPECTED_MG_PER_ML))
    limits: ops.ClinicalLimits = field(default_factory=ops.ClinicalLimits)
    signing_key: str = ""  # <dev_id>.key: sign every pump command (the pumps verify it)
    trusted_keys_dir: str = ""  # <id>.pub of its operators: operator commands obeyed only when signed
    pump_silent_s: float = PUMP_SILENT_S

    def __post_init__(self) -> None:
        if self.algorithm not in MISO_CONTROLLERS:
            raise MisoNodeError(f"unknown two-drug law {self.algorithm!r}; known: {', '.join(sorted(MISO_CONTROLLERS))}")
        # its parameters are checked before any network (a model-based law on a placeholder patient)
        make_miso(self.algorithm, 1, self.dt_s,
                  **{**patient_parameters(MISO_CONTROLLERS[self.algorithm], [DEFAULT_TRAITS]), **self.params})


class MisoNode(ControllerWiring):
    """The two-drug controller on Zenoh (module docstring)."""

    def __init__(self, cfg: MisoNodeConfig) -> None:
        self.cfg = cfg
        self.signer = SigningKey.load(cfg.signing_key) if cfg.signing_key else None
        if self.signer is not None and self.signer.controller_id != cfg.dev_id:
            raise MisoNodeError(f"signing key {cfg.signing_key} is {self.signer.controller_id!r}'s, not "
                                f"{cfg.dev_id!r}'s")
        self.verifier = Verifier.load_dir(cfg.trusted_keys_dir) if cfg.trusted_keys_dir else None
        self.say = RateLimitedLog(log)
        self.needs = LoopNeeds(clock=cfg.clock, dt_s=cfg.dt_s)
        self.discovery = Discovery(self.needs, Binding(patient=cfg.binding.patient, monitor=cfg.binding.monitor))
        self.routes = PumpRoutes({PROPOFOL: cfg.binding.pump, REMIFENTANIL: cfg.remifentanil_pump},
                                 cfg.expected_mg_per_ml)
        self.gate = SampleGate(InputLimits(dt_s=cfg.dt_s))
        self.leases = {d: Lease(cfg.dev_id) for d in DRUGS}
        self.pairing = MisoPairing()
        self.ctrl: MisoController | None = None
        self.pumps: dict[str, PumpLimits] = {}  # drug -> the limits the law was built with
        self.takes_remifentanil = False  # the law's step takes the remifentanil delivery (takes_remifentanil_delivery)
        self.traits: PatientTraits | None = None  # the patient the law was built for (its record's demographics)
        self.in_loop: dict[str, bool] = {d: False for d in DRUGS}  # the pump is there (alive, not silent)
        self.last_status_s: dict[str, float] = {d: 0.0 for d in DRUGS}  # monotonic s of its latest status
        self.last_delivered: dict[str, float] = {d: 0.0 for d in DRUGS}
        self.lost_alarm: dict[str, bool] = {d: False for d in DRUGS}
        self.clock_pump = PROPOFOL  # whose status times the BIS gate (wall clock)
        self.incompatible: dict[str, str] = {}
        self.mode: Mode = Modes.WAITING_FOR_DEVICES
        self.published_mode: Mode | None = None
        self.last_bis: BisMeasurement | None = None
        self.status_since_bis = 0
        self.sample_t_s, self.sample_step = 0.0, -1
        self.last_cmds: dict[str, dict[str, Any]] = {}
        self.last_state: ControllerState | None = None
        self.taken: list[tuple[float, int, float, bool, float]] = []
        self.taken_stamps_us = [0, 0]
        self.case_ended_at: float | None = None
        self._input_alarms = (False, False)
        self.refused_ops = modes.Latch()
        self.unauthenticated_bis = modes.Latch()  # BIS samples on the bound monitor's key that did not verify
        self.state_key = keys.controller_state(cfg.room, cfg.dev_id)
        self.events_key = keys.case_events(cfg.room, cfg.dev_id, "controller")
        self.node = Node("controller", cfg.dev_id, cfg.room, cfg.net, clock=cfg.clock, dt_s=cfg.dt_s,
                         detail={"algorithm": cfg.algorithm, "drugs": ",".join(DRUGS)},
                         await_recorder=cfg.await_recorder, operators=cfg.limits.operators, verifier=self.verifier)
        with self.node.closing_on_error():
            self.node.watch_presence(keys.any_alive(cfg.room), self._on_presence)
            self.node.subscribe(keys.any_of(cfg.room, "monitor", "bis"), BisMeasurement, self._on_bis)
            self.node.subscribe(keys.any_of(cfg.room, "pump", "status"), PumpStatus, self._on_status)
            self.node.subscribe(keys.any_of(cfg.room, "pump", "answer"), PumpAnswer, self._on_answer)
            self.node.subscribe(keys.operator_command(cfg.room, "*"), OperatorCommand, self._on_operator)
            self.node.subscribe(keys.case_events(cfg.room, "*", "patient"), CaseEvent, self._on_case_event)
            self.node.serve(keys.controller_history(cfg.room, cfg.dev_id), self._history)
            self.node.serve(self.state_key, lambda: [self.last_state] if self.last_state is not None else [])
            self.node.announce()

    # -- helpers --------------------------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        """The law is built (both pumps were found; a pump lost later does not stop the loop: the law's fallback
        rules take over); in wall clock once the propofol pump has named its lease holder."""
        return self.ctrl is not None and (self.cfg.clock == "sim" or self.leases[PROPOFOL].status_seen)

    # -- discovery ------------------------------------------------------------------------------------------
    def _on_presence(self, key: str, alive: bool) -> None:
        _, kind, dev, _ = keys.parse(key)
        if self.case_ended_at is not None:
            return
        if kind == "pump":
            if not alive and dev in self.incompatible:
                self._incompatible_gone(dev)
            drug = self.routes.presence(dev, key, alive)
            if drug:
                self._pump_out(drug, dev, "disappeared")
            return
        if kind in ("monitor", "patient"):
            self.gate.reset()
        if self.discovery.presence(kind, dev, key, alive):
            log.warning("%s %s left", kind, dev)
            self._alarm(modes.device_left(kind, dev, self.ctrl is not None), self.sample_t_s)

    def _pump_out(self, drug: str, dev: str, why: str) -> None:
        """A pump of the loop is gone (token) or silent: out of the loop, its alarm raised (module docstring)."""
        if not self.in_loop[drug]:
            return
        log.warning("%s pump %s %s", drug, dev, why)
        self.in_loop[drug] = False
        self.last_delivered[drug] = 0.0
        self.lost_alarm[drug] = True
        self._alarm(pump_lost(drug, dev, why), self.sample_t_s)
        if self.cfg.clock == "sim":
            self._run_sim()  # a step that waited for its delivery can be decided now

    def _pump_in(self, drug: str, dev: str) -> None:
        if self.in_loop[drug]:
            return
        self.in_loop[drug] = True
        self.last_status_s[drug] = time.monotonic()
        if self.lost_alarm[drug]:
            self.lost_alarm[drug] = False
            self._alarm(pump_lost(drug, dev, "", False), self.sample_t_s)

    def _discover(self) -> None:
        asked: dict[str, list[DeviceInfo]] = {}
        for kind, dev in self.discovery.candidates():
            if kind != "pump" and (info := self.node.query_info(self.cfg.room, kind, dev, timeout_s=1.0)) is not None \
                    and (info.kind, info.source) == (kind, dev):
                asked.setdefault(kind, []).append(info)
        for kind in ("patient", "monitor"):  # (a monitor is chosen once the patient is: it must announce that patient)
            if kind not in self.discovery.selected and kind in asked and (kind == "patient" or self.discovery.patient_id()):
                self._choose(self.discovery.choose(kind, asked[kind]))
        for dev in self.routes.candidates():
            info = self.node.query_info(self.cfg.room, "pump", dev, timeout_s=1.0)
            if info is None or (info.kind, info.source) != ("pump", dev):
                continue
            offer = self.routes.offer(info, self.needs)
            if offer.refusal:
                log.error("refusing pump %s: %s", dev, offer.refusal)
                first = not self.incompatible
                self.incompatible[dev] = offer.refusal
                if first:
                    self._alarm(modes.incompatible(offer.refusal), self.sample_t_s)
                else:
                    self.node.alarms.get(self.cfg.dev_id + ".incompatible", {})["count"] = len(self.incompatible)
            elif offer.drug:
                log.info("found the %s pump %s (%g mg/mL)", offer.drug, dev, info.concentration_mg_per_ml)
                self._pump_in(offer.drug, dev)
        if self.ctrl is None and all(k in self.discovery.selected for k in NEEDS if k != "pump") \
                and all(d in self.routes.selected for d in DRUGS):
            self._build()
        if self.ready and self.mode == Modes.WAITING_FOR_DEVICES:
            self.mode = modes.on_ready(self.mode)

    def _choose(self, c: Choice) -> None:
        for offer in c.refused:
            log.error("refusing closed loop with %s/%s: %s", offer.kind, offer.dev, offer.refusal)
        if c.selected is None:
            return
        if c.kind == "monitor":
            lo, hi = monitor_range(c.selected)
            self.gate.limits = InputLimits(dt_s=c.selected.dt_s, bis_min=lo, bis_max=hi)
            self.gate.reset()
        log.info("found %s %s", c.kind, c.selected.source)
        self._alarm(modes.device_back(c.kind, c.selected.source, self.ctrl is not None), self.sample_t_s)

    def _incompatible_gone(self, dev: str) -> None:
        del self.incompatible[dev]
        if not self.incompatible:
            self._alarm(modes.incompatible(f"no incompatible pump in the loop's way any more: {dev} left", False),
                        self.sample_t_s)

    def _build(self) -> None:
        p, r = (self.routes.selected[d] for d in DRUGS)
        self.pumps = {d: PumpLimits(i.concentration_mg_per_ml, i.max_rate_ml_per_h) for d, i in ((PROPOFOL, p),
                                                                                                (REMIFENTANIL, r))}
        cls = MISO_CONTROLLERS[self.cfg.algorithm]
        traits = self.traits = traits_from_record(self.discovery.selected["patient"])  # (checked when chosen)
        params = {**limits_parameters(cls, self.pumps[PROPOFOL], self.pumps[REMIFENTANIL]),
                  **patient_parameters(cls, [traits]), **self.cfg.params}
        self.ctrl = make_miso(self.cfg.algorithm, 1, self.cfg.dt_s, **params)
        self.takes_remifentanil = takes_remifentanil_delivery(self.ctrl)
        log.info("two-drug loop built: %s, propofol pump %s, remifentanil pump %s", self.cfg.algorithm, p.source,
                 r.source)
        self._publish_parameters()

    def _publish_parameters(self) -> None:
        assert self.ctrl is not None
        self.node.set_detail({
            "algorithm": self.cfg.algorithm, "drugs": ",".join(DRUGS),
            "parameters": json.dumps(self.ctrl.parameters(), sort_keys=True), "dt_s": repr(self.cfg.dt_s),
            **({"patient": json.dumps(dataclasses.asdict(self.traits))} if self.traits is not None else {}),
            "pump": self.routes.source(PROPOFOL) or "-", "remifentanil_pump": self.routes.source(REMIFENTANIL) or "-",
            "monitor": self.discovery.source("monitor") or "-",
            **{f"{d}_concentration_mg_per_ml": repr(lp.concentration_mg_per_ml) for d, lp in self.pumps.items()},
            **{f"{d}_max_rate_ml_per_h": repr(lp.max_rate_ml_per_h) for d, lp in self.pumps.items()}}, replace=True)
        info = self.node.info()
        self.node.publish(keys.device_config(self.cfg.room, "controller", self.cfg.dev_id), DeviceInfo,
                          **{f: getattr(info, f) for f in info.__struct_fields__ if f not in ("source", "seq", "stamp_us")})

    # -- inputs ---------------------------------------------------------------------------------------------
    def _on_status(self, key: str, st: PumpStatus) -> None:
        dev = keys.parse(key)[2]
        drug = self.routes.drug_of(dev)
        if not drug or st.source != dev:
            return
        self._pump_in(drug, dev)
        self.last_status_s[drug] = time.monotonic()
        self.last_delivered[drug] = st.delivered_mg_per_s
        self.leases[drug].on_status(st.lease_holder)
        clock = PROPOFOL if self.in_loop[PROPOFOL] else REMIFENTANIL  # the loop's clock: its propofol pump's,
        if drug == clock:  # while that is lost the remifentanil pump's (another clock: the BIS lead is taken afresh)
            if clock != self.clock_pump:
                self.clock_pump = clock
                self.gate.reset()
            self.gate.on_pump_clock(st.t_s)
        if self.cfg.clock == "sim":
            if self.pairing.on_delivery(drug, st.step, st.delivered_mg_per_s) is Arrival.AHEAD:
                self.say("delivery ahead", logging.WARNING, "ignoring the %s delivery of step %d (next to decide %d)",
                         drug, st.step, self.pairing.k_next)
            self._run_sim()
            return
        if drug != clock:
            return
        # wall clock: the clock pump's status stream is the fallback clock when BIS stops coming
        self.status_since_bis += 1
        if self.ready and self.status_since_bis >= 3 and self.last_bis is not None:
            b = self.last_bis
            self._control(BisMeasurement(source=b.source, seq=b.seq, stamp_us=now_us(), t_s=st.t_s, step=-1,
                                         bis=b.bis, signal_quality_pct=0.0, valid=False), dict(self.last_delivered))

    def _on_answer(self, key: str, a: PumpAnswer) -> None:
        if a.command_source == self.cfg.dev_id and not a.accepted:
            self.say("pump refused", logging.INFO if self.case_ended_at is not None else logging.WARNING,
                     "pump %s refused command %d: %s", keys.parse(key)[2], a.command_seq, a.reason)

    def _on_bis(self, key: str, m: BisMeasurement) -> None:
        if not self.ready:
            return
        dev = keys.parse(key)[2]
        if dev != self.discovery.source("monitor") or m.source != dev:
            self.say("foreign bis", logging.WARNING, "ignoring a BIS sample not from the bound monitor (%s on %s)",
                     m.source, key)
            return
        if not self._authentic(m):
            return
        if self.cfg.clock == "sim":
            arrival = self.pairing.on_bis(m)
            if arrival is Arrival.RESENT:
                for drug, fields in self.last_cmds.items():
                    self._send(drug, fields)
            elif arrival is Arrival.NEW:
                self._run_sim()
            return
        j = self.gate.judge(m, self.node.received_us)
        if j.verdict is not Verdict.ACCEPT:
            self.say(f"bis {j.verdict.value}", logging.WARNING, "BIS sample of %s %s (seq %d): %s", m.source,
                     j.verdict.value, m.seq, j.reason)
        self._input_alarm(m.t_s)
        if not j.verdict.steps:
            return
        if j.verdict is Verdict.IMPLAUSIBLE:
            m = invalid_sample(m)
        self.last_bis = m
        self.status_since_bis = 0
        self._control(m, dict(self.last_delivered))

    def _authentic(self, m: BisMeasurement) -> bool:
        """Keyed mode with the bound monitor's key (wall clock, as controller.node): only a sample that verifies
        as that monitor's is acted on; another is ignored (a rate-limited log line) under the latched medium
        `bis-unauthenticated` alarm, cleared by a genuine sample once none failed for `BIS_AUTH_QUIET_S`."""
        v = self.verifier
        if v is None or m.source not in v.trusted or self.cfg.clock == "sim":
            return True
        why = v.verify(m)
        if why is None:
            n = self.unauthenticated_bis.count
            if self.unauthenticated_bis.quiet(time.monotonic(), BIS_AUTH_QUIET_S):
                self._alarm(modes.AlarmChange(BIS_AUTH_SUFFIX, "medium", "bis-unauthenticated", f"genuine BIS "
                                              f"samples of {m.source} again ({n} unauthenticated ignored)", False),
                            m.t_s, count=n)
            return True
        self.say("unauthenticated bis: " + why.split(":")[0], logging.ERROR,
                 "ignoring a BIS sample on the key of %s (seq %d): %s", m.source, m.seq, why)
        if self.unauthenticated_bis.occur(time.monotonic()):
            self._alarm(modes.AlarmChange(BIS_AUTH_SUFFIX, "medium", "bis-unauthenticated",
                                          f"BIS samples on the key of {m.source} ignored: {why}"), self.sample_t_s)
        return False

    def _input_alarm(self, t_s: float, reason: str = "") -> None:
        a = self.gate.alarms
        now = (a.implausible, a.too_fast)
        if now[0] != self._input_alarms[0]:
            self._alarm(modes.bis_implausible(reason or "BIS samples plausible again", now[0]), t_s)
        if now[1] != self._input_alarms[1]:
            self._alarm(modes.bis_too_fast("BIS samples faster than the declared period" if now[1]
                                           else "BIS sample rate as declared again", now[1]), t_s)
        self._input_alarms = now

    def _run_sim(self) -> None:
        if not self.ready:
            return
        drugs = tuple(d for d in DRUGS if self.in_loop[d])
        for m, delivered in self.pairing.ready(drugs):
            reason = self.gate.plausibility(m)
            self._input_alarm(m.t_s, reason)
            self._control(invalid_sample(m) if reason else m, delivered)

    # -- the decision ---------------------------------------------------------------------------------------
    def _control(self, m: BisMeasurement, delivered: dict[str, float]) -> None:
        ctrl = self.ctrl
        assert ctrl is not None
        self.mode = modes.on_ready(self.mode)
        have_p, have_r = self.in_loop[PROPOFOL], self.in_loop[REMIFENTANIL]
        extra = ({"remifentanil_delivered_ug_per_s": np.array([delivered[REMIFENTANIL] * 1000.0])}
                 if self.takes_remifentanil else {})
        cmd = ctrl.step(Observation(m.t_s, np.array([m.bis]), np.array([m.valid]), np.array([delivered[PROPOFOL]])),
                        propofol_pump=have_p, remifentanil_pump=have_r, **extra)
        up, ur = float(cmd.propofol_mg_per_s[0]), float(cmd.remifentanil_ug_per_s[0])
        d = modes.on_sample(self.mode, cmd.mode, m.valid, False, False, self.cfg.algorithm)
        self.mode = d.loop_mode
        self.sample_t_s, self.sample_step = m.t_s, m.step
        for a in d.alarms:
            self._alarm(a, m.t_s)
        if d.published != self.published_mode:
            text = (f"mode {d.published} ({self.cfg.algorithm}): its first state" if self.published_mode is None
                    else f"mode {self.published_mode} -> {d.published} ({self.cfg.algorithm}, loop {cmd.loop[0]})")
            self._event("mode-change", text, m.t_s, m.step, detail=d.published)
            self.published_mode = d.published
        rates = pump_rates_ml_per_h(up, ur, self.pumps[PROPOFOL], self.pumps[REMIFENTANIL])
        for drug, rate, present in zip(DRUGS, rates, (have_p, have_r)):
            if present and not self.leases[drug].standby:  # a pump another controller holds is not commanded
                fields = dict(controller_id=self.cfg.dev_id, t_s=m.t_s, step=m.step, action="rate",
                              rate_ml_per_h=rate, ttl_s=self.cfg.ttl_s)
                self.last_cmds[drug] = fields
                self._send(drug, fields)
            else:
                self.last_cmds.pop(drug, None)
        state: dict[str, Any] | None = None
        schema = ""
        if self.cfg.clock == "wall" and (exported := ctrl.export_state()) is not None:
            state, schema = encode_state(exported)
        self.taken.append((m.t_s, m.step, m.bis, m.valid, delivered[PROPOFOL]))
        published = self.node.publish(
            self.state_key, ControllerState, t_s=m.t_s, step=m.step, algorithm=self.cfg.algorithm, mode=d.published,
            target_bis=ctrl.target_bis, requested_rate_mg_per_s=up, requested_remifentanil_rate_mg_per_s=ur / 1000.0,
            input_bis=m.bis, input_bis_valid=m.valid, input_bis_seq=m.seq,
            input_delivered_mg_per_s=delivered[PROPOFOL],
            input_remifentanil_delivered_mg_per_s=delivered[REMIFENTANIL],
            internal_state=UNSET if state is None else state, state_schema=schema)
        assert isinstance(published, ControllerState)
        self.last_state = published
        if not self.taken_stamps_us[0]:
            self.taken_stamps_us[0] = published.stamp_us
        self.taken_stamps_us[1] = published.stamp_us

    def _send(self, drug: str, fields: dict[str, Any]) -> None:
        pump = self.routes.source(drug)
        if pump is None:
            return
        signer = self.signer
        make: type[Message] = PumpCommand
        if signer is not None:
            make = cast(type[Message], lambda **kw: signer.sign(PumpCommand(**kw)))
        self.node.publish(keys.pump_command(self.cfg.room, pump), make, now=True, **fields)

    # -- operator -------------------------------------------------------------------------------------------
    def _on_operator(self, key: str, op: OperatorCommand) -> None:
        if op.action == "ack-alarm":
            return
        lim = self.cfg.limits
        why = ops.sender_refusal(op, keys.parse(key)[2], lim)
        if not why and self.verifier is not None:
            why = self.verifier.verify(op) or ""
        if not why and op.action != "set-target-bis":
            why = f"a two-drug controller ({self.cfg.algorithm}) takes set-target-bis only"
        if not why and not lim.target_bis_min <= op.value <= lim.target_bis_max:
            why = f"target BIS {op.value:g} outside the clinical range {lim.target_bis_min:g}-{lim.target_bis_max:g}"
        if not why and self.ctrl is None:
            why = "the loop is not built yet"
        if why:
            log.error("operator command %s from %s refused: %s", op.action, op.source, why)
            if self.refused_ops.occur(time.monotonic()):
                self._alarm(modes.operator_refused(op.source, op.seq, op.action, why), self.sample_t_s)
            return
        assert self.ctrl is not None
        self.ctrl.set_target_bis(op.value)
        self._publish_parameters()
        self._event("operator-command", f"{op.source}: target BIS {op.value:g}", self.sample_t_s, self.sample_step,
                    op.value, op.action)
        self._event("target-change", f"target BIS set to {op.value:g} by {op.source}", self.sample_t_s,
                    self.sample_step, op.value, "target-bis")

    # -- life cycle -----------------------------------------------------------------------------------------
    def tick(self) -> float:
        now = time.monotonic()
        if self.case_ended_at is not None:
            left = self.case_ended_at + END_LINGER_S - now
            if left <= 0:
                log.info("case over: controller %s exits", self.cfg.dev_id)
                self.node.stop.set()
            return max(0.0, min(left, 0.2))
        if self.refused_ops.quiet(now, modes.OPERATOR_QUIET_S):
            self._alarm(modes.operator_refusals_ended(0), self.sample_t_s)
        if self.cfg.clock == "wall" and self.ctrl is not None:
            for drug in DRUGS:
                dev = self.routes.source(drug)
                if dev is not None and self.in_loop[drug] and now - self.last_status_s[drug] > self.cfg.pump_silent_s:
                    self._pump_out(drug, dev, f"silent for {self.cfg.pump_silent_s:g} s (no status)")
        if any(k not in self.discovery.selected for k in ("patient", "monitor")) \
                or any(d not in self.routes.selected for d in DRUGS):
            self._discover()
            return 0.05
        return 0.2

def main(cfg: MisoNodeConfig) -> None:
    MisoNode(cfg).run()
