"""`mcps info`: what a recording holds, in one screen. Every message is read through the project's one
typed decoder (`Recording.typed`); a payload that does not validate is counted, never trusted.

Every pump is summarised with the drug and concentration its statuses name and the dose it delivered
(`pump_doses`: remifentanil in ug); the case series and its metrics are the propofol pumps' (a two-drug
case's remifentanil pump has its own line, never a share of the propofol rate).

Durations, rates and the times of gaps and presence changes are in the file's time base: case time in a
lockstep recording (its MCAP log times are case time: a 60-minute 1 Hz case lasts 3600 s at 1 Hz, and
times are case seconds), receive time (seconds from the first message) in a wall-clock one."""
from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np

from mcps.core import keys
from mcps.core.messages import (
    Alarm,
    BisMeasurement,
    ControllerState,
    Modes,
    PatientState,
    PumpStatus,
    RecorderEvent,
    none_if_unset,
)
from mcps.core.metrics import CaseMetrics, case_metrics
from recorder.reading import CLOCK_CONFLICT, Recording

MIN_METRIC_SAMPLES = 60  # fewer BIS samples than this: no case metrics
METRICS_BASIS = "measured BIS"  # what a recording's metrics are computed on: the monitor's readings
ASSUMED_TARGET_BIS = 50.0       # when no controller state names a BIS target (TCI): said in the basis
MAX_LOST_SAMPLES = 86_400       # missing readings filled in as signal lost, at most (a day at 1 Hz; bounds memory)
PROPOFOL, REMIFENTANIL = "propofol", "remifentanil"  # the drug names of the pumps' drug library
UG_PER_MG = 1000.0              # remifentanil is dosed in ug (the pumps count every drug in mg)

# How a case reads, the same in the Rerun view and the HTML record (both import these):
# the BIS band is the target in force +- TARGET_BAND_BIS, following every target change. It is the band the
# induction metrics score (TT: first BIS < T0 + 5; ST10: stays within T0 +- 5), so what the plot shows and
# what the table counts agree; a fixed 40-60 band would say "on target" at BIS 58 with a target of 45.
TARGET_BAND_BIS = 5.0
# the controller's mode, one colour each (RGB 0-255): green closed loop, blue TCI, orange the loop open on
# the model, amber a held rate, purple the operator's pause, slate a standby, greys while nothing is dosed
MODE_COLOURS: dict[str, tuple[int, int, int]] = {
    Modes.WAITING_FOR_DEVICES: (110, 110, 110), Modes.WAITING_FOR_BIS: (150, 150, 150),
    Modes.CLOSED_LOOP: (44, 160, 44), Modes.FALLBACK: (255, 127, 14), Modes.HOLD_LAST_RATE: (214, 160, 20),
    Modes.TCI: (23, 150, 190), Modes.PAUSED: (148, 103, 189), Modes.STANDBY: (70, 100, 160)}
UNKNOWN_MODE_COLOUR = (127, 127, 127)


def mode_hex(mode: str) -> str:
    """A mode's colour as #rrggbb (matplotlib, HTML)."""
    r, g, b = MODE_COLOURS.get(mode, UNKNOWN_MODE_COLOUR)
    return f"#{r:02x}{g:02x}{b:02x}"


def target_band(target_bis: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) BIS of the band around a target in force (NaN where there is none)."""
    t = np.asarray(target_bis, dtype=float)
    return t - TARGET_BAND_BIS, t + TARGET_BAND_BIS


@dataclass(frozen=True)
class Gap:
    t_s: float     # case seconds (lockstep), or seconds from the recording's first message (receive time)
    key: str
    detail: str
    missing: int   # messages missing by sequence number


@dataclass(frozen=True)
class Presence:
    t_s: float     # case seconds (lockstep), or seconds from the recording's first message (receive time)
    event: str     # device-joined | device-left
    key: str       # the device's liveliness key


@dataclass(frozen=True)
class PumpDose:
    """One pump of a recording: its drug and syringe concentration (as its statuses name them) and what it
    delivered up to the patient's end of case: the sum of its runs' counts (a pump restarted under the same id
    counts from 0 again; each run's last count is added), from `statuses` status messages."""

    key: str                       # the pump's status key
    pump: str                      # its id (`<room>.<id>` in a recording of several rooms)
    drug: str
    concentration_mg_per_ml: float
    infused_mg: float
    infused_ml: float
    statuses: int
    first_t_s: float               # case time of its first and last status
    last_t_s: float

    def dose_text(self, weight_kg: float | None = None) -> str:
        """The dose in the drug's unit: remifentanil in ug (ug/kg), any other drug in mg (mg/kg)."""
        return dose_text(self.drug, self.infused_mg, weight_kg)


def dose_text(drug: str, mg: float, weight_kg: float | None = None) -> str:
    """A drug's dose as a clinician writes it: remifentanil in ug (and ug/kg), other drugs in mg (and mg/kg)."""
    if drug == REMIFENTANIL:
        ug = mg * UG_PER_MG
        return f"{ug:.0f} ug" + (f" ({ug / weight_kg:.2f} ug/kg)" if weight_kg else "")
    return f"{mg:.0f} mg" + (f" ({mg / weight_kg:.2f} mg/kg)" if weight_kg else "")


def concentration_text(drug: str, mg_per_ml: float) -> str:
    """A syringe's concentration in the drug's unit: remifentanil ug/mL, other drugs mg/mL."""
    return f"{mg_per_ml * UG_PER_MG:g} ug/mL" if drug == REMIFENTANIL else f"{mg_per_ml:g} mg/mL"


def pump_doses(rec: Recording, end_s: float = float("inf")) -> tuple[PumpDose, ...]:
    """Every pump of the recording (`PumpDose`), in key order; only statuses up to `end_s` (the patient's end
    of case, as `recorded_case` finds it) count."""
    by_key: dict[str, list[PumpStatus]] = collections.defaultdict(list)
    for d in rec.typed(PumpStatus):
        if d.msg.t_s <= end_s:
            by_key[d.rec.topic].append(d.msg)
    rooms = {p[0] for p in map(keys.device_key, by_key) if p is not None}
    out = []
    for key, statuses in sorted(by_key.items()):
        statuses.sort(key=lambda m: (m.t_s, m.seq))
        mg = ml = 0.0
        for prev, cur in zip(statuses, statuses[1:]):
            if cur.infused_mg < prev.infused_mg:  # a new run of the pump: the last one's count ended here
                mg, ml = mg + prev.infused_mg, ml + prev.infused_ml
        last = statuses[-1]
        parts = keys.device_key(key)
        pump = last.source if parts is None else (f"{parts[0]}.{parts[2]}" if len(rooms) > 1 else parts[2])
        out.append(PumpDose(key, pump, last.drug, last.concentration_mg_per_ml, mg + last.infused_mg,
                            ml + last.infused_ml, len(statuses), statuses[0].t_s, last.t_s))
    return tuple(out)


def patient_weight_kg(devices: dict[str, dict]) -> float | None:
    """The weight of the recording's (first) patient, from its DeviceInfo; None when not recorded."""
    for _, d in sorted(devices.items()):
        if d.get("kind") == "patient":
            try:
                w = float(d.get("detail.weight_kg", ""))
            except ValueError:
                continue
            if w > 0.0 and np.isfinite(w):
                return w
    return None


@dataclass(frozen=True)
class Summary:
    duration_s: float
    complete: bool
    channels: list[tuple[str, str, int, float]]  # topic, type, count, rate Hz
    gaps: list[Gap]
    alarms: list[Alarm]
    presence: list[Presence]
    devices: dict[str, dict]
    invalid: int        # messages the recorder refused (kept raw on channels marked invalid)
    undecodable: int    # recorded as valid but do not decode now (a damaged or altered file)
    metrics: CaseMetrics | None
    session: dict
    problem: str = ""   # why the recording is partial (where it ends), "" when complete
    time_base: str = "wall"  # "case": duration, rates and times in case time (a lockstep recording)
    start_s: float = 0.0     # case time of the first message (case time base), else 0
    clock_conflicts: list[str] = field(default_factory=list)  # devices that named another clock
    metrics_basis: str = METRICS_BASIS  # what `metrics` is computed on (and the target it assumed, if any)
    target0_bis: float | None = None    # the initial target T0 the induction metrics are relative to (None: no case)
    pumps: tuple[PumpDose, ...] = ()    # every pump, its drug and the dose it delivered up to the end of case

    def doses_mg(self) -> dict[str, float]:
        """The dose of each drug given (mg; remifentanil too: `dose_text` writes it in ug), summed over its pumps,
        in the order the pumps are named."""
        out: dict[str, float] = {}
        for p in self.pumps:
            out[p.drug] = out.get(p.drug, 0.0) + p.infused_mg
        return out


@dataclass(frozen=True)
class CaseSeries:
    """A recorded case on the monitor's sample grid (`dt_s`, from its first to its last reading before the
    patient's end of case): the measured BIS, its validity (false: invalid reading, or no reading at that
    time), the BIS target in force, the delivered rate; `basis` says what the metrics are computed on.
    `received` is true where a reading was recorded (false: the monitor sent nothing then); `end_s` is the
    patient's end of case (inf: none recorded); `in_charge` the ControllerStates of the controller in
    charge (standby states left out), in case-time order, and `target_recorded` whether one of them named a
    BIS target (false: the target is the assumed one)."""

    t_s: np.ndarray
    bis: np.ndarray            # NaN where no reading was recorded
    valid: np.ndarray
    target_bis: np.ndarray
    rate_mg_per_s: np.ndarray
    dt_s: float
    basis: str
    received: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    end_s: float = float("inf")
    in_charge: tuple[ControllerState, ...] = ()
    target_recorded: bool = False

    def metrics(self) -> CaseMetrics | None:
        """`mcps.core.metrics.case_metrics` of the series; None below MIN_METRIC_SAMPLES samples."""
        if len(self.t_s) <= MIN_METRIC_SAMPLES:
            return None
        return case_metrics(self.t_s, self.bis, self.valid, self.target_bis, self.rate_mg_per_s, self.dt_s)


def _in_force(times: np.ndarray, values: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The value of the latest (times <= at) entry at each time of `at` (the first entry before it)."""
    order = np.argsort(times, kind="stable")
    idx = np.clip(np.searchsorted(times[order], at, side="right") - 1, 0, len(times) - 1)
    return values[order][idx]


def recorded_case(rec: Recording) -> CaseSeries:
    """The case series of a recording (see CaseSeries). The first reading at each case time counts, whichever
    monitor sent it (a lockstep re-send repeats a step); a case time of the grid without any reading is
    invalid (signal lost: the monitor was gone). The target in force is the ControllerState.target_bis of the
    controller in charge (standby states ignored); when none carries one (TCI) the target is 50 and `basis`
    says so. The patient's end-of-case state closes the case: readings at or after it are not the case's
    (the in-process runner's last sample is the step before it). The delivered rate is the propofol pumps'
    (the metrics' dose is propofol's; a remifentanil pump's statuses are its own: `pump_doses`)."""
    states = tuple(sorted((d.msg for d in rec.typed(ControllerState) if d.msg.mode != Modes.STANDBY),
                          key=lambda m: m.t_s))
    end = [d.msg.t_s for d in rec.typed(PatientState) if d.msg.end_of_case]
    end_s = min(end) if end else float("inf")
    bis: dict[float, tuple[float, bool]] = {}
    for d in rec.typed(BisMeasurement):
        if d.msg.t_s < end_s:
            bis.setdefault(round(d.msg.t_s, 6), (d.msg.bis, d.msg.valid))
    status = [d.msg for d in rec.typed(PumpStatus) if d.msg.drug == PROPOFOL]  # (remifentanil: its own pump)
    empty = np.zeros(0)
    if not bis or not status:
        return CaseSeries(empty, empty, np.zeros(0, dtype=bool), empty, empty, 1.0, METRICS_BASIS,
                          np.zeros(0, dtype=bool), end_s, states, False)
    seen = np.array(sorted(bis))
    dt = float(np.median(np.diff(seen))) if len(seen) > 1 else 1.0
    k = np.round((seen - seen[0]) / dt).astype(np.int64)
    regular = len(np.unique(k)) == len(k) and np.allclose(seen, seen[0] + k * dt, rtol=0.0, atol=1e-6)
    if regular and k[-1] < 2 * len(seen) + MAX_LOST_SAMPLES:
        t = seen[0] + np.arange(int(k[-1]) + 1) * dt  # the regular grid, missing readings included
        t[k] = seen
    else:  # irregular readings (several monitors, a damaged file): only the readings themselves
        t = seen
    got = {ts: i for i, ts in enumerate(t.tolist())}
    values = np.full(len(t), np.nan)
    valid = np.zeros(len(t), dtype=bool)
    received = np.zeros(len(t), dtype=bool)
    for ts, (b, ok) in bis.items():
        i = got[ts]
        values[i], valid[i], received[i] = b, ok, True
    rate = _in_force(np.array([s.t_s for s in status]), np.array([s.delivered_mg_per_s for s in status]), t)
    targets = [(s.t_s, tb) for s in states if (tb := none_if_unset(s.target_bis)) is not None]
    basis = METRICS_BASIS
    if targets:
        target = _in_force(np.array([x[0] for x in targets]), np.array([x[1] for x in targets], dtype=float), t)
    else:
        target = np.full(len(t), ASSUMED_TARGET_BIS)
        basis += f", target {ASSUMED_TARGET_BIS:g} assumed (no BIS target recorded)"
    return CaseSeries(t, values, valid, target, rate, dt, basis, received, end_s, states, bool(targets))


def case_series(rec: Recording) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(t_s, measured BIS, delivered mg/s, dt) of `recorded_case` (NaN BIS where no reading was recorded;
    its validity and target: `recorded_case`)."""
    c = recorded_case(rec)
    return c.t_s, c.bis, c.rate_mg_per_s, c.dt_s


def recording_metrics(rec: Recording) -> tuple[CaseMetrics | None, str]:
    """The case's metrics (None: fewer than MIN_METRIC_SAMPLES readings) and what they are computed on."""
    c = recorded_case(rec)
    return c.metrics(), c.basis


def summarise(rec: Recording) -> Summary:
    t0 = rec.messages[0].log_time if rec.messages else 0
    t1 = rec.messages[-1].log_time if rec.messages else 0
    dur = (t1 - t0) / 1e9
    case = rec.time_base == "case"
    origin = 0 if case else t0  # case time is absolute; receive time counts from the first message
    counts = collections.Counter((m.topic, m.channel_metadata.get("type", ""), m.encoding) for m in rec.messages)
    channels = [(topic + ("  (refused: raw bytes)" if enc != "json" else ""), typ, n, n / dur if dur > 0 else 0.0)
                for (topic, typ, enc), n in sorted(counts.items())]
    gaps, presence = [], []
    invalid = 0
    for d in rec.typed(RecorderEvent):
        ev, ts = d.msg, (d.rec.log_time - origin) / 1e9
        if ev.kind == "gap":
            gaps.append(Gap(ts, ev.key, ev.detail, ev.missing_count))
        elif ev.kind in ("device-joined", "device-left"):
            presence.append(Presence(ts, ev.kind, ev.key))
        elif ev.kind == "invalid-message":
            invalid += 1
    devices = {name.split("/", 1)[1]: d for name, d in rec.metadata if name.startswith("device/")}
    series = recorded_case(rec)
    metrics, basis = series.metrics(), series.basis
    target0 = float(series.target_bis[0]) if series.target_bis.size else None
    conflicts = [d.get("detail", "") for name, d in rec.metadata if name.startswith(CLOCK_CONFLICT + "/")]
    return Summary(dur, rec.complete, channels, gaps, [d.msg for d in rec.typed(Alarm)], presence, devices, invalid,
                   len(rec.invalid()), metrics, rec.meta("session"), rec.problem, rec.time_base,
                   t0 / 1e9 if case else 0.0, conflicts, basis, target0, pump_doses(rec, series.end_s))
