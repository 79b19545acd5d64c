"""The same case gives the same metrics through `mcps simulate` and `mcps up` on the same basis: one 10-minute
lockstep case of patient 13 with BIS noise and the Struys stimulation, run as real processes and recorded
(read back by recorder.info), and in process (mcps.app.cli_sim). Then the recording altered as a monitor and an
operator would have changed it (electrode off, a lost monitor, set-target-bis 45): the metrics exclude and count
the lost signal and follow the target."""
from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from mcps.app.cli_sim import SimulateConfig, simulate_main
from mcps.app.sim import CaseResult
from mcps.app.up import CaseRunner, CaseSpec
from mcps.core.messages import BisMeasurement, ControllerState, Message, decode, encode
from mcps.core.metrics import CaseMetrics, case_metrics
from recorder.info import recorded_case, recording_metrics, summarise
from recorder.reading import Rec, load, rewrite

MINUTES = 10.0
TYPES: dict[str, type[Message]] = {"BisMeasurement": BisMeasurement, "ControllerState": ControllerState}  # what the alterations change


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    r = CaseRunner(CaseSpec(out_dir=tmp_path_factory.mktemp("case"), patient=13, duration_min=MINUTES, noise_seed=4,
                            disturbance="struys"))
    try:
        r.start()
        r.wait_end(timeout_s=180)
    finally:
        codes = r.stop()
    assert all(c == 0 for c in codes), f"exit codes {codes}"
    return r.mcap_path


def _simulated(basis: str) -> tuple[CaseResult, CaseMetrics]:
    result, metrics = simulate_main(SimulateConfig(patient="13", duration_min=MINUTES, noise_seed=4,
                                                   disturbance="struys", bis_basis=basis))
    return result, metrics[0]


def _equal(a: CaseMetrics, b: CaseMetrics) -> bool:
    return all(x == y or (math.isnan(x) and math.isnan(y)) for x, y in zip(a.as_dict().values(), b.as_dict().values()))


def test_simulate_and_up_give_the_same_metrics_on_the_measured_bis(recording):
    rec = load(recording)
    up, basis = recording_metrics(rec)
    assert basis == "measured BIS" and up is not None
    _, sim = _simulated("measured")
    assert _equal(up, sim), (up, sim)
    assert up.signal_lost_s == 0.0 and up.nadir_bis > 0.0
    _, noise_free = _simulated("noise-free")
    assert noise_free.iae_bis_min != sim.iae_bis_min  # the other basis is another number: naming it matters
    s = summarise(rec)
    assert s.metrics is not None and _equal(s.metrics, up)
    assert s.metrics_basis == "measured BIS"


def test_the_tables_of_simulate_and_info_show_the_same_rows_and_name_their_basis(recording):
    sim = subprocess.run([sys.executable, "-m", "mcps", "simulate", "--patient", "13", "--duration-min", str(MINUTES),
                          "--noise-seed", "4", "--disturbance", "struys", "--bis-basis", "measured"],
                         capture_output=True, text=True, timeout=120)
    assert sim.returncode == 0, sim.stderr
    assert "metrics on the measured BIS" in sim.stdout
    info = subprocess.run([sys.executable, "-m", "mcps", "info", str(recording)], capture_output=True, text=True,
                          timeout=120)
    assert info.returncode == 0, info.stderr

    def rows(text: str) -> list[str]:  # "│ IAE BIS·min   │   107.4 │" -> "IAE BIS·min|107.4"
        out = []
        for line in text.splitlines():
            cells = [c.strip() for c in line.split("│")[1:-1]]
            if len(cells) == 2 and cells[0] and cells[0] != "metric":
                out.append("|".join(cells))
        return out

    assert rows(sim.stdout) and rows(sim.stdout) == rows(info.stdout)[-len(rows(sim.stdout)):]


def _altered(src: Path, dst: Path, change) -> Path:
    rec = load(src)

    def transform(m: Rec) -> bytes:
        t = TYPES.get(m.channel_metadata.get("type", ""))
        if t is not None:
            msg = decode(m.data, t)
            new = change(msg)
            return encode(new) if new is not msg else m.data
        return m.data
    rewrite(rec, dst, transform)
    return dst


def test_an_electrode_off_span_is_signal_lost_time_not_a_nadir_of_zero(recording, tmp_path):
    off = (200.0, 320.0)

    def electrode_off(msg):
        if isinstance(msg, BisMeasurement) and off[0] <= msg.t_s < off[1]:
            return msgspec.structs.replace(msg, bis=0.0, signal_quality_pct=0.0, valid=False)
        return msg
    altered = load(_altered(recording, tmp_path / "off.mcap", electrode_off))
    m, basis = recording_metrics(altered)
    assert m is not None and basis == "measured BIS"
    assert m.signal_lost_s == 120.0 and m.nadir_bis > 30.0 and m.undershoot_bis < 15.0
    result, _ = _simulated("measured")
    t = result.t_s
    valid = ~((t >= off[0]) & (t < off[1]))
    ref = case_metrics(t, result.bis_measured[:, 0], valid, 50.0, result.rate_mg_per_s[:, 0], 1.0)
    assert _equal(m, ref)
    p = subprocess.run([sys.executable, "-m", "mcps", "info", str(altered.path)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0 and "signal lost s" in p.stdout and "120" in p.stdout


def test_readings_missing_from_the_record_count_as_signal_lost(recording, tmp_path):
    rec = load(recording)
    kept = [m for m in rec.messages if not (m.channel_metadata.get("type") == "BisMeasurement"
                                            and 400.0 <= json.loads(m.data)["t_s"] < 430.0)]
    rewrite(dataclasses.replace(rec, messages=kept), tmp_path / "gap.mcap")
    c = recorded_case(load(tmp_path / "gap.mcap"))
    assert len(c.t_s) == MINUTES * 60 and np.array_equal(c.t_s, np.arange(MINUTES * 60))
    assert not c.valid[400:430].any() and c.valid[:400].all() and np.isnan(c.bis[400:430]).all()
    m = c.metrics()
    assert m is not None and m.signal_lost_s == 30.0


def test_metrics_follow_the_recorded_target_and_say_when_they_assume_one(recording, tmp_path):
    def target_45(msg):
        if isinstance(msg, ControllerState) and msg.t_s >= 420.0:
            return msgspec.structs.replace(msg, target_bis=45.0)
        return msg
    c = recorded_case(load(_altered(recording, tmp_path / "t45.mcap", target_45)))
    assert (c.target_bis[c.t_s < 420] == 50.0).all() and (c.target_bis[c.t_s >= 420] == 45.0).all()
    m = c.metrics()
    result, sim = _simulated("measured")
    bis = result.bis_measured[:, 0]
    t = result.t_s
    by_hand = (np.sum(np.abs(50.0 - bis[t < 420])) + np.sum(np.abs(45.0 - bis[t >= 420]))) / 60.0
    assert m is not None and m.iae_bis_min == pytest.approx(by_hand) and m.iae_bis_min != sim.iae_bis_min

    def tci(msg):
        return msgspec.structs.replace(msg, target_bis=msgspec.UNSET) if isinstance(msg, ControllerState) else msg
    c = recorded_case(load(_altered(recording, tmp_path / "tci.mcap", tci)))
    assert (c.target_bis == 50.0).all() and "target 50 assumed" in c.basis


def test_readings_far_apart_are_scored_as_they_are_without_a_grid_to_fill(tmp_path):
    """A damaged or hostile file: 90 readings a second apart, then one at 10^9 s. Filling the grid between would
    take 10^9 samples; the series keeps the readings themselves (and the metrics stay finite)."""
    from mcps.core import keys
    from mcps.core.messages import PumpStatus
    from recorder.writer import McapSession, RecorderConfig
    s = McapSession(RecorderConfig(out=tmp_path / "far.mcap"))
    times = [*range(90), 1.0e9]
    for i, t in enumerate(times):
        s.write(keys.bis("or1", "monitor1"), "BisMeasurement", True, encode(BisMeasurement(
            source="monitor1", seq=i, stamp_us=i + 1, t_s=float(t), step=i, bis=50.0, signal_quality_pct=95.0,
            valid=True)), 1000 + i, i + 1, i)
    s.write(keys.pump_status("or1", "pump1"), "PumpStatus", True, encode(PumpStatus(
        source="pump1", seq=0, stamp_us=1, t_s=0.0, step=0, state="infusing", rate_ml_per_h=36.0,
        delivered_mg_per_s=0.1, infused_ml=0.0, infused_mg=0.0, remaining_ml=50.0, bolus_remaining_ml=0.0,
        lease_holder="controller1", alarms=[], drug="propofol", concentration_mg_per_ml=10.0)), 999, 1, 0)
    s.finish()
    c = recorded_case(load(s.paths[0]))
    assert list(c.t_s) == [float(t) for t in times] and c.valid.all()
    m = c.metrics()
    assert m is not None and m.iae_bis_min == 0.0 and m.signal_lost_s == 0.0
