"""Several hosts made with network namespaces and veth pairs, joined by a Zenoh router.

router host <-> pump host, monitor+patient host, controller host, recorder host (one veth pair each,
private /30 subnets inside this machine's own namespaces). Devices are Zenoh clients of the router.
Cutting a host's link is `ip link set DEV down` inside its namespace.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import pytest
from conftest import wait_for
from netns_hosts import Hosts, NsProcs

from recorder.reading import load

pytestmark = [pytest.mark.netns,
              pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                                 reason="network namespaces need root and iproute2 (CI runs as root)")]

HOSTS = {"pump": 1, "bedside": 2, "ctl": 3, "rec": 4}  # host -> subnet index
SPEED, WATCHDOG_S, HOLD_S = "5", 5.0, 5.0


@pytest.fixture
def net(tmp_path):
    hosts = Hosts(str(os.getpid() % 10000), HOSTS)
    procs = NsProcs(hosts, tmp_path)
    yield hosts, procs
    procs.stop_all()
    hosts.close()


def statuses(path: Path) -> list[dict]:
    return [json.loads(m.data) for m in load(path).of_type("PumpStatus")]


def test_cut_links_pump_goes_safe_controller_and_recorder_resume(net, tmp_path):
    hosts, procs = net
    mcap = tmp_path / "case.mcap"
    procs.start("router", "router", "router")
    procs.start("recorder", "rec", "record", "--out", str(mcap), "--flush-s", "0.2")
    aw = "--await-recorder"
    procs.start("pump", "pump", "pump", "--clock", "wall", "--speed", SPEED, "--watchdog-s", str(WATCHDOG_S),
                "--hold-s", str(HOLD_S), "--lease-s", "5", aw)
    procs.start("monitor", "bedside", "monitor", "--clock", "wall", aw)
    procs.start("controller", "ctl", "controller", "--clock", "wall", aw)
    procs.start("patient", "bedside", "patient", "--clock", "wall", "--speed", SPEED, "--duration-min", "600", aw)
    wait_for(lambda: mcap.exists() and any(s["lease_holder"] == "controller1" and s["state"] == "infusing"
                                           for s in _try(statuses, mcap)), what="closed loop across hosts", timeout_s=90)
    # cut the controller's host off: the pump must reach its safe state within the watchdog time
    hosts.link("ctl", False)
    wait_for(lambda: "alarm pump1.controller-silent" in procs.log("pump"), what="controller-silent alarm", timeout_s=30)
    wait_for(lambda: "watchdog: fallback rate" in procs.log("pump"), what="fallback", timeout_s=30)
    hosts.link("ctl", True)
    wait_for(lambda: any(s["state"] == "infusing" and s["lease_holder"] == "controller1" and
                         s["t_s"] > 0 for s in _try(statuses, mcap)[-5:]), what="the loop to resume", timeout_s=90)
    # cut the recorder's host for longer than Zenoh's 10 s transport lease, so the router drops it
    # (a shorter cut is bridged by TCP retransmission and loses nothing); restore: it resumes, marks the gap
    hosts.link("rec", False)
    time.sleep(12.0)  # the stimulus: a cut longer than the transport lease (not a wait for a condition)
    hosts.link("rec", True)
    bis_gap = lambda: [g for g in _gaps(mcap) if "/monitor/monitor1/bis" in g["key"] and g["missing_count"] > 0]  # noqa: E731
    wait_for(bis_gap, what="the BIS gap event after the recorder's link came back", timeout_s=90)
    procs.stop_all()
    rec = load(mcap)
    st = [json.loads(m.data) for m in rec.of_type("PumpStatus")]
    assert any(s["state"] == "safe-hold" for s in st) and any(s["state"] == "fallback" for s in st)
    # on the pump's own case clock: safe-hold within the watchdog time (+ one status period) of the last
    # accepted command before the cut
    first_hold = next(i for i, s in enumerate(st) if s["state"] == "safe-hold")
    answers = [json.loads(m.data) for m in rec.of_type("PumpAnswer")]
    last_ok = max(a["t_s"] for a in answers if a["accepted"] and a["t_s"] <= st[first_hold]["t_s"])
    assert st[first_hold]["t_s"] - last_ok <= WATCHDOG_S + 1.0 + 1e-6
    assert max(s["rate_ml_per_h"] for s in st) <= 1200.0
    alarms = [json.loads(m.data) for m in rec.of_type("Alarm")]
    assert any(a["condition"] == "controller-silent" and a["priority"] == "high" for a in alarms)
    gaps = [json.loads(m.data) for m in rec.of_type("RecorderEvent") if json.loads(m.data)["kind"] == "gap"]
    assert any("/monitor/monitor1/bis" in g["key"] and g["missing_count"] > 0 for g in gaps)
    assert not [g for g in gaps if g["missing_from_seq"] == 0]  # nothing lost at start-up


def _try(f, *a):
    try:
        return f(*a)
    except Exception:  # noqa: BLE001 - the file is being written
        return []


def _gaps(path: Path) -> list[dict]:
    try:
        rec = load(path)
    except Exception:  # noqa: BLE001
        return []
    return [e for e in (json.loads(m.data) for m in rec.of_type("RecorderEvent")) if e["kind"] == "gap"]
