"""Peer benchmark: open-loop per-step simulation speed of the independent
package python-anesthesia-simulator (PAS) 1.0.0.

Run under the PAS venv (see tools/pas_env.sh):

    .venv-pas/bin/python bench/pas_peer_stepping.py

Times PAS's per-step API, ``Patient.one_step(u_propo=..., noise=False)``, for
the 13 patients of devices/patient/table1_patients.json, 2 hours at 1 s steps
(7200 steps each), with a simple schedule: propofol 2.0 mg/s for the first
60 s, then 0.15 mg/s constant. Each one_step advances PAS's full patient
(propofol 6-state PK, remifentanil 5-state PK, norepinephrine 1-state PK,
BIS/TOL/haemodynamic PD). Patients are built with save_data_bool=False (PAS's
per-step pandas logging would otherwise dominate) and random_PK/PD=False;
construction is outside the timed region. Prints one JSON line.
"""
from __future__ import annotations

import json
import math
import pathlib
import sys
import time

import python_anesthesia_simulator as pas

REPO = pathlib.Path(__file__).resolve().parents[1]
PATIENTS_JSON = REPO / "devices" / "patient" / "table1_patients.json"

TS_S = 1.0
N_STEPS = 7200


def main() -> int:
    patients = json.loads(PATIENTS_JSON.read_text())["patients"]
    sims = []
    for p in patients:
        gender = 1 if p["sex"].upper() == "M" else 0
        sims.append(pas.Patient(
            [float(p["age_yr"]), float(p["height_cm"]), float(p["weight_kg"]), gender],
            model_propo="Schnider", ts=TS_S, random_PK=False, random_PD=False,
            save_data_bool=False))
    schedule = [2.0 if k < 60 else 0.15 for k in range(N_STEPS)]

    t0 = time.perf_counter()
    for sim in sims:
        step = sim.one_step
        for u in schedule:
            step(u_propo=u, noise=False)
    wall_s = time.perf_counter() - t0

    # Keep the work observable (and sane) so nothing is optimised away.
    for sim in sims:
        ce = float(sim.propo_pk.x[3])
        if not (math.isfinite(ce) and ce > 0.0):
            raise SystemExit(f"implausible final Ce {ce!r}")

    print(json.dumps({"peer": "python-anesthesia-simulator",
                      "patients": len(sims), "steps": N_STEPS,
                      "wall_s": round(wall_s, 4)}, separators=(",", ":")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
