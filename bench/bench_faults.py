"""Fault detection times: kill -9 each process of a running wall-clock case and time what happens.

Prints, per fault, the wall-clock time from the kill to its detection (the alarm or safe state) and
the outcome. Wall clock at speed 5; pump watchdog 5 s of case time (1 s wall), hold 5 s.
Run: .venv/bin/python bench/bench_faults.py
"""
from __future__ import annotations

import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import Procs, free_port, wait_for  # noqa: E402

from mcps.core import keys  # noqa: E402
from mcps.core.net import ZenohOptions, open_session  # noqa: E402

SPEED = "5"


def run(fault: str) -> tuple[float, str]:
    tmp = Path(tempfile.mkdtemp(prefix=f"fault-{fault}-"))
    port = free_port()
    hub = open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)))
    seen: list[tuple[float, str, dict]] = []
    subs = [hub.declare_subscriber(k, lambda s, k=k: seen.append((time.monotonic(), str(s.key_expr), json.loads(s.payload.to_bytes()))))
            for k in ("mcps/or1/*/*/alarm", keys.pump_status("or1", "pump1"), keys.any_of("or1", "controller", "state"))]
    p = Procs(tmp, port)
    args = {"recorder": ["record", "--out", str(tmp / "case.mcap")],
            "monitor": ["monitor", "--clock", "wall"],
            "pump": ["pump", "--clock", "wall", "--speed", SPEED, "--watchdog-s", "5", "--hold-s", "5"],
            "controller": ["controller", "--clock", "wall"],
            "patient": ["patient", "--clock", "wall", "--speed", SPEED, "--duration-min", "600"]}
    try:
        for n, a in args.items():
            p.start(n, *a)
        wait_for(lambda: sum(1 for _, k, d in seen if "/controller/" in k and d.get("mode") == "closed-loop") > 10,
                 what="closed loop", timeout_s=90)
        time.sleep(1.0)
        n0 = len(seen)
        t_kill = time.monotonic()
        if fault == "controller-hung":
            os.killpg(p.procs["controller"].pid, signal.SIGSTOP)
        else:
            p.kill9(fault)

        def first(pred):
            for t, k, d in seen[n0:]:
                if pred(k, d):
                    return t
            return None
        detect = {
            "controller": (lambda k, d: k.endswith("/alarm") and d["condition"] == "controller-silent",
                           "pump (liveliness): safe-hold (last rate, bounded) -> fallback stop; high alarm"),
            "controller-hung": (lambda k, d: k.endswith("/alarm") and d["condition"] == "controller-silent",
                                "pump (watchdog, SIGSTOP): safe-hold -> fallback stop; high alarm"),
            "pump": (lambda k, d: k.endswith("/alarm") and d["condition"] == "pump-absent",
                     "controller: pump-absent high alarm; patient receives no drug; loop resumes on restart"),
            "monitor": (lambda k, d: k.endswith("/alarm") and d["condition"] in ("bis-absent", "bis-invalid"),
                        "controller: open-loop on the model at the last target; medium alarm"),
            "patient": (lambda k, d: "/controller/" in k and d.get("mode") == "fallback",
                        "controller: open-loop fallback (no BIS); patient resumes from pump history on restart"),
            "recorder": (None, "devices unaffected; a restarted recorder marks the gap in its new file"),
        }[fault]
        if detect[0] is None:
            return float("nan"), detect[1]
        t = wait_for(lambda: first(detect[0]), what=f"detection of {fault}", timeout_s=60)
        return t - t_kill, detect[1]
    finally:
        if fault == "controller-hung":
            os.killpg(p.procs["controller"].pid, signal.SIGCONT)
        p.stop_all()
        for s in subs:
            s.undeclare()
        hub.close()


def main() -> None:
    print(f"{'killed':12s} {'detected after (wall s)':>24s}  outcome")
    for fault in ("controller", "controller-hung", "pump", "monitor", "patient", "recorder"):
        dt, outcome = run(fault)
        print(f"{fault:12s} {dt:24.3f}  {outcome}")


if __name__ == "__main__":
    main()
