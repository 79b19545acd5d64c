"""`mcps up`: the main job. One whole case, every device its own process, recorded to MCAP.

Embedded default: this process opens a Zenoh peer (the hub) listening on a free loopback port, or on
`--listen ENDPOINT`; each child connects to it and Zenoh's gossip meshes the peers. No router, nothing to
install. It prints the hub's endpoint and the `mcps cmd` line that reaches the case. The recorder starts (and
is seen alive) before any device publishes. The case ends when the patient ends (pump, monitor and
controller end with it); Ctrl-C stops every child cleanly.
"""
from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Optional

import numpy as np
import typer
import zenoh

from controller.node import ControllerNodeConfig, check_start_target
from devices.monitor.node import MonitorNodeConfig
from devices.patient.model import DEFAULT_PATIENT_ID
from devices.patient.node import DEFAULT_DURATION_S, PatientNodeConfig
from devices.pump.model import DrugLibraryEntry
from devices.pump.node import PumpNodeConfig
from devices.pump.safety import SafetyConfig
from mcps.app.cli_net import DISTURBANCE_HELP, TRUTH_HELP
from mcps.app.cli_options import console as make_console
from mcps.app.cli_options import parse_cpus, zenoh_options
from mcps.core import keys
from mcps.core.errors import McpsError
from mcps.core.messages import ControllerHistory, ControllerState, join_controller_history
from mcps.core.metrics import CaseMetrics, case_metrics
from mcps.core.net import ZenohOptions, open_session, replies
from mcps.core.procs import popen_guarded
from mcps.core.signing import SigningKey
from recorder.writer import RecorderConfig


class CaseError(McpsError, RuntimeError):
    """A case that could not run to its end (a process that did not come up or exited with an error)."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True, kw_only=True)
class CaseSpec:
    """One whole case as `mcps up` runs it; the defaults are the devices' and the controller's own."""

    room: str = keys.DEFAULT_ROOM
    patient: int = DEFAULT_PATIENT_ID
    algorithm: str = ControllerNodeConfig.algorithm
    # a two-drug law of controller.miso.MISO_CONTROLLERS ("": the single-drug case of `algorithm`): then pump2
    # delivers remifentanil (`mcps pump --drug remifentanil`), the patient follows both pumps and the controller is
    # controller.miso_node
    miso: str = ""
    duration_min: float = DEFAULT_DURATION_S / 60.0
    clock: str = "sim"
    speed: float = 1.0
    noise_seed: Optional[int] = None
    noise_std_bis: float = MonitorNodeConfig.noise_std_bis
    disturbance: str = PatientNodeConfig.disturbance
    truth: str = PatientNodeConfig.truth  # the patient's PK-PD model (mcps patient --truth)
    truth_seed: Optional[int] = PatientNodeConfig.truth_seed
    target_bis: Optional[float] = None  # the controller's BIS target (None: its algorithm's default)
    drug: DrugLibraryEntry = field(default_factory=DrugLibraryEntry)  # the pump's drug library entry
    safety: SafetyConfig = field(default_factory=SafetyConfig)  # the pump's lease, watchdog, hold, fallback, grace
    syringe_ml: float = PumpNodeConfig.syringe_ml
    out_dir: Path = Path("runs")
    record: bool = True
    rerun: bool = False
    # where the processes run: "auto" puts the four loop processes on one CPU and the recorder and viewer
    # on the others (see loop_cpus); "none" leaves placement to the OS; else a CPU list for the loop
    cpus: str = "auto"


LOOP = ("patient", "monitor", "pump", "pump2", "controller")
REMIFENTANIL_PUMP_ID = "pump2"  # the two-drug case's remifentanil pump (pump1 is the propofol pump)
CONTROLLER_ID = ControllerNodeConfig.dev_id  # the controller this runner starts (and asks for progress and the series)
OPERATOR_ID = "operator1"  # the case's operator: its key signs `mcps cmd`, the controller obeys only it


def loop_cpus(spec: CaseSpec) -> tuple[str | None, str | None]:
    """(CPUs of the loop's processes, CPUs of the recorder and viewer), as `mcps --cpus` lists; None: any.

    The loop is a chain (patient -> monitor -> controller -> pump, and the pump's answer back): one of its
    processes works at a time, so it loses nothing on one CPU and saves a cross-CPU wake-up per hop,
    which on these virtual machines costs more than the hop itself (bench/bench_lockstep.py and
    bench/bench_loop_latency.py print both placements). Machines with one CPU are left to the OS."""
    if spec.cpus == "none":
        return None, None
    if spec.cpus != "auto":
        return spec.cpus, None
    try:
        avail = sorted(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return None, None
    if len(avail) < 2:
        return None, None
    return str(avail[-1]), ",".join(map(str, avail[:-1]))


def case_step(step: int, t_s: float) -> int:
    """The case step of a controller decision: its lockstep step, or in wall clock (step -1) its second."""
    return step if step >= 0 else int(round(t_s))


def hub_endpoint(listen: str) -> str:
    """The endpoint the case's processes (and `mcps cmd`) connect to for a hub listening on `listen`: the same,
    with a wildcard address (0.0.0.0, [::]) as loopback. CaseError for an endpoint without a fixed port."""
    m = re.fullmatch(r"(tcp|udp|tls|quic)/(.+):([0-9]{1,5})", listen)
    if m is None or int(m[3]) == 0 or int(m[3]) > 65535:
        raise CaseError(f"--listen {listen!r}: give an endpoint with a port, e.g. tcp/127.0.0.1:7447")
    host = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]"}.get(m[2], m[2])
    return f"{m[1]}/{host}:{m[3]}"


def pump_args(s: CaseSpec) -> list[str]:
    """`mcps pump` options of the case's drug library entry, safety settings and syringe (each exactly)."""
    d = s.drug
    return ["--max-rate-ml-per-h", repr(d.max_rate_ml_per_h), "--concentration-mg-per-ml",
            repr(d.concentration_mg_per_ml), "--max-bolus-ml", repr(d.max_bolus_ml), "--max-dose-mg-per-h",
            repr(d.max_dose_mg_per_h), "--syringe-ml", repr(s.syringe_ml), *safety_args(s)]


def safety_args(s: CaseSpec) -> list[str]:
    """`mcps pump` options of the case's safety settings (lease, watchdog, hold, fallback, grace), each exactly."""
    f = s.safety
    return ["--lease-s", repr(f.lease_s), "--watchdog-s", repr(f.watchdog_s), "--hold-s", repr(f.hold_s),
            "--fallback-ml-per-h", repr(f.fallback_rate_ml_per_h), "--takeover-grace-s", repr(f.takeover_grace_s)]


@dataclass
class Child:
    name: str
    proc: subprocess.Popen


class CaseRunner:
    """Starts, watches and stops the processes of one case."""

    def __init__(self, spec: CaseSpec, join: tuple[str, ...] = (), net: ZenohOptions | None = None) -> None:
        """`net`: this runner's own session (the hub), which listens on `net.listen` (`mcps up --listen`), else
        on a free loopback port; every child connects to it (`endpoint`: the first of them, a wildcard address
        as loopback), and so does `mcps cmd --connect <endpoint>`. `join`: endpoints of an existing network to
        join (several rooms on one network). The children get the hub as their network, plus `net`'s `--cfg`
        entries."""
        self.spec = spec
        self.cpus = loop_cpus(spec)
        net = net if net is not None else ZenohOptions()
        self.endpoint = hub_endpoint(net.listen[0]) if net.listen else f"tcp/127.0.0.1:{free_port()}"
        self.port = int(self.endpoint.rsplit(":", 1)[1])
        hub = self.endpoint
        self.hub = open_session(replace(net, listen=net.listen or (hub,), connect=(*net.connect, *join)))
        self.child_net = ZenohOptions(connect=(hub,), listen=("tcp/127.0.0.1:0",), cfg=net.cfg)
        self.children: list[Child] = []
        self.operator_key: Path | None = None  # <run dir>/keys-*/operator1.key once started
        self.alive: set[str] = set()
        self.cv = threading.Condition()
        self._step = 0
        self.ended = threading.Event()
        # SIGINT (see `interrupt_on_sigint`) only sets this; the waiting loops raise KeyboardInterrupt at their own
        # check, never inside a Zenoh call or with a lock half taken (where an asynchronous interrupt can leave
        # the hub unable to close: CI saw `mcps up` hang after SIGINT, about one run in thirty under coverage)
        self.interrupted = threading.Event()
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        self.run_dir = spec.out_dir / f"{stamp}-{spec.room}-p{spec.patient}"
        self.mcap_path = self.run_dir / "session.mcap"
        # No subscription here on the loop's messages: each would add a destination to a put the loop waits
        # for (measured: ~13 % of a lockstep step for the controller's state alone). Progress comes from a
        # query of the controller's latest state (at most every 0.1 s), and a case without a recording
        # gets its series from the controller's history, queried once when the patient has ended.
        self.history: ControllerHistory | None = None  # of the case, once fetched
        self._last_poll = 0.0
        self._subs = [
            self.hub.liveliness().declare_subscriber(keys.any_alive(spec.room), self._on_alive, history=True),
        ]

    # -- observation ----------------------------------------------------------------------------
    def _on_alive(self, s) -> None:
        with self.cv:
            k = str(s.key_expr)
            (self.alive.add if s.kind == zenoh.SampleKind.PUT else self.alive.discard)(k)
            self.cv.notify_all()

    def poll(self) -> None:
        """Ask the controller for its latest state (progress)."""
        self._last_poll = time.monotonic()
        for m in replies(self.hub, keys.controller_state(self.spec.room, CONTROLLER_ID), ControllerState, 0.5):
            self._step = max(self._step, case_step(m.step, m.t_s))

    @property
    def step(self) -> int:
        """The latest step the controller has reported (asked at most every 0.1 s)."""
        if not self.hub.is_closed() and time.monotonic() - self._last_poll >= 0.1:
            self.poll()
        return self._step

    def fetch_history(self) -> ControllerHistory | None:
        """The controller's history (every decision's inputs), joined from its chunks; kept in self.history."""
        chunks = list(replies(self.hub, keys.controller_history(self.spec.room, CONTROLLER_ID), ControllerHistory, 5.0))
        self.history = join_controller_history(chunks) or self.history
        return self.history

    def wait_alive(self, kind: str, dev: str, timeout_s: float = 60.0) -> None:
        key = keys.alive(self.spec.room, kind, dev)
        deadline = time.monotonic() + timeout_s
        with self.cv:
            while key not in self.alive:
                self._check_children()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CaseError(f"{kind} {dev} did not come up within {timeout_s:.0f} s")
                self.cv.wait(min(left, 0.1))

    def _check_children(self) -> None:
        if self.interrupted.is_set():
            raise KeyboardInterrupt
        for c in self.children:
            rc = c.proc.poll()
            if rc is not None and rc != 0 and not self.ended.is_set():
                raise CaseError(f"{c.name} exited with code {rc}; see {self.run_dir / (c.name + '.log')}")

    # -- processes ------------------------------------------------------------------------------
    def spawn(self, name: str, args: list[str]) -> Child:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        logf = open(self.run_dir / f"{name}.log", "wb")
        cpus = self.cpus[0] if name in LOOP else self.cpus[1]
        cmd = [sys.executable, "-m", "mcps", *(["--cpus", cpus] if cpus else []), *args, "--room", self.spec.room,
               *self.child_net.to_args()]
        if self.spec.record and name in LOOP:
            cmd.append("--await-recorder")
        # one thread for numpy's BLAS: its idle workers would only spin on the loop's CPU
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        # its own process group, and SIGTERM from Linux if this process dies (even by SIGKILL)
        p = popen_guarded(cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
        c = Child(name, p)
        self.children.append(c)
        return c

    def start(self) -> None:
        s = self.spec
        clock = ["--clock", s.clock]
        if s.record:
            self.spawn("recorder", ["record", *clock, "--out", str(self.mcap_path), "--case-config",
                                    self.case_config_json()])
            self.wait_alive("recorder", RecorderConfig.dev_id)
        if s.rerun:
            self.spawn("viewer", ["view-live"])
        patient_id, monitor_id, pump_id = PatientNodeConfig.dev_id, MonitorNodeConfig.dev_id, PumpNodeConfig.dev_id
        mon = ["monitor", *clock, "--noise-stream", str(s.patient), "--patient", patient_id]
        if s.noise_seed is not None:
            mon += ["--noise-seed", str(s.noise_seed), "--noise-std", repr(s.noise_std_bis)]
        # signing key pairs for this case's controller, operator and monitor (mcps.core.signing): the pump
        # trusts only the controller's key (pump-trusts/), the controller its operator's and its monitor's
        # (and its own: controller-trusts/); a monitor's key never goes to the pump. In lockstep neither the
        # monitor nor the controller signs what the loop waits on (a simulation on one machine, every step on
        # the critical path: signing and verifying a command and a BIS sample cost ~0.3 ms of a ~0.8 ms step);
        # operator commands stay signed in every clock
        self.run_dir.mkdir(parents=True, exist_ok=True)
        key_dir = Path(tempfile.mkdtemp(prefix="keys-", dir=self.run_dir))  # its own, even in a shared run dir
        key_file, ctrl_pub = SigningKey.generate(CONTROLLER_ID).save_pair(key_dir)
        self.operator_key, op_pub = SigningKey.generate(OPERATOR_ID).save_pair(key_dir)
        mon_pubs: tuple[Path, ...] = ()
        if s.clock == "wall":
            mon_key, mon_pub = SigningKey.generate(monitor_id).save_pair(key_dir)
            mon, mon_pubs = [*mon, "--signing-key", str(mon_key)], (mon_pub,)
        self.spawn("monitor", mon)
        pump_trusts, ctrl_trusts = key_dir / "pump-trusts", key_dir / "controller-trusts"
        for trust_dir, pubs in ((pump_trusts, (ctrl_pub,)), (ctrl_trusts, (ctrl_pub, op_pub, *mon_pubs))):
            trust_dir.mkdir(mode=0o700)
            for pub in pubs:
                (trust_dir / pub.name).write_bytes(pub.read_bytes())
        signed = s.clock == "wall"
        self.spawn("pump", ["pump", *clock, "--speed", str(s.speed), *pump_args(s),
                            *(["--keys", str(pump_trusts)] if signed else [])])
        two: list[str] = []  # the controller's and the patient's remifentanil pump (two-drug case)
        if s.miso:
            self.spawn("pump2", ["pump", *clock, "--speed", str(s.speed), "--id", REMIFENTANIL_PUMP_ID, "--drug",
                                 "remifentanil", "--syringe-ml", repr(s.syringe_ml), *safety_args(s),
                                 *(["--keys", str(pump_trusts)] if signed else [])])
            two = ["--remifentanil-pump", REMIFENTANIL_PUMP_ID]
        self.spawn("controller", ["controller", *clock, "--algorithm", s.miso or s.algorithm, "--id", CONTROLLER_ID,
                                  "--patient", patient_id, "--monitor", monitor_id, "--pump", pump_id, *two,
                                  *(["--target-bis", repr(s.target_bis)] if s.target_bis is not None else []),
                                  *(["--signing-key", str(key_file)] if signed else []), "--keys", str(ctrl_trusts),
                                  "--operator", OPERATOR_ID])
        for kind, dev in (("monitor", MonitorNodeConfig.dev_id), ("pump", PumpNodeConfig.dev_id),
                          *((("pump", REMIFENTANIL_PUMP_ID),) if s.miso else ()), ("controller", CONTROLLER_ID)):
            self.wait_alive(kind, dev)
        self.spawn("patient", ["patient", *clock, "--speed", str(s.speed), "--patient", str(s.patient),
                               "--duration-min", str(s.duration_min), "--pump", pump_id, *two,
                               "--disturbance", s.disturbance,
                               "--truth", s.truth, *(["--truth-seed", str(s.truth_seed)] if s.truth_seed is not None else [])])

    def case_config_json(self) -> str:
        import json
        s = self.spec
        return json.dumps({"room": s.room, "patient": s.patient, "algorithm": s.miso or s.algorithm,
                           **({"drugs": ["propofol", "remifentanil"]} if s.miso else {}), "duration_min": s.duration_min,
                           "clock": s.clock, "speed": s.speed, "noise_seed": s.noise_seed,
                           "noise_std_bis": s.noise_std_bis, "disturbance": s.disturbance, "target_bis": s.target_bis,
                           "truth": s.truth, "truth_seed": s.truth_seed,
                           "max_rate_ml_per_h": s.drug.max_rate_ml_per_h,
                           "concentration_mg_per_ml": s.drug.concentration_mg_per_ml,
                           "max_bolus_ml": s.drug.max_bolus_ml, "max_dose_mg_per_h": s.drug.max_dose_mg_per_h,
                           "syringe_ml": s.syringe_ml, "endpoint": self.endpoint})

    def wait_end(self, progress=None, timeout_s: float | None = None) -> None:
        total = int(round(self.spec.duration_min * 60))
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        patient = next(c for c in self.children if c.name == "patient")
        while patient.proc.poll() is None:
            self._check_children()
            if progress is not None:
                progress(self.step, total)
            if deadline is not None and time.monotonic() > deadline:
                raise CaseError("case did not finish in time")
            time.sleep(0.1)
        if patient.proc.returncode != 0:
            raise CaseError(f"patient exited with code {patient.proc.returncode}")
        self.ended.set()  # the case is over: the others may now stop as they like
        if not self.spec.record:  # the series, from the controller, while it still runs
            until = time.monotonic() + 2.0
            while True:
                h = self.fetch_history()
                last = case_step(h.step[-1], h.t_s[-1]) if h is not None and h.step else -1
                if last >= total or time.monotonic() > until:  # its last decision may still be on its way
                    break
                time.sleep(0.05)
        if progress is not None:
            progress(total, total)

    def stop(self, timeout_s: float = 10.0) -> list[int]:
        """SIGINT every child (recorder last, so it sees the others leave), then wait; SIGKILL stragglers. The
        devices share one deadline (they stop at once, not one after the other), the recorder has its own: the
        whole stop takes at most twice `timeout_s` however many children there are."""
        order = [c for c in self.children if c.name != "recorder"] + [c for c in self.children if c.name == "recorder"]
        codes = []
        for group in (order[:-1], order[-1:]) if order and order[-1].name == "recorder" else (order,):
            for c in group:
                if c.proc.poll() is None:
                    try:
                        os.killpg(c.proc.pid, signal.SIGINT)
                    except ProcessLookupError:
                        pass
            deadline = time.monotonic() + timeout_s
            for c in group:
                try:
                    c.proc.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    os.killpg(c.proc.pid, signal.SIGKILL)
                    c.proc.wait()
                codes.append(c.proc.returncode)
        try:
            self.hub.close()
        except Exception:  # noqa: BLE001 - closing twice
            pass
        return codes

    def operator_line(self) -> str:
        """The `mcps cmd` command (without its action) that reaches this case: signed by its operator's key,
        in its room, through its hub's endpoint."""
        key = f" --signing-key {self.operator_key}" if self.operator_key is not None else ""
        return f"{_mcps_exe()} cmd{key} --room {self.spec.room} --connect {self.endpoint}"

    def metrics(self) -> tuple[CaseMetrics | None, str]:
        """The case's metrics and what they are computed on (`recorder.info.recording_metrics` of the recording;
        without one, the measured BIS the controller took in against the case's BIS target); None when the
        series could not be read or is too short."""
        from recorder.info import ASSUMED_TARGET_BIS, MIN_METRIC_SAMPLES, recording_metrics
        from recorder.reading import RecordingError, load
        if self.spec.record:
            try:
                return recording_metrics(load(self.mcap_path))
            except (RecordingError, OSError):
                return None, ""
        t, bis, valid, rate = self.history_series()
        if len(t) <= MIN_METRIC_SAMPLES:
            return None, ""
        target = ASSUMED_TARGET_BIS if self.spec.target_bis is None else self.spec.target_bis
        basis = (f"measured BIS as the controller took it in, invalid readings as such (no recording: operator "
                 f"target changes unknown), target {target:g}")
        return case_metrics(t, bis, valid, target, rate, 1.0), basis

    def doses_mg(self) -> dict[str, float]:
        """Each drug's total given in the case (mg), from its pump's last recorded status ({} without a
        recording): what the closing summary of a two-drug case shows."""
        from mcps.core.messages import PumpStatus
        from recorder.reading import RecordingError, load
        if not (self.spec.record and self.mcap_path.exists()):
            return {}
        try:
            statuses = load(self.mcap_path).typed(PumpStatus)
        except RecordingError:
            return {}
        last: dict[str, float] = {}
        for d in statuses:
            last[d.msg.drug] = d.msg.infused_mg
        order = ("propofol", "remifentanil")
        return dict(sorted(last.items(), key=lambda kv: (order.index(kv[0]) if kv[0] in order else 2, kv[0])))

    def series(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t_s, measured BIS, delivered mg/s) of the case: from the recording, else from the controller's history."""
        if self.spec.record and self.mcap_path.exists():
            from recorder.info import case_series
            from recorder.reading import RecordingError, load
            try:
                t, bis, rate, _ = case_series(load(self.mcap_path))
                return t, bis, rate
            except RecordingError:
                return np.zeros(0), np.zeros(0), np.zeros(0)
        t, bis, _, rate = self.history_series()
        return t, bis, rate

    def history_series(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t_s, measured BIS, its validity, delivered mg/s) of the case from the controller's history: one entry
        per case step with a decision and the pump's delivery over it (the end-of-case reading has none)."""
        bis_at: dict[int, tuple[float, bool]] = {}
        rate_at: dict[int, float] = {}
        h = self.history
        if h is not None:
            for t_s, step, b, ok, d in zip(h.t_s, h.step, h.input_bis, h.input_bis_valid, h.input_delivered_mg_per_s):
                k = case_step(step, t_s)
                bis_at[k] = (b, ok)
                if k >= 1:
                    rate_at[k - 1] = d  # what the pump delivered over the period before k
        steps = sorted(k for k in bis_at if k in rate_at)
        return (np.array(steps, dtype=float), np.array([bis_at[k][0] for k in steps]),
                np.array([bis_at[k][1] for k in steps], dtype=bool), np.array([rate_at[k] for k in steps]))


_SPEC = CaseSpec()  # the defaults of the options below
_DRUG, _SAFETY = _SPEC.drug, _SPEC.safety


@zenoh_options
def up(
    patient: int = typer.Option(_SPEC.patient, "--patient", help="Table 1 patient (1-13)."),
    algorithm: str = typer.Option(_SPEC.algorithm, "--algorithm", help="model-based, pid or tci."),
    miso: str = typer.Option(_SPEC.miso, "--controller", show_default="none: one drug, --algorithm",
                             help="A two-drug controller (miso-pid): propofol on pump1 and remifentanil on pump2, "
                                  "the patient on both (the Bouillon 2004 surface)."),
    duration_min: float = typer.Option(_SPEC.duration_min, "--duration-min", help="Length of the case in minutes "
                                       "(case time)."),
    clock: str = typer.Option(_SPEC.clock, "--clock", help="sim (lockstep, as fast as possible) or wall."),
    speed: float = typer.Option(_SPEC.speed, "--speed", help="Wall-clock pacing factor (10 = ten times real time)."),
    target_bis: Optional[float] = typer.Option(_SPEC.target_bis, "--target-bis", show_default="the algorithm's, 50",
                                               help="The controller's BIS target."),
    noise_seed: Optional[int] = typer.Option(_SPEC.noise_seed, "--noise-seed", show_default="none: no noise",
                                             help="Seed of the monitor's BIS noise; without it the BIS has no noise."),
    noise_std: float = typer.Option(_SPEC.noise_std_bis, "--noise-std", help="Standard deviation of the BIS noise "
                                    "(with --noise-seed)."),
    disturbance: str = typer.Option(_SPEC.disturbance, "--disturbance", help=DISTURBANCE_HELP),
    truth: str = typer.Option(_SPEC.truth, "--truth", help=TRUTH_HELP),
    truth_seed: Optional[int] = typer.Option(_SPEC.truth_seed, "--truth-seed", show_default="none: typical values",
                                             help="Seed drawing the truth model's PK-PD variability."),
    max_rate: float = typer.Option(_DRUG.max_rate_ml_per_h, "--max-rate-ml-per-h", help="The pump's drug library "
                                   "maximum rate (mL/h)."),
    concentration: float = typer.Option(_DRUG.concentration_mg_per_ml, "--concentration-mg-per-ml",
                                        help="Propofol concentration of the pump's syringe."),
    max_bolus: float = typer.Option(_DRUG.max_bolus_ml, "--max-bolus-ml", help="The pump's largest bolus (mL)."),
    max_dose: float = typer.Option(_DRUG.max_dose_mg_per_h, "--max-dose-mg-per-h", help="The pump's rolling "
                                   "one-hour dose limit (mg)."),
    syringe: float = typer.Option(_SPEC.syringe_ml, "--syringe-ml", help="Syringe volume at the start (mL)."),
    lease_s: float = typer.Option(_SAFETY.lease_s, "--lease-s", help="The pump's control lease (case s)."),
    watchdog_s: float = typer.Option(_SAFETY.watchdog_s, "--watchdog-s", help="The pump's watchdog: a silent "
                                     "controller for this long (case s) sends it to its safe state."),
    hold_s: float = typer.Option(_SAFETY.hold_s, "--hold-s", help="Safe state: the last rate held this long (case s)."),
    fallback: float = typer.Option(_SAFETY.fallback_rate_ml_per_h, "--fallback-ml-per-h", help="Safe state after "
                                   "the hold: this rate (0 = stop)."),
    grace_s: float = typer.Option(_SAFETY.takeover_grace_s, "--takeover-grace-s", help="Seconds after the lease "
                                  "holder's death before another controller may take the lease."),
    room: str = typer.Option(_SPEC.room, "--room", help="Operating room / bed of the case."),
    out: Path = typer.Option(_SPEC.out_dir, "--out", help="Folder for the session's recording and logs."),
    record: bool = typer.Option(_SPEC.record, "--record/--no-record", help="Record the case to MCAP."),
    rerun_live: bool = typer.Option(_SPEC.rerun, "--rerun", help="Stream the case to a Rerun viewer while it runs."),
    loop_cpus_opt: str = typer.Option(_SPEC.cpus, "--loop-cpus", help="CPUs of patient, monitor, pump and controller: "
                                      "auto (one CPU, the recorder on the others), none (the OS decides) "
                                      "or a list such as 1 or 0-1."),
    *, net: ZenohOptions,
) -> None:
    """Run a whole case: patient, monitor, pump, controller and recorder as separate processes.

    The Zenoh options are this process's own session, the hub every child connects to: `--listen ENDPOINT`
    (e.g. tcp/127.0.0.1:7447) fixes its endpoint, else it takes a free loopback port; either is printed with
    the `mcps cmd` line that reaches the case. `--cfg` entries are handed to the children too."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from controller.base import ControllerSetup, available, create
    from controller.discovery import DEFAULT_TRAITS
    from devices.monitor.model import disturbance_by_name
    from devices.patient.model import patient_by_id, truth_patient
    from mcps.app.report import metrics_table

    console = make_console()
    from controller.miso import MISO_CONTROLLERS, make_miso
    if algorithm not in available():
        raise typer.BadParameter(f"unknown algorithm {algorithm!r}; available: {', '.join(available())}")
    if miso and miso not in MISO_CONTROLLERS:
        raise typer.BadParameter(f"--controller {miso!r}: known two-drug controllers: {', '.join(sorted(MISO_CONTROLLERS))}")
    if miso and truth != "schnider":
        raise typer.BadParameter(f"--truth {truth}: a two-drug case's patient is Schnider propofol + Minto "
                                 "remifentanil on the Bouillon 2004 surface (--truth schnider)")
    patient_by_id(patient)
    if clock not in ("sim", "wall") or not speed > 0 or not duration_min > 0:
        raise typer.BadParameter("--clock sim|wall, --speed > 0, --duration-min > 0")
    disturbance_by_name(disturbance)
    truth_patient(patient_by_id(patient), truth, truth_seed)  # a bad --truth / --truth-seed: its message
    if target_bis is not None and miso:  # the law's own check, then the clinical range an operator's target has
        make_miso(miso, 1, 1.0, target_bis=target_bis)
        lim = ControllerNodeConfig().limits
        if not lim.target_bis_min <= target_bis <= lim.target_bis_max:
            raise typer.BadParameter(f"--target-bis {target_bis:g} outside the clinical range "
                                     f"{lim.target_bis_min:g}-{lim.target_bis_max:g}")
    elif target_bis is not None:  # the controller's own checks, before any process starts (ControllerError): its
        # algorithm's range, then the clinical range of the controller this case starts (an operator's target)
        check_start_target(create(algorithm, ControllerSetup((DEFAULT_TRAITS,), 1.0), target_bis=target_bis),
                           ControllerNodeConfig().limits)
    if rerun_live:  # a viewer that cannot open would end the case: refuse before anything starts
        from recorder.view import ViewError, check_display
        try:
            check_display()
        except ViewError:
            raise CaseError("--rerun needs a display (DISPLAY and WAYLAND_DISPLAY are unset); run the case without "
                          "it and convert its recording: mcps view runs/<case>/session.mcap --save case.rrd") from None
    if loop_cpus_opt not in ("auto", "none"):
        try:
            parse_cpus(loop_cpus_opt)
        except ValueError as e:
            raise typer.BadParameter(str(e)) from None
    drug = DrugLibraryEntry(concentration_mg_per_ml=concentration, max_rate_ml_per_h=max_rate, max_bolus_ml=max_bolus,
                            max_dose_mg_per_h=max_dose)  # checked as built (PumpError)
    safety = SafetyConfig(lease_s=lease_s, watchdog_s=watchdog_s, hold_s=hold_s, fallback_rate_ml_per_h=fallback,
                          takeover_grace_s=grace_s)
    spec = CaseSpec(room=room, patient=patient, algorithm=algorithm, miso=miso, duration_min=duration_min, clock=clock, speed=speed,
                    noise_seed=noise_seed, noise_std_bis=noise_std, disturbance=disturbance, truth=truth,
                    truth_seed=truth_seed, target_bis=target_bis,
                    drug=drug, safety=safety, syringe_ml=syringe, out_dir=out, record=record, rerun=rerun_live,
                    cpus=loop_cpus_opt)
    runner = CaseRunner(spec, net=net)
    console.print(f"endpoint: {runner.endpoint} (room {room})", soft_wrap=True)
    interrupted = False
    signal.signal(signal.SIGINT, lambda signum, frame: runner.interrupted.set())
    try:
        with Progress(TextColumn("[bold]case"), BarColumn(), TextColumn("{task.completed:.0f}/{task.total:.0f} s"),
                      TimeElapsedColumn(), console=console) as prog:
            task = prog.add_task("case", total=duration_min * 60)
            runner.start()
            if runner.operator_key is not None:
                prog.console.print(f"operator: {runner.operator_line()} set-target-bis 45", soft_wrap=True)
            runner.wait_end(lambda k, n: prog.update(task, completed=k, total=n))
    except KeyboardInterrupt:
        interrupted = True
        console.print("[yellow]interrupted: stopping every process[/yellow]")
    except CaseError as e:
        console.print(f"[red]error:[/red] {e}")
        runner.stop()
        raise typer.Exit(1) from None
    finally:
        codes = runner.stop()
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if not interrupted:
        rows, basis = runner.metrics()
        if rows is None:
            console.print("[yellow]no metrics: the case's series could not be read "
                          f"({'recording' if record else 'controller history'} missing or too short)[/yellow]")
        else:
            console.print(metrics_table([(str(patient), rows)], title=f"patient {patient}, {miso or algorithm}, "
                                        f"{clock} clock", basis=basis,
                                        target0_bis=50.0 if target_bis is None else target_bis))
        if miso:
            doses = runner.doses_mg()
            console.print("doses: " + ("; ".join(f"{drug} {mg:.1f} mg" if drug == "propofol" else
                                                 f"{drug} {mg * 1000.0:.0f} ug" for drug, mg in doses.items())
                                       or "not in the recording"), soft_wrap=True)
    console.print(f"processes stopped (exit codes {codes}); logs in {runner.run_dir}", soft_wrap=True)
    if record:
        name = _mcps_exe()
        console.print(f"recording: {runner.mcap_path}\n  view it:  {name} view {runner.mcap_path}\n"
                      f"  inspect:  {name} info {runner.mcap_path}", soft_wrap=True)
    if interrupted:
        raise typer.Exit(130)

def _mcps_exe() -> str:
    """How to call `mcps` from here: the venv's, relative when that is shorter."""
    exe = Path(sys.executable).parent / "mcps"
    return str(exe) if exe.exists() and os.path.relpath(exe).startswith("..") else (
        os.path.relpath(exe) if exe.exists() else "mcps")


COMMANDS = {"up": up}
