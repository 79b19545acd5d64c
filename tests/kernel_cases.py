"""Short cases through every compiled controller kernel, printed as JSON (run by tests/test_kernels_python.py
with and without numba's compilation)."""
from __future__ import annotations

import json
import sys

from mcps.app.sim import CaseConfig, run_case
from mcps.app.twodrug_sim import TwoDrugCase, run_twodrug_case

out = {}
for ctrl in ("model-based", "ekf-mpc"):
    r = run_case(CaseConfig(patient_ids=(3, 13), controller=ctrl, duration_s=300.0, noise_seed=1, disturbance="step"))
    out[ctrl] = [r.rate_mg_per_s.tolist(), r.bis_measured.tolist(), r.model_ce_ug_per_ml.tolist()]
for ctrl in ("miso-mpc",):
    r = run_twodrug_case(TwoDrugCase(patient_ids=(3, 13), controller=ctrl, duration_s=300.0, noise_seed=1, pumps=True,
                         remifentanil_pump_lost_at_s=200.0))
    out[ctrl] = [r.propofol_mg_per_s.tolist(), r.remifentanil_ug_per_s.tolist(), r.bis_measured.tolist()]
json.dump(out, sys.stdout)
