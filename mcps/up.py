"""`mcps up`: the main job. One whole case, every device its own process, recorded to MCAP.

Embedded default: this process opens a Zenoh peer listening on a free loopback port; each child
connects to it and Zenoh's gossip meshes the peers. No router, nothing to install. The recorder
starts (and is seen alive) before any device publishes. Ctrl-C stops every child cleanly.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Optional

import numpy as np
import typer
import zenoh

from mcps import keys
from mcps.cli import app
from mcps.messages import ControllerState, MessageError, decode
from mcps.net import ZenohOptions, open_session


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class CaseSpec:
    room: str = "or1"
    patient: int = 13
    algorithm: str = "model-based"
    duration_min: float = 20.0
    clock: str = "sim"
    speed: float = 1.0
    noise_seed: Optional[int] = None
    disturbance: str = "none"
    out_dir: Path = Path("runs")
    record: bool = True
    rerun: bool = False
    extra: dict = field(default_factory=dict)


@dataclass
class Child:
    name: str
    proc: subprocess.Popen


class CaseRunner:
    """Starts, watches and stops the processes of one case."""

    def __init__(self, spec: CaseSpec, join: tuple[str, ...] = ()) -> None:
        """`join`: endpoints of an existing network to join (several rooms on one network)."""
        self.spec = spec
        self.port = free_port()
        self.hub = open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{self.port}",), connect=tuple(join)))
        self.net_args = ["--connect", f"tcp/127.0.0.1:{self.port}", "--listen", "tcp/127.0.0.1:0"]
        self.children: list[Child] = []
        self.alive: set[str] = set()
        self.cv = threading.Condition()
        self._step = 0
        self._drain_lock = threading.Lock()
        self.bis: dict[int, float] = {}
        self.rate: dict[int, float] = {}
        self.ended = threading.Event()
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        self.run_dir = spec.out_dir / f"{stamp}-{spec.room}-p{spec.patient}"
        self.mcap_path = self.run_dir / "session.mcap"
        # One subscription on the controller's state, which it publishes after its pump command, i.e. off the
        # loop's path: the progress and (without a recording) the case's series. A subscription here on the
        # patient's, monitor's or pump's messages would add a destination to the puts the loop waits for.
        # Its samples wait in a ring in Zenoh (no Python callback per step competing with the devices for
        # the CPU) and are drained every 0.1 s by wait_end; a ring never blocks the network when full.
        self._states = self.hub.declare_subscriber(keys.any_of(spec.room, "controller", "state"),
                                                   zenoh.handlers.RingChannel(1 << 16))
        self._subs = [
            self.hub.liveliness().declare_subscriber(keys.any_alive(spec.room), self._on_alive, history=True),
            self._states,
        ]

    # -- observation ----------------------------------------------------------------------------
    def _on_alive(self, s) -> None:
        with self.cv:
            k = str(s.key_expr)
            (self.alive.add if s.kind == zenoh.SampleKind.PUT else self.alive.discard)(k)
            self.cv.notify_all()

    @staticmethod
    def _decoded(sample, msg_type):
        """The sample's message, or None when it does not validate (the devices log those)."""
        try:
            return decode(sample.payload.to_bytes(), msg_type, str(sample.key_expr))
        except MessageError:
            return None

    def drain(self) -> None:
        """Take in the controller states received so far."""
        with self._drain_lock:
            while (s := self._states.try_recv()) is not None:
                self._on_controller(s)

    @property
    def step(self) -> int:
        """The latest step the controller has reported."""
        if not self.hub.is_closed():
            self.drain()
        return self._step

    def _on_controller(self, s) -> None:
        m = self._decoded(s, ControllerState)
        if m is None:
            return
        k = m.step if m.step >= 0 else int(round(m.t_s))  # wall clock: 1 s samples
        self._step = max(self._step, k)
        if not self.spec.record:  # with a recording the series come from the file
            self.bis[k] = m.input_bis
            if k >= 1:
                self.rate[k - 1] = m.input_delivered_mg_per_s  # what the pump delivered over the period before k

    def wait_alive(self, kind: str, dev: str, timeout_s: float = 60.0) -> None:
        key = keys.alive(self.spec.room, kind, dev)
        deadline = time.monotonic() + timeout_s
        with self.cv:
            while key not in self.alive:
                self._check_children()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RuntimeError(f"{kind} {dev} did not come up within {timeout_s:.0f} s")
                self.cv.wait(min(left, 0.1))

    def _check_children(self) -> None:
        for c in self.children:
            rc = c.proc.poll()
            if rc is not None and rc != 0 and not self.ended.is_set():
                raise RuntimeError(f"{c.name} exited with code {rc}; see {self.run_dir / (c.name + '.log')}")

    # -- processes ------------------------------------------------------------------------------
    def spawn(self, name: str, args: list[str]) -> Child:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        logf = open(self.run_dir / f"{name}.log", "wb")
        cmd = [sys.executable, "-m", "mcps", *args, "--room", self.spec.room, *self.net_args]
        if self.spec.record and name in ("patient", "monitor", "pump", "controller"):
            cmd.append("--await-recorder")
        p = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        c = Child(name, p)
        self.children.append(c)
        return c

    def start(self) -> None:
        s = self.spec
        clock = ["--clock", s.clock]
        if s.record:
            self.spawn("recorder", ["record", "--out", str(self.mcap_path), "--case-config", self.case_config_json()])
            self.wait_alive("recorder", "recorder1")
        if s.rerun:
            self.spawn("viewer", ["view-live"])
        mon = ["monitor", *clock, "--noise-stream", str(s.patient), "--disturbance", s.disturbance]
        if s.noise_seed is not None:
            mon += ["--noise-seed", str(s.noise_seed)]
        self.spawn("monitor", mon)
        self.spawn("pump", ["pump", *clock, "--speed", str(s.speed)])
        self.spawn("controller", ["controller", *clock, "--algorithm", s.algorithm])
        for kind, dev in (("monitor", "monitor1"), ("pump", "pump1"), ("controller", "controller1")):
            self.wait_alive(kind, dev)
        self.spawn("patient", ["patient", *clock, "--speed", str(s.speed), "--patient", str(s.patient),
                               "--duration-min", str(s.duration_min)])

    def case_config_json(self) -> str:
        import json
        s = self.spec
        return json.dumps({"room": s.room, "patient": s.patient, "algorithm": s.algorithm, "duration_min": s.duration_min,
                           "clock": s.clock, "speed": s.speed, "noise_seed": s.noise_seed, "disturbance": s.disturbance})

    def wait_end(self, progress=None, timeout_s: float | None = None) -> None:
        total = int(round(self.spec.duration_min * 60))
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        patient = next(c for c in self.children if c.name == "patient")
        while patient.proc.poll() is None:
            self._check_children()
            self.drain()
            if progress is not None:
                progress(self.step, total)
            if deadline is not None and time.monotonic() > deadline:
                raise RuntimeError("case did not finish in time")
            time.sleep(0.1)
        if patient.proc.returncode != 0:
            raise RuntimeError(f"patient exited with code {patient.proc.returncode}")
        self.ended.set()  # the case is over: the others may now stop as they like
        if progress is not None:
            progress(total, total)

    def stop(self, timeout_s: float = 10.0) -> list[int]:
        """SIGINT every child (recorder last, so it sees the others leave), then wait; SIGKILL stragglers."""
        order = [c for c in self.children if c.name != "recorder"] + [c for c in self.children if c.name == "recorder"]
        codes = []
        for group in (order[:-1], order[-1:]) if order and order[-1].name == "recorder" else (order,):
            for c in group:
                if c.proc.poll() is None:
                    try:
                        os.killpg(c.proc.pid, signal.SIGINT)
                    except ProcessLookupError:
                        pass
            for c in group:
                try:
                    c.proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    os.killpg(c.proc.pid, signal.SIGKILL)
                    c.proc.wait()
                codes.append(c.proc.returncode)
        try:
            if not self.hub.is_closed():
                self.drain()  # the last states, before the session (and its ring) goes
            self.hub.close()
        except Exception:  # noqa: BLE001 - closing twice
            pass
        return codes

    def series(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t_s, measured BIS, delivered mg/s) of the case: from the recording, else from the subscriptions."""
        if self.spec.record and self.mcap_path.exists():
            from recorder.info import case_series
            from recorder.reading import RecordingError, load
            try:
                t, bis, rate, _ = case_series(load(self.mcap_path))
                return t, bis, rate
            except RecordingError:
                return np.zeros(0), np.zeros(0), np.zeros(0)
        if not self.hub.is_closed():
            self.drain()
        steps = sorted(k for k in self.bis if k in self.rate)
        return (np.array(steps, dtype=float), np.array([self.bis[k] for k in steps]),
                np.array([self.rate[k] for k in steps]))


@app.command()
def up(
    patient: int = typer.Option(13, "--patient", help="Table 1 patient (1-13)."),
    algorithm: str = typer.Option("model-based", "--algorithm", help="model-based, pid or tci."),
    duration_min: float = typer.Option(20.0, "--duration-min"),
    clock: str = typer.Option("sim", "--clock", help="sim (lockstep, as fast as possible) or wall."),
    speed: float = typer.Option(1.0, "--speed", help="Wall-clock pacing factor."),
    noise_seed: Optional[int] = typer.Option(None, "--noise-seed"),
    disturbance: str = typer.Option("none", "--disturbance", help="none, step or struys."),
    room: str = typer.Option("or1", "--room"),
    out: Path = typer.Option(Path("runs"), "--out", help="Folder for the session's recording and logs."),
    record: bool = typer.Option(True, "--record/--no-record"),
    rerun_live: bool = typer.Option(False, "--rerun", help="Stream the case to a Rerun viewer while it runs."),
) -> None:
    """Run a whole case: patient, monitor, pump, controller and recorder as separate processes."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from controller.base import available
    from devices.monitor.model import MonitorError, disturbance_by_name
    from mcps.report import metrics_table
    from mcps.metrics import case_metrics

    console = Console()
    if algorithm not in available():
        raise typer.BadParameter(f"unknown algorithm {algorithm!r}; available: {', '.join(available())}")
    if not 1 <= patient <= 13:
        raise typer.BadParameter("--patient must be 1-13")
    if clock not in ("sim", "wall") or not speed > 0 or not duration_min > 0:
        raise typer.BadParameter("--clock sim|wall, --speed > 0, --duration-min > 0")
    try:
        disturbance_by_name(disturbance)
    except MonitorError as e:
        raise typer.BadParameter(str(e)) from None
    spec = CaseSpec(room, patient, algorithm, duration_min, clock, speed, noise_seed, disturbance, out, record, rerun_live)
    runner = CaseRunner(spec)
    interrupted = False
    try:
        with Progress(TextColumn("[bold]case"), BarColumn(), TextColumn("{task.completed:.0f}/{task.total:.0f} s"),
                      TimeElapsedColumn(), console=console) as prog:
            task = prog.add_task("case", total=duration_min * 60)
            runner.start()
            runner.wait_end(lambda k, n: prog.update(task, completed=k, total=n))
    except KeyboardInterrupt:
        interrupted = True
        console.print("[yellow]interrupted: stopping every process[/yellow]")
    except RuntimeError as e:
        console.print(f"[red]error:[/red] {e}")
        runner.stop()
        raise typer.Exit(1)
    finally:
        codes = runner.stop()
    t, bis, rate = runner.series()
    if len(t) > 10 and not interrupted:
        m = case_metrics(t, bis, rate, 1.0)
        console.print(metrics_table([(str(patient), m)], title=f"patient {patient}, {algorithm}, {clock} clock "
                                                              "(metrics on the measured BIS)"))
    console.print(f"processes stopped (exit codes {codes}); logs in {runner.run_dir}")
    if record:
        exe = Path(sys.executable).parent / "mcps"
        prog = str(exe) if exe.exists() and os.path.relpath(exe).startswith("..") else (
            os.path.relpath(exe) if exe.exists() else "mcps")
        console.print(f"recording: {runner.mcap_path}\n  view it:  {prog} view {runner.mcap_path}\n"
                      f"  inspect:  {prog} info {runner.mcap_path}")
    if interrupted:
        raise typer.Exit(130)
