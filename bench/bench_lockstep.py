"""Benchmark: a 2-hour lockstep case across processes beside the in-process runner, in one run.

    .venv/bin/python bench/bench_lockstep.py [--repeat 3] [--duration-min 120] [--record] [--profile DIR]

Networked: `CaseRunner(CaseSpec(duration_min=120, clock="sim", record=False))` (what `mcps up
--no-record` runs): patient, monitor, pump and controller each their own process, Zenoh peers on
loopback with the low-latency transport (mcps/core/net.py), run twice per repeat: with mcps up's default
placement (the four loop processes on one CPU, `--loop-cpus auto`) and with placement left to the OS
(`--loop-cpus none`). Timed from the controller's first decision to its last, by the stamps of those
ControllerStates, which the runner reads from the controller's history after the case (nothing
watches the case step by step). In-process: `mcps.app.sim.run_case(CaseConfig(patient_ids=(13,),
duration_s=7200))`. Prints medians, the speed-up over real time (target >= 1000x, i.e. < 7.2 s for
2 h) and the Zenoh hops per simulated step.

Hops per step, from the code (devices/*/node.py, controller/node.py), on the critical path:
  1 patient  PatientState(k)   -> monitor     (MonitorNode._on_state measures, publishes BIS)
  2 monitor  BisMeasurement(k) -> controller  (ControllerNode._on_bis -> _run_sim -> _control)
  3 controller PumpCommand(k)  -> pump        (PumpNode._on_command: _deliver, then answer)
  4 pump     PumpStatus(k)     -> patient     (PatientNode._on_pump -> _advance_sim: step k+1)
Off the critical path the same step also sends PumpAnswer(k) -> controller and PumpStatus(k) ->
controller (needed by step k+1's _control, races hop 4): 5 puts and 6 deliveries per step (more with
a recorder, which also takes every put; ControllerState(k) then goes to it too).

--against TREE compares this checkout with another one (e.g. `git worktree add ../before <commit>`) on the
same machine at the same time: runs alternate between the two trees (each run its own process, the tree on
its PYTHONPATH), `--repeat` pairs per placement, and the medians and their ratio are printed side by side.
Alternating pairs is what makes the comparison fair on a shared machine, whose speed drifts by tens of
per cent over minutes.

--profile DIR attaches py-spy (pip install py-spy) to each device process during one extra run
and prints where each spends its samples (self time by function and by file).
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HOPS = 4


def networked_once(duration_min: float, record: bool, tmp: Path, profile: Path | None = None,
                   cpus: str = "auto") -> dict:
    try:
        from mcps.app.up import CaseRunner, CaseSpec
    except ImportError:  # a tree from before the mcps.core / mcps.app layout (--against)
        from mcps.up import CaseRunner, CaseSpec  # type: ignore[no-redef]
    runner = CaseRunner(CaseSpec(room="lockbench", duration_min=duration_min, clock="sim", record=record, out_dir=tmp,
                                 cpus=cpus))
    spies = []
    t_wall = time.monotonic()
    try:
        runner.start()
        if profile is not None:
            profile.mkdir(parents=True, exist_ok=True)
            for c in runner.children:
                out = profile / f"{c.name}.txt"
                spies.append((c.name, out, subprocess.Popen(
                    [str(Path(sys.executable).parent / "py-spy"), "record", "--pid", str(c.proc.pid), "-r", "100",
                     "--format", "raw", "-o", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)))
        sampler = CpuSampler({c.name: c.proc.pid for c in runner.children})
        runner.wait_end(timeout_s=duration_min * 60 / 5 + 120)
        cpu = sampler.stop()
        hist = runner.history if not record else runner.fetch_history()
    finally:
        runner.stop()
        for _, _, p in spies:
            p.wait(30)
    t_wall = time.monotonic() - t_wall
    steps = int(round(duration_min * 60))
    if hist is None or not hist.step or hist.step[-1] != steps:
        raise RuntimeError(f"case ended at step {hist.step[-1] if hist and hist.step else None}, expected {steps}")
    # the controller's first and last decisions, by its own clock (the stamps of those ControllerStates)
    if hasattr(hist, "last_stamp_us"):
        span_s = (hist.last_stamp_us - hist.first_stamp_us) / 1e6
    else:  # a tree from before wire version 2 (--against)
        span_s = (hist.last_stamp_ns - hist.first_stamp_ns) / 1e9
    res = dict(first_to_last_s=span_s, total_wall_s=t_wall, steps=steps, cpu_s=cpu)
    if spies:
        res["profile"] = {name: str(out) for name, out, _ in spies}
    return res


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds a live process has used (/proc/PID/stat fields 14 and 15); None once gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class CpuSampler:
    """CPU seconds each process spends during the case: read every 0.1 s from the case's start until its end
    (a process that exits at the end of the case keeps its last reading), start-up excluded."""

    def __init__(self, pids: dict[str, int]) -> None:
        self._pids = pids
        self._first = {n: cpu_seconds(p) for n, p in pids.items()}
        self._last = dict(self._first)
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._done.wait(0.1):
            for n, p in self._pids.items():
                v = cpu_seconds(p)
                if v is not None:
                    self._last[n] = v

    def stop(self) -> dict[str, float]:
        self._done.set()
        self._thread.join()
        return {n: (self._last[n] or 0.0) - (self._first[n] or 0.0) for n in self._pids}


def inprocess_once(duration_s: float) -> float:
    try:
        from mcps.app.sim import CaseConfig, run_case
    except ImportError:  # a tree from before the mcps.core / mcps.app layout (--against, --profile there)
        from mcps.sim import CaseConfig, run_case  # type: ignore[no-redef]
    t0 = time.perf_counter()
    run_case(CaseConfig(patient_ids=(13,), duration_s=duration_s))
    return time.perf_counter() - t0


def summarise_profile(path: Path, top: int = 8) -> list[str]:
    """Self time by function and by file from a py-spy raw (collapsed) file; idle waits are dropped."""
    by_fn, by_file, total = collections.Counter(), collections.Counter(), 0
    for line in path.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        frames = stack.split(";")
        leaf = frames[-1]
        if any(w in leaf for w in ("wait (threading", "_wait_for_tstate_lock", "Thread.run (threading",
                                   "StopEvent.wait (", "watch (")):
            continue  # idle: the stop wait in run_until_stopped, the parent watch's sleep, or zenoh's native
            # callback threads between calls
        total += int(n)
        by_fn[leaf.split(" (")[0] + " (" + leaf.split(" (")[-1].split(":")[0].split("/")[-1] + ")"] += int(n)
        f = leaf.split("(")[-1].split(":")[0]
        by_file["/".join(f.split("/")[-2:])] += int(n)
    out = [f"    {total} busy samples; top functions (self):"]
    out += [f"      {c / max(total, 1) * 100:5.1f}%  {fn}" for fn, c in by_fn.most_common(top)]
    out.append("    by file: " + ", ".join(f"{f} {c / max(total, 1) * 100:.0f}%" for f, c in by_file.most_common(6)))
    return out


def one_run_in(tree: Path, placement: str, duration_min: float) -> dict:
    """One networked run (no recorder) of the checkout at `tree`, in a process of its own: with the tree's own
    virtual environment when it has one (`tree/.venv`, so no editable install of the other tree is on its path)."""
    python = tree / ".venv" / "bin" / "python"
    p = subprocess.run([str(python) if python.exists() else sys.executable, str(Path(__file__).resolve()), "--one", placement, "--duration-min",
                        str(duration_min)], cwd=tree, env={**os.environ, "PYTHONPATH": str(tree)},
                       capture_output=True, text=True, timeout=duration_min * 60 / 5 + 300)
    if p.returncode != 0:
        raise RuntimeError(f"run in {tree} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def against(other: Path, repeat: int, duration_min: float, placements: tuple[str, ...] = ("auto", "none")) -> None:
    """Alternating runs of `other` and this checkout, per placement; medians and the ratio side by side."""
    trees = {"before": other.resolve(), "after": REPO}
    steps = int(round(duration_min * 60))
    print(f"lockstep {duration_min:g}-minute case, {repeat} alternating pairs per placement: before = {trees['before']}, "
          f"after = {trees['after']}")
    rows = []
    cpu_rows: list[tuple[str, dict[str, list[dict[str, float]]]]] = []
    labels = {"auto": "loop on one CPU (mcps up's default)", "none": "placement left to the OS"}
    for p in placements:
        label = labels[p]
        got: dict[str, list[float]] = {"before": [], "after": []}
        cpu: dict[str, list[dict[str, float]]] = {"before": [], "after": []}
        for r in range(repeat):
            for name, tree in (trees.items() if r % 2 == 0 else reversed(trees.items())):
                one = one_run_in(tree, p, duration_min)
                got[name].append(one["first_to_last_s"])
                cpu[name].append(one.get("cpu_s", {}))
            print(f"  {p} pair {r + 1}: before {got['before'][-1]:.2f} s, after {got['after'][-1]:.2f} s", flush=True)
        b, a = statistics.median(got["before"]), statistics.median(got["after"])
        rows.append((label, b, a))
        ratios = sorted(x / y for x, y in zip(got["after"], got["before"]))
        print(f"  {p}: after/before pair by pair {statistics.median(ratios):.3f} (median; range {ratios[0]:.3f}-"
              f"{ratios[-1]:.3f}); after faster in {sum(r < 1 for r in ratios)} of {len(ratios)} pairs", flush=True)
        cpu_rows.append((p, cpu))
    print(f"\n{'median of the pairs':40}{'before s':>10}{'after s':>10}{'before x':>10}{'after x':>10}"
          f"{'us/step b':>11}{'us/step a':>11}{'after/before':>14}")
    for label, b, a in rows:
        print(f"{label:40}{b:>10.2f}{a:>10.2f}{steps / b:>10.0f}{steps / a:>10.0f}{b / steps * 1e6:>11.0f}"
              f"{a / steps * 1e6:>11.0f}{a / b:>14.3f}")
    print("after/before > 1: the after tree takes longer (slower)")
    print(f"\n{'CPU per process, us per step (median)':40}{'before':>10}{'after':>10}{'after/before':>14}")
    for p, cpu in cpu_rows:
        for dev in sorted({d for runs in cpu.values() for run in runs for d in run}):
            b = statistics.median(run.get(dev, float("nan")) for run in cpu["before"]) / steps * 1e6
            a = statistics.median(run.get(dev, float("nan")) for run in cpu["after"]) / steps * 1e6
            print(f"{p + ' ' + dev:40}{b:>10.0f}{a:>10.0f}{a / b:>14.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--duration-min", type=float, default=120.0)
    ap.add_argument("--record", action="store_true", help="also run the recorder (CaseSpec(record=True))")
    ap.add_argument("--profile", type=Path, default=None, help="one more networked run under py-spy, output here")
    ap.add_argument("--against", type=Path, default=None, metavar="TREE",
                    help="alternate runs with another checkout and print both side by side")
    ap.add_argument("--placement", choices=("auto", "none", "both"), default="both",
                    help="with --against: which placements to compare")
    ap.add_argument("--one", choices=("auto", "none"), default=None, help=argparse.SUPPRESS)  # one run, JSON out
    a = ap.parse_args()
    if a.one is not None:
        with tempfile.TemporaryDirectory(prefix="bench-lockstep-") as d:
            print(json.dumps(networked_once(a.duration_min, False, Path(d), cpus=a.one)))
        return
    if a.against is not None:
        against(a.against, a.repeat, a.duration_min, ("auto", "none") if a.placement == "both" else (a.placement,))
        return
    tmp = Path(tempfile.mkdtemp(prefix="bench-lockstep-"))
    dur_s = a.duration_min * 60
    print(f"lockstep {a.duration_min:g}-minute case (patient 13, model-based), {a.repeat} runs each; "
          f"networked {'with' if a.record else 'without'} recorder; logs in {tmp}")
    placements = {"auto": "loop on one CPU (mcps up's default)", "none": "placement left to the OS"}
    net: dict[str, list[dict]] = {p: [] for p in placements}
    inproc = []
    for r in range(a.repeat):
        inproc.append(inprocess_once(dur_s))
        line = [f"  run {r + 1}:"]
        for p in placements:
            n = networked_once(a.duration_min, a.record, tmp, cpus=p)
            net[p].append(n)
            line.append(f"{p} {n['first_to_last_s']:.2f} s ({n['total_wall_s']:.1f} s with start-up and stop) |")
        print(" ".join(line), f"in-process {inproc[-1]:.3f} s")
    med = statistics.median
    ip = med(inproc)
    steps = int(round(dur_s))
    print(f"\n{'':52}{'wall s':>9}{'x real time':>13}{'us/step':>10}")
    res: dict = {"inprocess_s": round(ip, 4), "hops_per_step": HOPS}
    for p, label in placements.items():
        f2l = med(n["first_to_last_s"] for n in net[p])
        tot = med(n["total_wall_s"] for n in net[p])
        print(f"{'networked, ' + label:52}{f2l:>9.2f}{dur_s / f2l:>13.0f}{f2l / steps * 1e6:>10.0f}")
        print(f"{'  whole run incl. start-up and stop':52}{tot:>9.2f}{dur_s / tot:>13.0f}")
        res[p] = {"first_to_last_s": round(f2l, 3), "speedup_x_real_time": round(dur_s / f2l),
                  "us_per_step": round(f2l / steps * 1e6, 1), "us_per_hop": round(f2l / steps / HOPS * 1e6, 1)}
    print(f"{'in-process run_case':52}{ip:>9.3f}{dur_s / ip:>13.0f}{ip / steps * 1e6:>10.1f}")
    best = res["auto"]["speedup_x_real_time"]
    print(f"target >= 1000x real time (< {dur_s / 1000:.1f} s) with mcps up's default placement: "
          f"{'met' if best >= 1000 else 'MISSED'} ({best}x); OS placement {res['none']['speedup_x_real_time']}x")
    print(f"Zenoh hops per simulated step on the critical path: {HOPS} (patient->monitor->controller->pump->patient): "
          f"{res['auto']['us_per_hop']:.0f} us per hop on one CPU, {res['none']['us_per_hop']:.0f} us left to the OS, "
          "each including the node's work")
    if a.profile is not None:
        n = networked_once(a.duration_min, a.record, tmp, a.profile)
        print(f"\nprofiled run (py-spy attached, slower): {n['first_to_last_s']:.2f} s")
        for name, out in n["profile"].items():
            print(f"  {name}:")
            for line in summarise_profile(Path(out)):
                print(line)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
