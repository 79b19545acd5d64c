"""Screenshots of the Rerun view of five cases, to look at the display as a clinician would.

    .venv/bin/python tools/screenshots.py OUT_DIR [--minutes 25] [--work DIR]

Records five cases with `mcps up` (each device its own process, recorded to MCAP), three with propofol alone:

    noise-free      lockstep, no noise, no stimulation
    struys-noisy    lockstep, BIS noise (seed 1) and the Struys 2004 stimulation profile
    electrode-off   wall clock at 20x, BIS noise; with `mcps cmd`: the target BIS to 45 at a fifth of the
                    case, `fault monitor/monitor1 electrode-off on` at a third and `... off` two case
                    minutes later, a 20 mg bolus at 60 %

and two two-drug cases (`mcps up --controller miso-pid`: propofol on pump1, remifentanil on pump2):

    two-drug        lockstep, BIS noise (seed 1) and the Struys 2004 stimulation profile
    two-drug-occlusion  wall clock at 20x, BIS noise; with `mcps cmd`: `fault pump/pump2 occlusion on` at a
                    third of the case and `... off` three case minutes later

converts each with `mcps view FILE --save FILE.rrd` and has the Rerun viewer screenshot it under a
virtual X server (Xvfb with Mesa's software Vulkan: Debian packages xvfb, mesa-vulkan-drivers, libvulkan1):
OUT_DIR/<case>.png, 1400x900 logical pixels. The X server is this script's own and stops with it. With
`--report`, each case's `mcps report` page is screenshot too, by headless chromium: OUT_DIR/<case>-report.png.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
MCPS = [str(BIN / "mcps")] if (BIN / "mcps").exists() else [sys.executable, "-m", "mcps"]
RERUN = [str(BIN / "rerun")] if (BIN / "rerun").exists() else [sys.executable, "-m", "rerun"]
VULKAN_ICD = "/usr/share/vulkan/icd.d/lvp_icd.x86_64.json"  # Mesa's software rasteriser (lavapipe)
WINDOW = "1400x900"
SPEED = 20.0  # the electrode-off case's wall-clock pacing


class ScreenshotError(RuntimeError):
    """A step of making the screenshots failed: what failed and what it printed."""

    def __init__(self, what: str, output: str = "") -> None:
        super().__init__(f"{what}" + (f":\n{output.strip()[-3000:]}" if output.strip() else ""))


@dataclass(frozen=True)
class Case:
    name: str
    up_args: tuple[str, ...]
    electrode_off: bool = False
    occlusion: bool = False  # the remifentanil pump occluded (a two-drug case)


CASES = (
    Case("noise-free", ()),
    Case("struys-noisy", ("--noise-seed", "1", "--disturbance", "struys")),
    Case("electrode-off", ("--noise-seed", "2", "--clock", "wall", "--speed", f"{SPEED:g}"), electrode_off=True),
    Case("two-drug", ("--controller", "miso-pid", "--noise-seed", "1", "--disturbance", "struys")),
    Case("two-drug-occlusion", ("--controller", "miso-pid", "--noise-seed", "2", "--clock", "wall", "--speed",
                                f"{SPEED:g}"), occlusion=True),
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _session_mcap(out: Path, log: str) -> Path:
    found = sorted(out.glob("*/session.mcap"))
    if not found:
        raise ScreenshotError(f"no recording under {out}", log)
    return found[-1]


def _cmd(port: int, *args: str) -> None:
    r = subprocess.run([*MCPS, "cmd", "--connect", f"tcp/127.0.0.1:{port}", *args], capture_output=True, text=True,
                       timeout=60)
    if r.returncode != 0:
        raise ScreenshotError(f"mcps cmd {' '.join(args)} failed", r.stdout + r.stderr)


def record(case: Case, minutes: float, work: Path) -> Path:
    """One case recorded by `mcps up`; its session.mcap."""
    out = work / case.name
    port = free_port()
    argv = [*MCPS, "up", "--duration-min", f"{minutes:g}", "--out", str(out), "--listen", f"tcp/127.0.0.1:{port}",
            *case.up_args]
    log_path = work / f"{case.name}.up.log"
    with open(log_path, "w") as log:
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, start_new_session=True)
        try:
            if case.electrode_off:
                _electrode_off(p, log_path, port, minutes)
            if case.occlusion:
                _occlusion(p, log_path, port, minutes)
            rc = p.wait(timeout=600 + minutes * 60.0 / SPEED * 3)
        finally:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
                p.wait(60)
    text = log_path.read_text()
    if rc != 0:
        raise ScreenshotError(f"mcps up for {case.name} exited with {rc}", text)
    return _session_mcap(out, text)


def _signing_key(log_path: Path, p: subprocess.Popen[bytes]) -> str:
    """The case operator's key, from the `operator:` line `mcps up` prints (the controller obeys only it)."""
    deadline = time.monotonic() + 120.0
    while not (m := re.search(r"--signing-key (\S+)", log_path.read_text())):
        if p.poll() is not None or time.monotonic() > deadline:
            raise ScreenshotError("mcps up printed no operator command", log_path.read_text())
        time.sleep(0.1)
    return m.group(1)


def _electrode_off(p: subprocess.Popen[bytes], log_path: Path, port: int, minutes: float) -> None:
    """The issue's interactive case: the target to 45 at a fifth of the case, electrodes off at a third and
    back on two case minutes later, a 20 mg bolus at 60 %."""
    key = _signing_key(log_path, p)
    off_s = minutes * 60.0 / 3.0
    _run_plan(p, log_path, port, ((minutes * 12.0, ("--signing-key", key, "set-target-bis", "45")),
                                  (off_s, ("fault", "monitor/monitor1", "electrode-off", "on")),
                                  (off_s + 120.0, ("fault", "monitor/monitor1", "electrode-off", "off")),
                                  (minutes * 36.0, ("--signing-key", key, "bolus", "20"))))


def _occlusion(p: subprocess.Popen[bytes], log_path: Path, port: int, minutes: float) -> None:
    """The remifentanil pump occluded at a third of the case and cleared three case minutes later."""
    _signing_key(log_path, p)  # (printed once every device runs)
    on_s = minutes * 60.0 / 3.0
    _run_plan(p, log_path, port, ((on_s, ("fault", "pump/pump2", "occlusion", "on")),
                                  (on_s + 180.0, ("fault", "pump/pump2", "occlusion", "off"))))


def _run_plan(p: subprocess.Popen[bytes], log_path: Path, port: int,
              plan: tuple[tuple[float, tuple[str, ...]], ...]) -> None:
    """Send each `mcps cmd` of `plan` at its case second. The case time is read from the patient's states on
    the case's own Zenoh hub; the commands are sent with `mcps cmd` (so they land within about a second of
    wall clock, SPEED case seconds, of the time asked for)."""
    sys.path.insert(0, str(ROOT))
    from mcps.core import keys
    from mcps.core.messages import MessageError, PatientState, decode
    from mcps.core.net import ZenohOptions, open_session

    latest = [0.0]

    def on_state(sample: Any) -> None:
        try:
            latest[0] = max(latest[0], decode(sample.payload.to_bytes(), PatientState).t_s)  # type: ignore[attr-defined]
        except MessageError:
            pass
    session = open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        session.declare_subscriber(keys.patient_state("or1", "patient1"), on_state)
        for case_s, args in sorted(plan):
            deadline = time.monotonic() + 120.0 + case_s / SPEED * 3
            while latest[0] < case_s - SPEED * 0.5:  # `mcps cmd` takes about half a second to arrive
                if p.poll() is not None or time.monotonic() > deadline:
                    raise ScreenshotError(f"the case did not reach {case_s:g} s", log_path.read_text())
                time.sleep(0.05)
            _cmd(port, *args)
    finally:
        session.close()


def report_screenshot(mcap: Path, work: Path, png: Path) -> None:
    """`mcps report` of the case, screenshot whole by headless chromium (Debian: chromium)."""
    if shutil.which("chromium") is None:
        raise ScreenshotError("chromium is not installed (Debian: apt-get install chromium)")
    html = work / (png.stem + ".html")
    r = subprocess.run([*MCPS, "report", str(mcap), "--out", str(html)], capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        raise ScreenshotError(f"mcps report {mcap} failed", r.stdout + r.stderr)
    png.unlink(missing_ok=True)
    r = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                        f"--user-data-dir={work / 'chromium'}", f"--screenshot={png}", "--window-size=1400,2700",
                        html.as_uri()], capture_output=True, text=True, timeout=120)
    if not png.exists():
        raise ScreenshotError(f"chromium made no screenshot of {html}", r.stdout + r.stderr)


def convert(mcap: Path, rrd: Path) -> None:
    r = subprocess.run([*MCPS, "view", str(mcap), "--save", str(rrd)], capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        raise ScreenshotError(f"mcps view {mcap} --save {rrd} failed", r.stdout + r.stderr)


class VirtualDisplay:
    """An Xvfb server of this process's own on a free display number; stopped on exit."""

    def __init__(self) -> None:
        if shutil.which("Xvfb") is None:
            raise ScreenshotError("Xvfb is not installed (Debian: apt-get install xvfb mesa-vulkan-drivers libvulkan1)")
        self.number = next(n for n in range(90, 200) if not Path(f"/tmp/.X11-unix/X{n}").exists()
                           and not Path(f"/tmp/.X{n}-lock").exists())
        self.proc = subprocess.Popen(["Xvfb", f":{self.number}", "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 20.0
        while not Path(f"/tmp/.X11-unix/X{self.number}").exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise ScreenshotError(f"Xvfb :{self.number} did not start")
            time.sleep(0.1)

    def env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if k != "WAYLAND_DISPLAY"}
        env.update(DISPLAY=f":{self.number}", VK_ICD_FILENAMES=VULKAN_ICD)
        return env

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)

    def __enter__(self) -> VirtualDisplay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def screenshot(display: VirtualDisplay, rrd: Path, png: Path) -> None:
    png.unlink(missing_ok=True)
    r = subprocess.run([*RERUN, str(rrd), "--renderer", "vulkan", "--window-size", WINDOW, "--screenshot-to", str(png)],
                       capture_output=True, text=True, timeout=300, env=display.env())
    if r.returncode != 0 or not png.exists():
        raise ScreenshotError(f"the viewer made no screenshot of {rrd}", r.stdout + r.stderr)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("out", type=Path, help="folder for the PNGs (made if missing)")
    ap.add_argument("--minutes", type=float, default=25.0, help="length of each case in minutes (default 25)")
    ap.add_argument("--work", type=Path, default=None,
                    help="folder for the recordings and .rrd files (default: a temporary one, removed at the end)")
    ap.add_argument("--only", choices=[c.name for c in CASES], action="append",
                    help="make only this case (repeatable; default: all five)")
    ap.add_argument("--report", action="store_true", help="screenshot each case's mcps report page too (chromium)")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    tmp = None if a.work is not None else tempfile.TemporaryDirectory(prefix="mcps-screens-")
    work = a.work if a.work is not None else Path(tmp.name)  # type: ignore[union-attr]
    work.mkdir(parents=True, exist_ok=True)
    try:
        cases = [c for c in CASES if not a.only or c.name in a.only]
        rrds = []
        for case in cases:
            print(f"{case.name}: recording {a.minutes:g} min ...", file=sys.stderr, flush=True)
            mcap = record(case, a.minutes, work)
            rrd = work / f"{case.name}.rrd"
            convert(mcap, rrd)
            rrds.append((case, rrd))
            if a.report:
                report_screenshot(mcap, work, a.out / f"{case.name}-report.png")
                print(a.out / f"{case.name}-report.png")
        with VirtualDisplay() as display:
            for case, rrd in rrds:
                png = a.out / f"{case.name}.png"
                print(f"{case.name}: screenshot ...", file=sys.stderr, flush=True)
                screenshot(display, rrd, png)
                print(png)
    except ScreenshotError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
