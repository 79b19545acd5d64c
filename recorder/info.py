"""`mcps info`: what a recording holds, in one screen."""
from __future__ import annotations

import collections
import json
from dataclasses import dataclass

import numpy as np

from mcps.core.metrics import CaseMetrics, case_metrics
from recorder.reading import Recording


@dataclass
class Summary:
    duration_s: float
    complete: bool
    channels: list[tuple[str, str, int, float]]  # topic, type, count, rate Hz
    gaps: list[dict]
    alarms: list[dict]
    presence: list[tuple[float, str, str]]        # t_s, event, key
    devices: dict[str, dict]
    invalid: int
    metrics: CaseMetrics | None
    session: dict


def case_series(rec: Recording) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(t_s, measured BIS, delivered mg/s, dt) aligned on the BIS samples (first monitor, first pump)."""
    bis: dict[float, float] = {}
    for m in rec.of_type("BisMeasurement"):
        d = json.loads(m.data)
        bis.setdefault(round(d["t_s"], 6), d["bis"])
    status = [json.loads(m.data) for m in rec.of_type("PumpStatus")]
    if not bis or not status:
        return np.zeros(0), np.zeros(0), np.zeros(0), 1.0
    t = np.array(sorted(bis))
    st_t = np.array([s["t_s"] for s in status])
    st_r = np.array([s["delivered_mg_per_s"] for s in status])
    order = np.argsort(st_t, kind="stable")
    st_t, st_r = st_t[order], st_r[order]
    idx = np.clip(np.searchsorted(st_t, t, side="right") - 1, 0, len(st_t) - 1)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    return t, np.array([bis[k] for k in t]), st_r[idx], dt


def summarise(rec: Recording) -> Summary:
    t0 = rec.messages[0].log_time if rec.messages else 0
    t1 = rec.messages[-1].log_time if rec.messages else 0
    dur = (t1 - t0) / 1e9
    counts = collections.Counter((m.topic, m.channel_metadata.get("type", ""), m.encoding) for m in rec.messages)
    channels = [(topic + ("  [invalid]" if enc != "json" else ""), typ, n, n / dur if dur > 0 else 0.0)
                for (topic, typ, enc), n in sorted(counts.items())]
    gaps, presence, alarms = [], [], []
    invalid = 0
    for m in rec.of_type("RecorderEvent"):
        ev = json.loads(m.data)
        ts = (m.log_time - t0) / 1e9
        if ev["kind"] == "gap":
            gaps.append({"t_s": ts, "key": ev["key"], "detail": ev["detail"], "missing": ev["missing_count"]})
        elif ev["kind"] in ("device-joined", "device-left"):
            presence.append((ts, ev["kind"], ev["key"]))
        elif ev["kind"] == "invalid-message":
            invalid += 1
    for m in rec.of_type("Alarm"):
        a = json.loads(m.data)
        alarms.append({"t_s": a["t_s"], "priority": a["priority"], "condition": a["condition"], "text": a["text"],
                       "active": a["active"], "source": a["source"]})
    devices = {name.split("/", 1)[1]: d for name, d in rec.metadata if name.startswith("device/")}
    t, bis, rate, dt = case_series(rec)
    metrics = case_metrics(t, bis, rate, dt) if len(t) > 60 else None
    return Summary(dur, rec.complete, channels, gaps, alarms, presence, devices, invalid, metrics, rec.meta("session"))
