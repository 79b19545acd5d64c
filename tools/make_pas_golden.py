"""Generate golden Schnider propofol Cp/Ce trajectories from the independent
peer package python-anesthesia-simulator (PAS) 1.0.0.

Run under the PAS venv (see tools/pas_env.sh):

    .venv-pas/bin/python tools/make_pas_golden.py

Reads devices/patient/table1_patients.json and writes
tests/golden/pas_schnider_propofol.json.

Time convention: the value stored at index k (t = k seconds) is the PK state
AFTER the first k inputs u[0..k-1] have been applied (ZOH, 1 s each), so
index 0 is the all-zero initial state. PAS's Patient.one_step(u) advances the
state by one sample and we read the state afterwards, which is exactly this
convention. (PAS's full_sim(u) returns x[:, k] = state BEFORE input k is
applied, i.e. also after k inputs; we cross-check both against each other.)
"""
from __future__ import annotations

import json
import pathlib
import sys
from importlib.metadata import version

import numpy as np
import python_anesthesia_simulator as pas

REPO = pathlib.Path(__file__).resolve().parents[1]
PATIENTS_JSON = REPO / "devices" / "patient" / "table1_patients.json"
OUT_JSON = REPO / "tests" / "golden" / "pas_schnider_propofol.json"

TS_S = 1.0
N_STEPS = 2400


def schedule_mg_per_s() -> list[float]:
    """Propofol rate (mg/s) held over step k, k = 0..2399."""
    u = []
    for k in range(N_STEPS):
        if k < 60:
            u.append(2.0)  # 120 mg bolus over the first minute
        elif k < 1800:
            u.append(0.15)  # maintenance 9 mg/min
        else:
            u.append(0.0)  # stop
    return u


def make_patient(p: dict) -> pas.Patient:
    sex = p["sex"].upper()
    if sex not in ("F", "M"):
        raise ValueError(f"patient {p['id']}: bad sex {p['sex']!r}")
    gender = 1 if sex == "M" else 0  # PAS: 0 female, 1 male
    characteristic = [float(p["age_yr"]), float(p["height_cm"]),
                      float(p["weight_kg"]), gender]
    return pas.Patient(characteristic, model_propo="Schnider", ts=TS_S,
                       random_PK=False, random_PD=False, co_update=False,
                       save_data_bool=False)


def main() -> int:
    patients = json.loads(PATIENTS_JSON.read_text())["patients"]
    u = schedule_mg_per_s()
    out_patients: dict[str, dict] = {}
    derived: dict[str, dict] = {}
    for p in patients:
        pat = make_patient(p)
        x = np.array(pat.propo_pk.x, dtype=float)
        assert x.shape == (6,) and not x.any()
        cp = [float(x[0])]
        ce = [float(x[3])]
        for uk in u:
            pat.one_step(u_propo=uk, noise=False)  # no noise, dist=[0,0,0]
            cp.append(float(pat.propo_pk.x[0]))
            ce.append(float(pat.propo_pk.x[3]))

        # Cross-check against PAS's batch simulation (control.forced_response).
        # full_sim's column k is the state before input k, so feed one extra
        # (ignored) trailing input to obtain N_STEPS + 1 samples.
        ref = make_patient(p)
        xs = ref.propo_pk.full_sim(np.array(u + [0.0]))
        assert xs.shape == (6, N_STEPS + 1), xs.shape
        for name, mine, theirs in (("cp", cp, xs[0]), ("ce", ce, xs[3])):
            mine = np.asarray(mine)
            err = np.max(np.abs(mine - theirs) / np.maximum(np.abs(theirs), 1e-300))
            if err > 1e-12:
                raise SystemExit(f"patient {p['id']}: one_step vs full_sim {name} "
                                 f"mismatch, max rel err {err:.3e}")

        a_per_min = np.asarray(pat.propo_pk.A_init) * 60.0
        derived[str(p["id"])] = {
            "pas_gender": 1 if p["sex"].upper() == "M" else 0,
            "lbm_kg": float(pat.lbm),
            "v1_l": float(pat.propo_pk.v1),
            "k10_per_min": float(-a_per_min[0, 0] - a_per_min[0, 1] - a_per_min[0, 2]),
            "k12_per_min": float(a_per_min[0, 1]),
            "k13_per_min": float(a_per_min[0, 2]),
            "k21_per_min": float(a_per_min[1, 0]),
            "k31_per_min": float(a_per_min[2, 0]),
            "ke0_per_min": float(a_per_min[3, 0]),
        }
        out_patients[str(p["id"])] = {"cp_ug_per_ml": cp, "ce_ug_per_ml": ce}

    doc = {
        "description": (
            "Golden propofol plasma (Cp) and effect-site (Ce) concentrations from the "
            f"independent PyPI package python-anesthesia-simulator {version('python-anesthesia-simulator')} "
            f"(control {version('control')}, numpy {version('numpy')}, scipy {version('scipy')}), "
            "Schnider PK model (PAS Patient(model_propo='Schnider'), random_PK=False, "
            "random_PD=False, one_step(noise=False), no disturbance, no blood loss, no CO update), "
            "sample time 1 s, ZOH discretisation (control StateSpace.sample -> scipy "
            "cont2discrete 'zoh'). Patients: devices/patient/table1_patients.json "
            "(sex F -> PAS gender 0, M -> 1). Schedule (propofol rate in mg/s, held "
            "constant over each 1 s step k): 2.0 mg/s for k=0..59 (120 mg over the first "
            "minute), 0.15 mg/s for k=60..1799, 0 mg/s for k=1800..2399; 2400 steps. "
            "Time convention: list index k = time t = k s = state AFTER the first k inputs "
            "(u[0..k-1]) have been applied; index 0 is the zero initial state; 2401 samples. "
            "Units: concentrations in ug/mL (= mg/L). 'pas_derived' holds PAS's own "
            "per-patient lean body mass and Schnider rate constants (per minute) for reference."
        ),
        "package": "python-anesthesia-simulator",
        "package_version": version("python-anesthesia-simulator"),
        "ts_s": TS_S,
        "n_steps": N_STEPS,
        "schedule_mg_per_s": [
            {"from_step": 0, "to_step_inclusive": 59, "rate_mg_per_s": 2.0},
            {"from_step": 60, "to_step_inclusive": 1799, "rate_mg_per_s": 0.15},
            {"from_step": 1800, "to_step_inclusive": 2399, "rate_mg_per_s": 0.0},
        ],
        "time_convention": "index k = t = k s = state after applying inputs u[0..k-1]; index 0 = zeros",
        "units": {"cp_ug_per_ml": "ug/mL", "ce_ug_per_ml": "ug/mL", "time": "s", "rate": "mg/s"},
        "pas_derived": derived,
        "patients": out_patients,
    }
    OUT_JSON.parent.mkdir(parents=True, exist_ok=True)
    # json.dumps uses float.__repr__, i.e. shortest round-trip (full precision).
    with OUT_JSON.open("w") as f:
        f.write("{\n")
        keys = list(doc.keys())
        for i, key in enumerate(keys):
            sep = "," if i < len(keys) - 1 else ""
            if key == "patients":
                f.write('  "patients": {\n')
                pids = list(out_patients.keys())
                for j, pid in enumerate(pids):
                    psep = "," if j < len(pids) - 1 else ""
                    rec = out_patients[pid]
                    f.write(f'    {json.dumps(pid)}: {{\n')
                    f.write(f'      "cp_ug_per_ml": {json.dumps(rec["cp_ug_per_ml"])},\n')
                    f.write(f'      "ce_ug_per_ml": {json.dumps(rec["ce_ug_per_ml"])}\n')
                    f.write(f"    }}{psep}\n")
                f.write(f"  }}{sep}\n")
            else:
                f.write(f"  {json.dumps(key)}: {json.dumps(doc[key])}{sep}\n")
        f.write("}\n")

    # Round-trip sanity check.
    back = json.loads(OUT_JSON.read_text())
    assert back["patients"] == out_patients
    print(f"wrote {OUT_JSON.relative_to(REPO)} ({OUT_JSON.stat().st_size} bytes, "
          f"{len(out_patients)} patients x {N_STEPS + 1} samples)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
