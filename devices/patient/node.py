"""Patient device process: the patient core on Zenoh.

Publishes PatientState (simulation truth: concentrations, the drug effect's BIS and the stimulation its
disturbance profile adds, `--disturbance`) and steps on the infusion the pump reports as delivered. The case's
start and end are CaseEvents on its `case-event` key (the end also ends the pump and the controller). At the last
step it puts case-end and only then, once its pump reports itself stopped (or after `END_WAIT_S` without that),
its end-of-case state: a command decided on that state's reading always finds the pump stopped (refused).
sim clock: step k+1 only once the pump's status for step k has arrived (lockstep; the state is
re-sent every 0.2 s while waiting, so late joiners catch up). wall clock: a timer at dt/speed
uses the latest delivered rate (0 while no pump is present).

It follows one pump per drug it takes (`PumpRoles`): a propofol pump (`--pump ID`, else the room's), and with
`--remifentanil-pump ID` (or `any`: the room's) a remifentanil pump as well; pumps are told apart by the drug
every PumpStatus names. Statuses on any other pump's key, naming another source, or naming another drug than
the one their pump is followed for are ignored (counted, a rate-limited log line). Only statuses for steps
from the next one to `DELIVERED_WINDOW_STEPS` ahead are kept: the network cannot grow its memory.

Two drugs: which drugs the patient takes is settled when it starts (`--remifentanil-pump`; without it the
patient is propofol-only and is today's patient, bit for bit: `PatientBatch`). With a remifentanil pump it
steps `mcps.core.twodrug.TwoDrugBatch` (propofol mg/s as delivered, remifentanil ug/s = delivered mg/s x
1000; BIS from the Bouillon 2004 surface around its own propofol Hill curve) and fills PatientState's
remifentanil Cp and Ce (ng/mL). sim clock: step k+1 once every pump it follows has reported step k (a
two-drug patient waits for both). wall clock: the latest delivered rate of each (0 while its pump is absent).
At the case's end the end-of-case state waits for every pump it follows to report itself stopped. A
restarted two-drug patient resumes from both pumps' delivery histories when both are named by id.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from types import TracebackType

import numpy as np

from devices.monitor.model import disturbance_by_name
from devices.patient.model import DEFAULT_TRUTH, PatientBatch, PatientTraits, truth_patient, two_drug_truth
from mcps.core import keys
from mcps.core.messages import PROPOFOL, REMIFENTANIL, CaseEvent, PatientState, PumpStatus
from mcps.core.minto import DEFAULT_REMIFENTANIL_MODEL
from mcps.core.net import DEFAULT_DT_S, Node, ZenohOptions, token_seen
from mcps.core.ratelimit import RateLimitedLog
from mcps.core.twodrug import TwoDrugBatch

log = logging.getLogger("mcps.patient")

DEFAULT_DURATION_S = 1200.0  # a case's length unless told otherwise: the seed paper's 20 minutes
DELIVERED_WINDOW_STEPS = 8  # sim: pump statuses kept for steps k .. k + this - 1 (the pump is at most one ahead)
STIMULATION_TABLE_STEPS = 1_000_000  # steps whose stimulation is computed at start (8 MB at most)
END_WAIT_S = 2.0  # wall s the end-of-case state waits after case-end for the pump's stopped status (then goes anyway)
ANY_PUMP = "any"  # --remifentanil-pump any: the room's pump whose status names remifentanil
UG_PER_MG = 1000.0  # remifentanil: the pump delivers mg/s, the two-drug core takes ug/s


@dataclass(frozen=True, kw_only=True)
class PatientNodeConfig:
    """What a patient process runs: whom (`traits`, the one positional field), where and how fast."""

    traits: PatientTraits = field(kw_only=False)
    room: str = keys.DEFAULT_ROOM
    dev_id: str = "patient1"
    dt_s: float = DEFAULT_DT_S
    clock: str = "wall"
    speed: float = 1.0
    duration_s: float = DEFAULT_DURATION_S
    net: ZenohOptions = field(default_factory=ZenohOptions)
    await_recorder: bool = False
    resend_s: float = 0.2
    pump_id: str = ""  # the propofol pump it follows ("": the room's)
    remifentanil_pump: str = ""  # its remifentanil pump ("": none, propofol-only; ANY_PUMP: the room's; else an id)
    remifentanil_model: str = DEFAULT_REMIFENTANIL_MODEL  # remifentanil PK of a two-drug patient (mcps.core.minto)
    disturbance: str = "none"  # the stimulation profile added to its BIS (devices.monitor.model.disturbance_by_name)
    truth: str = DEFAULT_TRUTH  # its PK-PD model (devices.patient.model.TRUTH_MODELS); schnider: Table 1's patient
    truth_seed: int | None = None  # draws the truth model's variability (None: its typical values)

    @property
    def two_drug(self) -> bool:
        return bool(self.remifentanil_pump)

    def truth_text(self) -> str:
        """The truth model as its record names it: "eleveld (drawn, seed 3)", "eleveld (typical)", "schnider"."""
        if self.truth == DEFAULT_TRUTH:
            return self.truth
        return f"{self.truth} (" + ("typical" if self.truth_seed is None else f"drawn, seed {self.truth_seed}") + ")"


@dataclass
class PumpRoles:
    """Which pump the patient follows for each drug it takes: propofol always, remifentanil when two-drug.

    A role with a configured id follows that pump alone (a status of it naming another drug is ignored). A
    role without one binds, and keeps (a pump appearing later does not take it over):
    - a propofol-only patient's propofol: the room's single pump once it is the only one alive (a guess,
      dropped if a status of it names another drug), as before two drugs;
    - either: the first pump whose status names the role's drug and that the other role does not follow
      (with or without its liveliness token seen). A two-drug patient binds by the drugs named alone: in a
      room of two pumps a guess from presence could hold the wrong one while the other's status is dropped.
    `named` keeps the drug of alive pumps only (forgotten with their token), so the presence guess never
    takes a pump known to carry another drug; it is bounded by the room's pumps."""

    propofol: str = ""  # configured propofol pump ("": the room's)
    remifentanil: str | None = None  # None: propofol-only; ANY_PUMP: the room's; else an id
    alive: set[str] = field(default_factory=set)
    named: dict[str, str] = field(default_factory=dict)  # alive pump -> the drug its last status named
    bound: dict[str, str] = field(default_factory=dict)  # drug -> the pump followed for it
    guessed: bool = False  # propofol bound by presence alone, before a status named its drug

    def __post_init__(self) -> None:
        self.drugs: tuple[str, ...] = (PROPOFOL,) if self.remifentanil is None else (PROPOFOL, REMIFENTANIL)
        self.configured = {PROPOFOL: self.propofol, REMIFENTANIL: "" if self.remifentanil in (None, ANY_PUMP)
                           else str(self.remifentanil)}
        self.bound = {d: c for d, c in self.configured.items() if c and d in self.drugs}

    def following(self, drug: str = PROPOFOL) -> str:
        return self.bound.get(drug, "")

    def presence(self, pump_id: str, is_alive: bool) -> str:
        """A pump's liveliness; returns the id newly bound for propofol ("" when no binding changed)."""
        if is_alive:
            self.alive.add(pump_id)
        else:
            self.alive.discard(pump_id)
            self.named.pop(pump_id, None)
        if self.remifentanil is None and PROPOFOL not in self.bound and len(self.alive) == 1:
            (only,) = self.alive
            if self.named.get(only, PROPOFOL) == PROPOFOL and only not in self.bound.values():
                self.bound[PROPOFOL], self.guessed = only, True
                return only
        return ""

    def role(self, pump_id: str, drug: str) -> tuple[str, str, str]:
        """(the drug a status of `pump_id` naming `drug` is followed for, "", ""), or ("", the reason for the
        log's count: "other pump" or "wrong drug", why it is not, for a person)."""
        if self.bound.get(drug) == pump_id:
            self.guessed = False  # confirmed, if it was a guess
            return drug, "", ""
        if pump_id in self.alive:
            self.named[pump_id] = drug
        for d, p in list(self.bound.items()):
            if p != pump_id:
                continue
            if d == PROPOFOL and self.guessed:  # the room's single pump was not the propofol pump
                del self.bound[PROPOFOL]
                self.guessed = False
                continue
            return "", "wrong drug", f"it names {drug[:64]!r} and is followed as the {d} pump"
        if drug not in self.drugs:
            return "", "wrong drug", f"it names {drug[:64]!r}, a drug this patient does not take"
        if drug in self.bound:
            return "", "other pump", f"following {self.bound[drug]} for {drug}"
        self.bound[drug] = pump_id  # the first status naming the drug from a pump no other role follows
        return drug, "", ""


def demographics(t: PatientTraits) -> dict[str, str]:
    """What the patient record tells a controller: id and demographics (not the hidden PD)."""
    return {"patient": t.id, "age_yr": repr(t.age_yr), "height_cm": repr(t.height_cm),
            "weight_kg": repr(t.weight_kg), "sex": t.sex}


def patient_core(cfg: PatientNodeConfig) -> PatientBatch | TwoDrugBatch:
    """The one-patient core of `cfg`: its traits under its truth model (as `mcps.app.trial` builds a batch);
    with a remifentanil pump the two-drug core on the same propofol truth (an "eleveld" truth is refused:
    `devices.patient.model.two_drug_truth`)."""
    if cfg.two_drug:
        p = two_drug_truth(cfg.traits, cfg.truth, cfg.truth_seed)
        pks = None if cfg.truth == DEFAULT_TRUTH else (p.pk,)
        return TwoDrugBatch((p.traits,), cfg.dt_s, pks=pks, remifentanil_model=cfg.remifentanil_model)
    if cfg.truth == DEFAULT_TRUTH and cfg.truth_seed is None:
        return PatientBatch((cfg.traits,), cfg.dt_s)
    return PatientBatch.from_population([truth_patient(cfg.traits, cfg.truth, cfg.truth_seed)], cfg.dt_s)


class PatientNode:
    """The patient core on Zenoh; a context manager that closes its node."""

    def __init__(self, cfg: PatientNodeConfig) -> None:
        self.cfg = cfg
        self.stimulation = disturbance_by_name(cfg.disturbance)
        self.core = patient_core(cfg)
        self.one: PatientBatch | None = self.core if isinstance(self.core, PatientBatch) else None  # propofol-only
        self.two: TwoDrugBatch | None = self.core if isinstance(self.core, TwoDrugBatch) else None
        self.told: set[str] = set()  # the case events sent (case-start, case-end: once each)
        self.k = 0
        self.k0 = 0  # first step of this process (a restarted patient resumes mid-case)
        self.steps = int(round(cfg.duration_s / cfg.dt_s))
        # the stimulation at each step's time, computed once (`Disturbance.array`: element for element `at`); a
        # step beyond the table (a case longer than STIMULATION_TABLE_STEPS) asks the profile itself
        k_s = np.arange(min(self.steps, STIMULATION_TABLE_STEPS) + 1, dtype=float)
        self.stimulation_bis: np.ndarray = self.stimulation.array(k_s * cfg.dt_s)  # [k]: at step k
        self.state_key = keys.patient_state(cfg.room, cfg.dev_id)
        self.delivered: dict[int, float] = {}  # sim: step -> propofol mg/s delivered over [k, k+1]
        self.delivered_remi: dict[int, float] = {}  # sim, two-drug: step -> remifentanil mg/s over [k, k+1]
        self.latest_rate = 0.0  # wall: propofol mg/s
        self.latest_remi = 0.0  # wall, two-drug: remifentanil mg/s
        self.pumps_alive: set[str] = set()
        self.roles = PumpRoles(cfg.pump_id, cfg.remifentanil_pump or None)
        self.stopped: set[str] = set()  # the drugs whose pump reported itself stopped after case-end
        self.pumps_followed_logged: set[str] = set()  # the drugs whose pump's first status was logged
        self.ignored = RateLimitedLog(log)  # statuses of another pump, or for steps out of the window
        self.t0 = time.monotonic()
        self.last_sent = 0.0
        self.end_wait_until: float | None = None  # case-end put: the end-of-case state waits until then at most
        self.ended = False  # the end-of-case state published
        two = {"drugs": ",".join(self.roles.drugs), "remifentanil_model": cfg.remifentanil_model} if self.two else {}
        self.node = Node("patient", cfg.dev_id, cfg.room, cfg.net, clock=cfg.clock, dt_s=cfg.dt_s,
                         detail=demographics(cfg.traits) | {"truth": cfg.truth_text()} | two,
                         await_recorder=cfg.await_recorder)
        with self.node.closing_on_error():
            self.node.subscribe(keys.any_of(cfg.room, "pump", "status"), PumpStatus, self._on_pump)
            self.node.watch_presence(keys.alive(cfg.room, "pump", "*"), self._on_presence)
            if cfg.clock == "wall":
                self._rebuild_from_pump()
            self.node.announce()

    def __enter__(self) -> PatientNode:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.node.close()

    def _rebuild_from_pump(self) -> None:
        """A restarted patient process resumes the case: its drug state follows from what the pump delivered
        (a two-drug patient's from both pumps' histories, when both are named: a history does not name its
        drug)."""
        # a fresh session knows no routes yet: wait (briefly) until a pump of the room is visible
        token_seen(self.node.session, keys.alive(self.cfg.room, "pump", "*"), time.monotonic() + 2.0)
        hist = self.node.query_history(keys.pump_history(self.cfg.room, self.cfg.pump_id or "*"), timeout_s=1.0)
        if hist is None or not any(hist.delivered_mg_per_s) or abs(hist.dt_s - self.cfg.dt_s) > 1e-9:
            return  # no case under way (nothing delivered yet)
        if self.one is not None:
            for r in hist.delivered_mg_per_s:
                self.one.step(np.array([r]))
        elif self.two is not None:
            remi = self.roles.configured[REMIFENTANIL]
            rh = self.node.query_history(keys.pump_history(self.cfg.room, remi), timeout_s=1.0) if (
                remi and self.cfg.pump_id) else None
            if rh is None or abs(rh.dt_s - self.cfg.dt_s) > 1e-9:
                log.warning("not resuming the case: a two-drug patient resumes from both pumps' histories, and "
                            "needs both pumps named (--pump, --remifentanil-pump) and answering")
                return
            r_mg = rh.delivered_mg_per_s
            for i, p in enumerate(hist.delivered_mg_per_s):
                self.two.step(np.array([p]), np.array([(r_mg[i] if i < len(r_mg) else 0.0) * UG_PER_MG]))
        self.k = len(hist.delivered_mg_per_s)
        self.k0 = self.k
        log.warning("resumed the case at step %d from the pump's delivery history", self.k)

    def _on_presence(self, key: str, alive: bool) -> None:
        dev = keys.parse(key)[2]
        if bound := self.roles.presence(dev, alive):
            log.info("following pump %s", bound)
        (self.pumps_alive.add if alive else self.pumps_alive.discard)(dev)
        if self.roles.following(PROPOFOL) not in self.pumps_alive:
            self.latest_rate = 0.0  # a pump that is gone delivers nothing
        if self.roles.following(REMIFENTANIL) not in self.pumps_alive:
            self.latest_remi = 0.0

    def _on_pump(self, key: str, st: PumpStatus) -> None:
        dev = keys.parse(key)[2]
        if st.source != dev:
            drug, reason, why = "", "other pump", "not its own key"
        else:
            drug, reason, why = self.roles.role(dev, st.drug)
        if not drug:
            self.ignored(reason, logging.WARNING, "ignoring the status of %s on %s (%s; following %s)",
                         st.source[:64], key[:200], why,
                         ", ".join(f"{p} for {d}" for d, p in self.roles.bound.items()) or "no pump yet")
            return
        if drug not in self.pumps_followed_logged:
            self.pumps_followed_logged.add(drug)
            log.info("following pump %s for %s", dev, drug)
        if self.end_wait_until is not None:  # case-end put: waiting for its pumps to say they stopped
            if st.state == "stopped":
                self.stopped.add(drug)
                if self.stopped >= set(self.roles.bound):
                    self._finish()
            return
        remi = drug == REMIFENTANIL
        if remi:
            self.latest_remi = st.delivered_mg_per_s
        else:
            self.latest_rate = st.delivered_mg_per_s
        if self.cfg.clock == "sim" and st.step >= self.k:
            if st.step >= self.k + DELIVERED_WINDOW_STEPS:
                self.ignored("out of window", logging.WARNING, "ignoring the %s pump's status for step %d (at step %d)",
                             drug, st.step, self.k)
                return
            (self.delivered_remi if remi else self.delivered)[st.step] = st.delivered_mg_per_s
            self._advance_sim()

    def _stimulation(self, t_s: float) -> float:
        """The stimulation profile's BIS at step k's time `t_s`."""
        k = self.k
        return self.stimulation_bis.item(k) if 0 <= k < len(self.stimulation_bis) else self.stimulation.at(t_s)

    def _publish(self, end: bool = False) -> None:
        x = self.core.x[0].tolist()
        t_s = self.k * self.cfg.dt_s
        if self.two is not None:
            xr = self.two.xr[0].tolist()
            self.node.publish(self.state_key, PatientState,
                              t_s=t_s, step=self.k, cp_ug_per_ml=float(max(x[0], 0.0)),
                              ce_ug_per_ml=float(max(x[3], 0.0)), bis_true=float(self.core.bis()[0]),
                              stimulation_bis=self._stimulation(t_s), cp_remifentanil_ng_per_ml=float(max(xr[0], 0.0)),
                              ce_remifentanil_ng_per_ml=float(max(xr[3], 0.0)), end_of_case=end)
        else:
            self.node.publish(self.state_key, PatientState,
                              t_s=t_s, step=self.k, cp_ug_per_ml=float(max(x[0], 0.0)),
                              ce_ug_per_ml=float(max(x[3], 0.0)), bis_true=float(self.core.bis()[0]),
                              stimulation_bis=self._stimulation(t_s), end_of_case=end)
        self.last_sent = time.monotonic()
        if "case-start" not in self.told:
            t = self.cfg.traits
            what = ("case started" if self.k == 0 else f"case resumed at step {self.k} by a restarted patient")
            self._event("case-start", f"{what}: patient {t.id} ({t.age_yr:g} y, {t.height_cm:g} cm, "
                                      f"{t.weight_kg:g} kg, {t.sex}), {self.cfg.duration_s / 60.0:g} min, "
                                      f"stimulation {self.cfg.disturbance}", self.cfg.duration_s, t.id)

    def _begin_end(self) -> None:
        """The case's last step reached: case-end now (the pump stops on it), the end-of-case state once the
        pump's stopped status arrives (`_finish`) or `END_WAIT_S` has passed (`_end_due`)."""
        if self.end_wait_until is None:
            t_s = self.k * self.cfg.dt_s
            self._event("case-end", f"case ended at {t_s / 60.0:g} min (step {self.k})", t_s, self.cfg.traits.id)
            self.end_wait_until = time.monotonic() + END_WAIT_S

    def _finish(self) -> None:
        """The end-of-case state, once; the process then ends."""
        if not self.ended:
            self.ended = True
            self._publish(end=True)
            self.node.stop.set()

    def _end_due(self, now: float) -> float:
        assert self.end_wait_until is not None
        if now < self.end_wait_until:
            return self.end_wait_until - now
        log.warning("no stopped status from pump %s within %g s of the case end: ending the case anyway",
                    ", ".join(p for d, p in self.roles.bound.items() if d not in self.stopped) or "(none bound)",
                    END_WAIT_S)
        self._finish()
        return 0.0

    def _event(self, kind: str, text: str, value: float, detail: str) -> None:
        """A case event of the patient's (once per kind): case-start, case-end."""
        self.told.add(kind)
        self.node.publish(keys.case_events(self.cfg.room, self.cfg.dev_id, "patient"), CaseEvent,
                          t_s=self.k * self.cfg.dt_s, step=self.k, kind=kind, text=text, value=value,
                          detail=detail[:64])

    def _advance_sim(self) -> None:
        one, two = self.one, self.two
        while self.k in self.delivered and self.k < self.steps:
            if one is not None:
                one.step(np.array([self.delivered.pop(self.k)]))
            elif two is not None and self.k in self.delivered_remi:  # a two-drug patient steps once both pumps delivered step k
                two.step(np.array([self.delivered.pop(self.k)]),
                         np.array([self.delivered_remi.pop(self.k) * UG_PER_MG]))
            else:
                return
            self.k += 1
            if self.k < self.steps:
                self._publish()
            else:
                self._begin_end()

    def tick(self) -> float:
        now = time.monotonic()
        if self.end_wait_until is not None:
            return self._end_due(now)
        if self.cfg.clock == "sim":
            if now - self.last_sent >= self.cfg.resend_s:
                self._publish()
            return self.cfg.resend_s
        period = self.cfg.dt_s / self.cfg.speed
        due = self.t0 + (self.k - self.k0) * period
        if now >= due:
            if self.k > self.k0:
                if self.one is not None:
                    self.one.step(np.array([self.latest_rate]))
                elif self.two is not None:
                    self.two.step(np.array([self.latest_rate]), np.array([self.latest_remi * UG_PER_MG]))
            if self.k >= self.steps:
                self._begin_end()
                return self._end_due(time.monotonic())
            self._publish()
            self.k += 1
            return max(0.0, self.t0 + (self.k - self.k0) * period - time.monotonic())
        return due - now

    def run(self) -> None:
        """Step the case until its end or SIGINT/SIGTERM (the caller closes the node: `with PatientNode(...)`)."""
        with self.node.lock:
            self.t0 = time.monotonic()
            if self.cfg.clock == "sim":
                self._publish()
        self.node.run_until_stopped(self.tick)
        if self.k >= self.steps:
            time.sleep(0.2)  # let the last state reach its subscribers before closing


def main(cfg: PatientNodeConfig) -> None:
    with PatientNode(cfg) as patient:
        patient.run()
