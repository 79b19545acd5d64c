"""20 rooms through one Zenoh router with one recorder: every room's lockstep case equals its own
in-process run bit for bit, so no message of one room reached another's controller or pump."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import free_port, wait_for

from mcps.app.sim import CaseConfig, run_case
from mcps.core import keys
from recorder.reading import load

pytestmark = pytest.mark.scale

ROOMS = 20
MINUTES = 1.0


def test_twenty_rooms_one_router_one_recorder_no_crosstalk(procs, tmp_path):
    port = free_port()
    client = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{port}"]
    procs.start("router", "router", "--listen", f"tcp/127.0.0.1:{port}", net=[])
    mcap = tmp_path / "all.mcap"
    procs.start("recorder", "record", "--room", "*", "--out", str(mcap), net=client)
    wait_for(lambda: mcap.exists(), what="the recorder", timeout_s=60)
    rooms = [f"r{i:02d}" for i in range(ROOMS)]
    patient = {r: 1 + i % 13 for i, r in enumerate(rooms)}
    for r in rooms:
        sim = ["--clock", "sim", "--room", r]
        procs.start(f"{r}-monitor", "monitor", *sim, net=client)
        procs.start(f"{r}-pump", "pump", *sim, net=client)
        procs.start(f"{r}-controller", "controller", *sim, "--id", f"ctl-{r}", net=client)
    for r in rooms:
        procs.start(f"{r}-patient", "patient", "--clock", "sim", "--room", r, "--patient", str(patient[r]),
                    "--duration-min", str(MINUTES), net=client)
    for r in rooms:
        wait_for(lambda r=r: procs.procs[f"{r}-patient"].poll() is not None, what=f"room {r} to finish", timeout_s=400)
        assert procs.procs[f"{r}-patient"].returncode == 0
    procs.stop_all()
    rec = load(mcap)
    steps = int(MINUTES * 60)
    for r in rooms:
        ref = run_case(CaseConfig(patient_ids=(patient[r],), duration_s=steps * 1.0))
        by_step = {}
        for m in rec.messages:
            if m.topic == keys.pump_status(r, "pump1"):
                d = json.loads(m.data)
                by_step.setdefault(d["step"], d["delivered_mg_per_s"])
        rate = np.array([by_step[k] for k in range(steps)])
        np.testing.assert_array_equal(rate, ref.rate_mg_per_s[:, 0], err_msg=f"room {r}")
        answers = [json.loads(m.data) for m in rec.messages if m.topic == keys.pump_answer(r, "pump1")]
        assert answers and {a["command_source"] for a in answers} == {f"ctl-{r}"}, r
