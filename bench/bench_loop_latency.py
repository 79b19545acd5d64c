"""Benchmark: whole-loop latency beside the raw one-hop Zenoh latency, at the same message rate, in one run.

    .venv/bin/python bench/bench_loop_latency.py [--rate 100] [--samples 10000] [--raw 5000] [--placements auto,none]

Loop: a wall-clock case (`--clock wall`, patient and pump `--speed RATE`, so BIS samples arrive at
RATE Hz) with monitor, pump, controller and patient each its own process, started like
tests/conftest.py's Procs (start_new_session, stopped with SIGINT to the group) around a Zenoh
peer this process listens with. This process subscribes to the controller's ControllerState and
collects `loop_latency_us`: BIS stamp_us (monitor send time) -> controller receives it, computes,
commands the pump -> the pump's PumpAnswer for that command arrives at the controller, i.e. three
Zenoh hops plus the work of controller and pump (the value is the previous cycle's).

Raw hop: a second process publishes a ~200-byte JSON message carrying its time_ns at the same rate
(RELIABLE, BLOCK, express, as Node.publish), this process records receive time - stamp (one way, same
host clock). Half the raw samples are taken before the loop and half after, so both see the same
machine. Prints p50/p99 of each and loop/raw ratios (target: loop within 4x raw at p50 and p99).

Both figures are taken for each placement, the same for both: `auto` (mcps up's default, see
mcps.app.up.loop_cpus: the loop's processes on one CPU, and here the raw pair and this process too) and
`none` (the OS places every process).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from conftest import free_port, stop_groups  # noqa: E402  (the tests' process helpers)

ROOM = "benchlat"
RAW_KEY = "mcps/benchlat/raw/hop"


# -- raw publisher process -------------------------------------------------------------------------
def run_raw_publisher(port: int, rate: float, count: int, cpus: str | None) -> None:
    import msgspec
    import zenoh

    from mcps.app.cli import parse_cpus, pin_process
    from mcps.core.net import ZenohOptions, open_session
    if cpus:
        pin_process(parse_cpus(cpus))  # before the session: its threads inherit it
    enc = msgspec.json.Encoder()
    session = open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        pub = session.declare_publisher(RAW_KEY, reliability=zenoh.Reliability.RELIABLE,
                                        congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        deadline = time.monotonic() + 30
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                raise SystemExit("raw publisher: no subscriber")
            time.sleep(0.01)
        time.sleep(0.2)
        period = 1.0 / rate
        pad = "x" * 96
        t0 = time.monotonic()
        for n in range(count):
            due = t0 + n * period
            w = due - time.monotonic()
            if w > 0:
                time.sleep(w)
            pub.put(enc.encode({"schema": "bench.RawHop/1", "source": "rawpub1", "seq": n, "sent_ns": time.time_ns(),
                                "t_s": n * period, "step": n, "pad": pad}))
        time.sleep(0.3)
    finally:
        session.close()


def raw_hop(session, port: int, rate: float, count: int, tmp: Path, cpus: str | None) -> np.ndarray:
    import msgspec
    lat: list[int] = []
    done = threading.Event()
    dec = msgspec.json.Decoder()

    def cb(s) -> None:
        now = time.time_ns()
        m = dec.decode(s.payload.to_bytes())
        lat.append(now - m["sent_ns"])
        if len(lat) >= count:
            done.set()
    sub = session.declare_subscriber(RAW_KEY, cb)
    try:
        p = subprocess.Popen([sys.executable, __file__, "--role", "raw-pub", "--port", str(port), "--rate", str(rate),
                              "--raw", str(count), *(["--cpus", cpus] if cpus else [])], cwd=REPO, stdout=subprocess.DEVNULL,
                             stderr=open(tmp / "rawpub.log", "ab"), start_new_session=True)
        done.wait(count / rate + 60)
        p.wait(30)
    finally:
        sub.undeclare()
    if len(lat) < count:
        raise RuntimeError(f"raw hop: only {len(lat)}/{count} samples (see {tmp / 'rawpub.log'})")
    size = len(msgspec.json.encode({"schema": "bench.RawHop/1", "source": "rawpub1", "seq": 1, "sent_ns": time.time_ns(),
                                    "t_s": 1.0, "step": 1, "pad": "x" * 96}))
    print(f"  raw hop: {len(lat)} messages of {size} B at {rate:g} Hz")
    return np.array(lat[:count], dtype=float) / 1000.0


# -- the loop ---------------------------------------------------------------------------------------
class Procs:
    """As tests/conftest.py: processes in their own session, stopped with SIGINT to the group."""

    def __init__(self, tmp: Path, hub_port: int, cpus: str | None) -> None:
        self.tmp, self.hub_port, self.cpus = tmp, hub_port, cpus
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str) -> None:
        log = open(self.tmp / f"{name}.log", "ab")
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", "mcps", *(["--cpus", self.cpus] if self.cpus else []), *args, "--room", ROOM, "--connect", f"tcp/127.0.0.1:{self.hub_port}",
             "--listen", "tcp/127.0.0.1:0"], stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"}, cwd=REPO)

    def check(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None:
                raise RuntimeError(f"{name} exited with {p.returncode}; see {self.tmp / (name + '.log')}")

    def stop_all(self) -> None:
        stop_groups(self.procs.values())


def signed_args(tmp: Path) -> dict[str, list[str]]:
    """Key pairs for the loop's controller and monitor, provisioned as `mcps up` does: the pump trusts the
    controller, the controller trusts the monitor; every pump command and BIS sample is signed."""
    from mcps.core.signing import SigningKey
    keys_dir, pump_trusts, ctrl_trusts = tmp / "keys", tmp / "pump-trusts", tmp / "controller-trusts"
    for d in (pump_trusts, ctrl_trusts):
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
    out: dict[str, list[str]] = {}
    for who, trusts in (("controller1", pump_trusts), ("monitor1", ctrl_trusts)):
        k = SigningKey.generate(who)
        priv, _ = k.save_pair(keys_dir)
        k.save_public(trusts / f"{who}.pub")
        out[who] = ["--signing-key", str(priv)]
    return {"pump": ["--keys", str(pump_trusts)], "monitor": out["monitor1"],
            "controller": [*out["controller1"], "--keys", str(ctrl_trusts)]}


def loop_latency(session, port: int, rate: float, samples: int, warmup: int, tmp: Path,
                 breakdown: bool, cpus: str | None, signed: bool = False) -> tuple[np.ndarray, dict]:
    from mcps.core import keys
    from mcps.core.messages import BisMeasurement, ControllerState, PumpAnswer, PumpCommand, decode
    lat: list[int] = []
    states: list[tuple[int, int]] = []  # (step, loop_latency_us of the previous step)
    stamps: dict[str, dict[int, int]] = {"bis": {}, "cmd": {}, "ans": {}}
    cmd_step: dict[int, int] = {}
    done = threading.Event()

    def on_state(s) -> None:
        m = decode(s.payload.to_bytes(), ControllerState)
        if m.loop_latency_us >= 0:
            lat.append(m.loop_latency_us)
            states.append((m.step, m.loop_latency_us))
            if len(lat) >= samples + warmup:
                done.set()
    subs = [session.declare_subscriber(keys.any_of(ROOM, "controller", "state"), on_state)]
    if breakdown:  # extra subscribers: the monitor, controller and pump then also send to this process
        def on_bis(s) -> None:
            m = decode(s.payload.to_bytes(), BisMeasurement)
            stamps["bis"][m.step] = m.stamp_us

        def on_cmd(s) -> None:
            m = decode(s.payload.to_bytes(), PumpCommand)
            stamps["cmd"][m.step] = m.stamp_us
            cmd_step[m.seq] = m.step

        def on_ans(s) -> None:
            m = decode(s.payload.to_bytes(), PumpAnswer)
            if m.command_seq in cmd_step:
                stamps["ans"][cmd_step[m.command_seq]] = m.stamp_us
        subs += [session.declare_subscriber(keys.any_of(ROOM, "monitor", "bis"), on_bis),
                 session.declare_subscriber(keys.any_of(ROOM, "pump", "command"), on_cmd),
                 session.declare_subscriber(keys.any_of(ROOM, "pump", "answer"), on_ans)]
    procs = Procs(tmp, port, cpus)
    alive = set()
    lv = session.liveliness().declare_subscriber(keys.any_alive(ROOM), lambda s: alive.add(str(s.key_expr)), history=True)
    wall = ["--clock", "wall"]
    speed = ["--speed", f"{rate:g}"]
    duration_min = ((samples + warmup) * 2 + 600) / 60  # simulated minutes (1 s per sample): plenty
    t_start = time.monotonic()
    try:
        extra = signed_args(tmp) if signed else {}
        procs.start("monitor", "monitor", *wall, *extra.get("monitor", []))
        procs.start("pump", "pump", *wall, *speed, *extra.get("pump", []))
        procs.start("controller", "controller", *wall, *extra.get("controller", []))
        deadline = time.monotonic() + 60
        while len(alive) < 3:
            procs.check()
            if time.monotonic() > deadline:
                raise RuntimeError(f"devices did not come up: {alive}")
            time.sleep(0.02)
        procs.start("patient", "patient", *wall, *speed, "--duration-min", f"{duration_min:.1f}")
        limit = (samples + warmup) / rate * 2 + 60
        while not done.wait(0.5):
            procs.check()
            if time.monotonic() - t_start > limit:
                raise RuntimeError(f"loop: only {len(lat)} latencies after {limit:.0f} s")
        t_run = time.monotonic() - t_start
    finally:
        procs.stop_all()
        for s in subs:
            s.undeclare()
        lv.undeclare()
    if breakdown:
        parts = {"bis sent -> command sent (hop 1 + controller)": [], "command sent -> answer sent (hop 2 + pump)": [],
                 "answer sent -> controller has it (hop 3 + lock)": []}
        for step, loop_us in states[warmup:]:
            k = step - 1  # the value is the previous cycle's
            b, c, n = stamps["bis"].get(k), stamps["cmd"].get(k), stamps["ans"].get(k)
            if b is None or c is None or n is None:
                continue
            vals = (c - b, n - c, loop_us - (n - b))  # stamps in us
            for name, v in zip(parts, vals):
                parts[name].append(v)
        print(f"  breakdown over {len(next(iter(parts.values())))} cycles (stamps of BIS, PumpCommand, PumpAnswer):")
        for name, v in parts.items():
            if v:
                print(f"    {name:50} p50 {np.percentile(v, 50):7.0f} us   p99 {np.percentile(v, 99):7.0f} us")
    info = {"wall_s": t_run,
            "refusals": sum(procs_log.count("refused") for procs_log in
                            [(tmp / "pump.log").read_text(errors="replace")]),
            "alarm_lines": (tmp / "pump.log").read_text(errors="replace").count("alarm")}
    print(f"  loop: {len(lat)} ControllerStates with loop_latency_us (first {warmup} dropped as warm-up), "
          f"BIS at {rate:g} Hz, {t_run:.0f} s")
    return np.array(lat[warmup:warmup + samples], dtype=float), info


def pct(a: np.ndarray) -> tuple[float, float]:
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--role", default="bench", choices=("bench", "raw-pub"))
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--rate", type=float, default=100.0, help="messages (BIS samples) per second, both figures")
    ap.add_argument("--samples", type=int, default=10_000, help="loop latencies to collect")
    ap.add_argument("--warmup", type=int, default=200, help="loop latencies dropped at the start")
    ap.add_argument("--breakdown", action="store_true",
                    help="also split the loop by the BIS/command/answer stamps (adds subscribers: perturbs it a little)")
    ap.add_argument("--raw", type=int, default=5_000, help="raw one-hop messages (half before, half after the loop)")
    ap.add_argument("--placements", default="auto,none", help="auto (mcps up's default: one CPU), none (the OS), or both")
    ap.add_argument("--cpus", default=None, help=argparse.SUPPRESS)  # the raw publisher's placement
    ap.add_argument("--signed", action="store_true", help="signed pump commands and BIS samples, keys provisioned "
                    "as `mcps up` does (the default run is the unsigned open mode)")
    a = ap.parse_args()
    if a.role == "raw-pub":
        run_raw_publisher(a.port, a.rate, a.raw, a.cpus)
        return

    from mcps.app.cli import pin_process
    from mcps.app.up import CaseSpec, loop_cpus
    from mcps.core.net import ZenohOptions, open_session
    tmp = Path(tempfile.mkdtemp(prefix="bench-loop-"))
    port = free_port()
    every = os.sched_getaffinity(0)
    session = open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)))
    print(f"loop latency vs raw one-hop Zenoh latency at {a.rate:g} Hz{', signed mode' if a.signed else ''}; "
          f"logs in {tmp}")
    labels = {"auto": "on one CPU (mcps up's default)", "none": "placement left to the OS"}
    results = {}
    try:
        for placement in a.placements.split(","):
            # the same placement for both figures: the raw pair (this process and the publisher) and the
            # loop's processes (this process observes the loop)
            cpus = loop_cpus(CaseSpec(cpus=placement))[0]
            pin_process({int(cpus)} if cpus else every)  # every thread, Zenoh's included
            (tmp / placement).mkdir()
            print(f"{labels[placement]}: CPUs {cpus or 'any'}")
            half = a.raw // 2
            raw1 = raw_hop(session, port, a.rate, half, tmp, cpus)
            loop, info = loop_latency(session, port, a.rate, a.samples, a.warmup, tmp / placement, a.breakdown, cpus,
                                      a.signed)
            raw2 = raw_hop(session, port, a.rate, a.raw - half, tmp, cpus)
            results[placement] = (raw1, raw2, loop, info)
    finally:
        session.close()
    out = {"rate_hz": a.rate}
    print(f"\n{'':46}{'p50 us':>10}{'p99 us':>10}{'n':>8}")
    for placement, (raw1, raw2, loop, info) in results.items():
        raw = np.concatenate([raw1, raw2])
        (r50, r99), (l50, l99) = pct(raw), pct(loop)
        (a50, a99), (b50, b99) = pct(raw1), pct(raw2)
        print(labels[placement])
        print(f"{'  raw one hop (before the loop)':46}{a50:>10.0f}{a99:>10.0f}{len(raw1):>8}")
        print(f"{'  raw one hop (after the loop)':46}{b50:>10.0f}{b99:>10.0f}{len(raw2):>8}")
        print(f"{'  raw one hop (all)':46}{r50:>10.0f}{r99:>10.0f}{len(raw):>8}")
        print(f"{'  loop BIS -> command -> answer':46}{l50:>10.0f}{l99:>10.0f}{len(loop):>8}")
        met = "met" if l50 / r50 <= 4 and l99 / r99 <= 4 else "MISSED"
        print(f"{'  loop / raw':46}{l50 / r50:>10.2f}{l99 / r99:>10.2f}    (target <= 4 at both: {met})")
        print(f"  loop p90 {np.percentile(loop, 90):.0f} us, max {loop.max():.0f} us; raw p90 "
              f"{np.percentile(raw, 90):.0f} us, max {raw.max():.0f} us; pump log: {info['refusals']} refusal lines, "
              f"{info['alarm_lines']} alarm lines")
        out[placement] = {"raw_p50_us": round(r50, 1), "raw_p99_us": round(r99, 1), "loop_p50_us": round(l50, 1),
                          "loop_p99_us": round(l99, 1), "ratio_p50": round(l50 / r50, 2),
                          "ratio_p99": round(l99 / r99, 2), "loop_n": len(loop), "raw_n": len(raw)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
