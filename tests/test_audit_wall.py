"""`mcps audit` of a genuine wall-clock recording: the controller joined a case whose pump already had
history (all zeros at a fresh start) and warm-started from it, ending its induction scheduling; the audit
repeats that warm start from the recording (the controller's `warm_start` detail) and verifies every
state. Tampered copies (a command, the recorded warm start) are not verified."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mcps.app.audit import audit
from recorder.reading import Rec, load, rewrite


@pytest.fixture(scope="module")
def wall_recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wall")
    p = subprocess.run([sys.executable, "-m", "mcps", "up", "--clock", "wall", "--speed", "20", "--duration-min", "3",
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    found = sorted(out.glob("*/session.mcap"))
    assert len(found) == 1, list(out.iterdir())
    return found[0]


def _run_audit(path: Path) -> tuple[int, str]:
    p = subprocess.run([sys.executable, "-m", "mcps", "audit", str(path)], capture_output=True, text=True, timeout=120)
    assert "Traceback" not in p.stderr, p.stderr
    return p.returncode, p.stdout.strip()


def test_genuine_wall_clock_recording_is_verified_with_its_warm_start(wall_recording):
    rec = load(wall_recording)
    assert rec.complete
    configs = [json.loads(m.data) for m in rec.of_type("DeviceInfo") if "/controller/" in m.topic]
    warm = {c["detail"].get("warm_start", "") for c in configs}
    assert len(warm) == 1 and warm != {""}, warm  # the controller recorded the warm start it made
    assert json.loads(warm.pop())["steps"] >= 0
    states = len(rec.of_type("ControllerState"))
    code, out = _run_audit(wall_recording)
    assert code == 0, out
    assert out.startswith(f"verified: {states} of {states} recorded controller states"), out
    res = audit(rec)
    assert res.verified and res.samples == res.states == states and res.first_t_s is not None
    assert res.last_t_s is not None and res.last_t_s - res.first_t_s > 150  # the 3-minute case


def _tampered(src: Path, dst: Path, change) -> Path:
    rewrite(load(src), dst, change)
    return dst


def test_tampered_wall_clock_recordings_are_not_verified(wall_recording, tmp_path):
    rec = load(wall_recording)
    rates = [c for c in (json.loads(m.data) for m in rec.of_type("PumpCommand")) if c["action"] == "rate"]
    target = rates[len(rates) // 2]

    def command(m: Rec) -> bytes:
        if m.channel_metadata.get("type") == "PumpCommand":
            d = json.loads(m.data)
            if d["action"] == "rate" and d["t_s"] == target["t_s"]:
                d["rate_ml_per_h"] = d["rate_ml_per_h"] * 0.5 + 1.0
                return json.dumps(d).encode()
        return m.data

    def warm_start(m: Rec) -> bytes:
        if m.channel_metadata.get("type") == "DeviceInfo" and "/controller/" in m.topic:
            d = json.loads(m.data)
            w = json.loads(d["detail"]["warm_start"])
            w["steps"] += 1  # a history of another length: its digest does not match
            d["detail"]["warm_start"] = json.dumps(w)
            return json.dumps(d).encode()
        return m.data

    def no_warm_start(m: Rec) -> bytes:  # as if the controller had started from nothing: induction diverges
        if m.channel_metadata.get("type") == "DeviceInfo" and "/controller/" in m.topic:
            d = json.loads(m.data)
            del d["detail"]["warm_start"]
            return json.dumps(d).encode()
        return m.data

    for name, change, why in (("command", command, "recorded command"),
                              ("warm-start", warm_start, "warm-started from are not in the recording"),
                              ("no-warm-start", no_warm_start, "recorded command")):
        code, out = _run_audit(_tampered(wall_recording, tmp_path / f"{name}.mcap", change))
        assert code == 1 and out.startswith("NOT verified") and why in out, (name, out)
