"""Benchmark: our in-process closed loop vs PAS's per-step API, side by side in one run.

    .venv/bin/python bench/bench_sim.py [--repeat 3]

Ours: 13 Table 1 patients x 2 h at 1 s steps, seed model-based controller, BIS noise (seed 1)
and the Struys et al. 2004 stimulation profile, through `mcps.app.sim.run_case` (patients, monitors,
pumps and controller all stepped every second). Peer: the same 13 patients x 2 h open-loop
schedule through python-anesthesia-simulator 1.0.0's `Patient.one_step`
(bench/pas_peer_stepping.py under .venv-pas, created by tools/pas_env.sh if missing). Prints the
best-of-N wall time of each, the ratio and one JSON line. Target: ratio >= 20.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from mcps.app.sim import CaseConfig, run_case

REPO = Path(__file__).resolve().parents[1]
PAS_PY = REPO / ".venv-pas" / "bin" / "python"


CASE = CaseConfig(patient_ids=tuple(range(1, 14)), controller="model-based", duration_s=7200.0, dt_s=1.0,
                  noise_seed=1, disturbance="struys")


def ours_once() -> float:
    t0 = time.perf_counter()
    r = run_case(CASE)
    wall = time.perf_counter() - t0
    assert r.bis_true.shape == (7200, 13)
    return wall


def pas_once() -> float:
    out = subprocess.run([str(PAS_PY), str(REPO / "bench" / "pas_peer_stepping.py")], check=True,
                         capture_output=True, text=True).stdout
    return float(json.loads(out.strip().splitlines()[-1])["wall_s"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    if not PAS_PY.exists():
        subprocess.run(["bash", str(REPO / "tools" / "pas_env.sh")], check=True)
    run_case(CaseConfig(patient_ids=(13,), duration_s=60.0))  # warm imports and caches
    t_ours = t_pas = float("inf")
    for _ in range(args.repeat):  # interleaved, so both see the same machine load
        t_ours = min(t_ours, ours_once())
        t_pas = min(t_pas, pas_once())
    ratio = t_pas / t_ours
    print(f"ours  (13 x 2 h closed loop, noise + Struys): {t_ours:.3f} s")
    print(f"PAS   (13 x 2 h open loop, one_step):         {t_pas:.3f} s")
    print(f"ratio PAS / ours: {ratio:.1f}x (target >= 20x)")
    print(json.dumps({"ours_wall_s": round(t_ours, 4), "pas_wall_s": round(t_pas, 4), "ratio": round(ratio, 2),
                      "patients": 13, "steps": 7200}, separators=(",", ":")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
