"""`mcps info`: what a recording holds, in one screen. Every message is read through the project's one
typed decoder (`Recording.typed`); a payload that does not validate is counted, never trusted.

Durations, rates and the times of gaps and presence changes are in the file's time base: case time in a
lockstep recording (its MCAP log times are case time: a 60-minute 1 Hz case lasts 3600 s at 1 Hz, and
times are case seconds), receive time (seconds from the first message) in a wall-clock one."""
from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np

from mcps.core.messages import Alarm, BisMeasurement, PumpStatus, RecorderEvent
from mcps.core.metrics import CaseMetrics, case_metrics
from recorder.reading import CLOCK_CONFLICT, Recording

MIN_METRIC_SAMPLES = 60  # fewer BIS samples than this: no case metrics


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


def case_series(rec: Recording) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(t_s, measured BIS, delivered mg/s, dt) aligned on the BIS samples (the first sample at each case
    time, whichever monitor sent it; the pump rate in force at that time)."""
    bis: dict[float, float] = {}
    for d in rec.typed(BisMeasurement):
        bis.setdefault(round(d.msg.t_s, 6), d.msg.bis)
    status = [d.msg for d in rec.typed(PumpStatus)]
    if not bis or not status:
        return np.zeros(0), np.zeros(0), np.zeros(0), 1.0
    t = np.array(sorted(bis))
    st_t = np.array([s.t_s for s in status])
    st_r = np.array([s.delivered_mg_per_s for s in status])
    order = np.argsort(st_t, kind="stable")
    st_t, st_r = st_t[order], st_r[order]
    idx = np.clip(np.searchsorted(st_t, t, side="right") - 1, 0, len(st_t) - 1)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    return t, np.array([bis[k] for k in t]), st_r[idx], dt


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
    t, bis, rate, dt = case_series(rec)
    metrics = case_metrics(t, bis, rate, dt) if len(t) > MIN_METRIC_SAMPLES else None
    conflicts = [d.get("detail", "") for name, d in rec.metadata if name.startswith(CLOCK_CONFLICT + "/")]
    return Summary(dur, rec.complete, channels, gaps, [d.msg for d in rec.typed(Alarm)], presence, devices, invalid,
                   len(rec.invalid()), metrics, rec.meta("session"), rec.problem, rec.time_base,
                   t0 / 1e9 if case else 0.0, conflicts)
