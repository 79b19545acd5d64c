"""Loop latency with 20 rooms through one Zenoh router beside 1 room, in one run.

Every room is a wall-clock case (patient, monitor, pump, controller as Zenoh clients of one router
process; one recorder for every room). The figure is ControllerState.loop_latency_us (BIS sent by
the monitor -> the pump's answer received by the controller), collected from each room's controller.
Run: .venv/bin/python bench/bench_rooms.py [--rooms 20] [--speed 10] [--seconds 40]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import Procs, free_port, wait_for  # noqa: E402

from mcps.core.net import ZenohOptions, open_session  # noqa: E402


def run(n_rooms: int, speed: str, seconds: float) -> np.ndarray:
    tmp = Path(tempfile.mkdtemp(prefix=f"rooms{n_rooms}-"))
    port = free_port()
    client = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{port}"]
    p = Procs(tmp, port)
    lat: list[int] = []
    p.start("router", "router", "--listen", f"tcp/127.0.0.1:{port}", net=[])
    obs = open_session(ZenohOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",)))
    sub = obs.declare_subscriber("mcps/*/controller/*/state",
                                 lambda s: lat.append(json.loads(s.payload.to_bytes())["loop_latency_us"]))
    try:
        p.start("recorder", "record", "--room", "*", "--out", str(tmp / "all.mcap"), net=client)
        for i in range(n_rooms):
            r = ["--room", f"r{i:02d}", "--clock", "wall"]
            p.start(f"m{i}", "monitor", *r, net=client)
            p.start(f"u{i}", "pump", *r, "--speed", speed, net=client)
            p.start(f"c{i}", "controller", *r, net=client)
            p.start(f"p{i}", "patient", *r, "--speed", speed, "--duration-min", "600", net=client)
        wait_for(lambda: len(lat) > 20 * n_rooms, what="every room's loop", timeout_s=300)
        time.sleep(5.0)  # let start-up settle
        lat.clear()
        time.sleep(seconds)
        return np.array([v for v in lat if v >= 0])
    finally:
        sub.undeclare()
        obs.close()
        p.stop_all()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rooms", type=int, default=20)
    ap.add_argument("--speed", default="10")
    ap.add_argument("--seconds", type=float, default=40.0)
    a = ap.parse_args()
    one = run(1, a.speed, a.seconds)
    many = run(a.rooms, a.speed, a.seconds)
    p = lambda x, q: float(np.percentile(x, q))  # noqa: E731
    print(f"{'':10s} {'samples':>8s} {'p50 us':>8s} {'p99 us':>8s}")
    print(f"{'1 room':10s} {len(one):8d} {p(one, 50):8.0f} {p(one, 99):8.0f}")
    print(f"{a.rooms} rooms {'':3s} {len(many):8d} {p(many, 50):8.0f} {p(many, 99):8.0f}")
    print(f"ratio {a.rooms} rooms / 1 room: p50 {p(many, 50) / p(one, 50):.2f}x, p99 {p(many, 99) / p(one, 99):.2f}x")
    print(json.dumps({"rooms": a.rooms, "rate_hz_per_room": float(a.speed), "one_p50_us": p(one, 50), "one_p99_us": p(one, 99),
                      "many_p50_us": p(many, 50), "many_p99_us": p(many, 99)}))


if __name__ == "__main__":
    main()
