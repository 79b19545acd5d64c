"""`mcps sdc-bridge`: IEEE 11073 SDC providers (tests/sdc, written with sdc11073 alone) as devices of a room.

Providers and bridge run in a network namespace made by the test (WS-Discovery's multicast stays in it);
the bridge's Zenoh sessions reach the test's session over a veth pair (multicast scouting off)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import Inbox, free_port, stop_groups, wait_for

from mcps.core import keys
from mcps.core.messages import Alarm, BisMeasurement, DeviceInfo, PumpAnswer, PumpCommand, PumpStatus
from mcps.core.net import Node, ZenohOptions, open_session, replies

sdc11073 = pytest.importorskip("sdc11073")
from sdc.netns import NETNS_OK, NETNS_WHY, Ns  # noqa: E402

pytestmark = [pytest.mark.sdc, pytest.mark.skipif(not NETNS_OK, reason=NETNS_WHY)]

HERE = Path(__file__).parent
ROOM = "sdc1"


class Provider:
    """A test SDC provider process, driven by lines on its stdin."""

    def __init__(self, ns: Ns, tmp: Path, kind: str, epr: str, *args: str) -> None:
        self.log = tmp / f"{kind}-{epr}.log"
        self.proc = ns.popen([sys.executable, str(HERE / "sdc" / "providers.py"), kind, "--epr", epr, *args],
                             self.log, stdin=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        wait_for(lambda: self._alive() and f"ready {epr}" in self.text(), what=f"{kind} provider {epr} ready",
                 timeout_s=60)

    def _alive(self) -> bool:
        assert self.proc.poll() is None, f"provider exited: {self.text()[-2000:]}"
        return True

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def send(self, line: str) -> None:
        n = self.text().count("done ")
        assert self.proc.stdin is not None
        self.proc.stdin.write(line.encode() + b"\n")
        self.proc.stdin.flush()
        if not line.startswith("bye"):
            wait_for(lambda: self._alive() and self.text().count("done ") > n, what=f"provider to take {line!r}")

    def kill9(self) -> None:
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)


@pytest.fixture
def room(tmp_path):
    """(namespace, test's Zenoh session, its endpoint, start(kind, epr) -> Provider, bridge start)."""
    ns = Ns(str(os.getpid() % 100000), 1 + os.getpid() % 250)
    port = free_port()
    endpoint = f"tcp/{ns.outer_ip}:{port}"
    session = open_session(ZenohOptions(mode="router", listen=(endpoint,)))  # the others are its clients
    procs: list[subprocess.Popen] = []

    def provider(kind: str, epr: str, *args: str) -> Provider:
        p = Provider(ns, tmp_path, kind, epr, *args)
        procs.append(p.proc)
        return p

    def bridge(*args: str) -> subprocess.Popen:
        p = ns.popen([sys.executable, "-m", "mcps.app.sdc", "--room", ROOM, "--mode", "client", "--connect", endpoint, "--renew-s", "1",
                      "--probe-s", "2", "-v", *args], tmp_path / "bridge.log", stdin=subprocess.DEVNULL,
                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        procs.append(p)
        return p

    yield ns, session, endpoint, provider, bridge
    stop_groups(procs)
    session.close()
    ns.close()


def tokens(session, key: str) -> set[str]:
    return {str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=1.0) if r.ok is not None}


def info(session, kind: str, dev: str) -> DeviceInfo:
    return next(iter(replies(session, keys.info(ROOM, kind, dev), DeviceInfo, 2.0)))


def test_sdc_monitor_on_zenoh_validity_and_departure(room, tmp_path):
    ns, session, endpoint, provider, bridge = room
    bis = Inbox(session, keys.bis(ROOM, "*"), BisMeasurement)
    early = provider("bis", "bis0001")  # there before the bridge: found by its probe
    bridge("--name", "bis0001=sdcbis1")
    wait_for(lambda: keys.alive(ROOM, "monitor", "sdcbis1") in tokens(session, keys.alive(ROOM, "*", "*")),
             what="the SDC monitor's token", timeout_s=30)
    di = info(session, "monitor", "sdcbis1")
    assert di.kind == "monitor" and di.dt_s == 1.0  # the metric's DeterminationPeriod PT1S
    assert di.detail["model"] == "SDC BIS monitor" and di.detail["manufacturer"] == "mcps tests"
    assert di.detail["serial_number"] == "bis0001" and di.detail["sdc_epr"] == "bis0001"
    assert (di.detail["bis_min"], di.detail["bis_max"]) == ("0.0", "100.0")  # the metric's technical range

    early.send("bis 47.5 Vld")
    m = bis.wait(lambda m: m.bis == 47.5, what="BIS 47.5 from the SDC metric report")
    assert m.valid and m.source == "sdcbis1" and m.signal_quality_pct == 100.0
    n = len(bis)
    early.send("bis 20 Inv")
    m = bis.wait(lambda m: m.bis == 20.0, since=n, what="an invalid BIS")
    assert not m.valid and m.signal_quality_pct == 0.0
    n = len(bis)
    early.send("bis 30 Qst")  # questionable is not a valid measurement
    assert not bis.wait(lambda m: m.bis == 30.0, since=n, what="a questionable BIS").valid
    early.send("bis 52 Vld")
    assert bis.wait(lambda m: m.bis == 52.0, since=n).valid

    # a second provider announced while the bridge runs: found by its Hello, named from its EPR
    late = provider("bis", "bis0002")
    wait_for(lambda: keys.alive(ROOM, "monitor", "sdcmon-bis0002") in tokens(session, keys.alive(ROOM, "*", "*")),
             what="the second monitor's token", timeout_s=30)

    # Bye: gone at once; kill -9: gone within the renewal period (a refused renewal), both measured
    early.send("bye")
    t0 = time.monotonic()
    wait_for(lambda: keys.alive(ROOM, "monitor", "sdcbis1") not in tokens(session, keys.alive(ROOM, "*", "*")),
             what="the monitor's token to go after its Bye", timeout_s=15)
    bye_s = time.monotonic() - t0
    late.kill9()
    t0 = time.monotonic()
    wait_for(lambda: keys.alive(ROOM, "monitor", "sdcmon-bis0002") not in tokens(session, keys.alive(ROOM, "*", "*")),
             what="the killed monitor's token to go", timeout_s=15)
    kill_s = time.monotonic() - t0
    # a provider that hangs (SIGSTOP): gone when a renewal times out (renewal 1 s + socket timeout 2 s)
    hung = provider("bis", "bis0003")
    wait_for(lambda: keys.alive(ROOM, "monitor", "sdcmon-bis0003") in tokens(session, keys.alive(ROOM, "*", "*")),
             what="the third monitor's token", timeout_s=30)
    os.killpg(hung.proc.pid, signal.SIGSTOP)
    t0 = time.monotonic()
    try:
        wait_for(lambda: keys.alive(ROOM, "monitor", "sdcmon-bis0003") not in tokens(session, keys.alive(ROOM, "*", "*")),
                 what="the hung monitor's token to go", timeout_s=30)
    finally:
        os.killpg(hung.proc.pid, signal.SIGKILL)
    hung_s = time.monotonic() - t0
    print(f"SDC monitor gone from Zenoh: {bye_s:.2f} s after Bye, {kill_s:.2f} s after kill -9, {hung_s:.2f} s after "
          f"SIGSTOP (renewal 1 s, socket timeout 2 s)")
    log = (tmp_path / "bridge.log").read_text()
    assert "gone: Bye" in log or "gone: subscription lost" in log
    assert "gone: subscription lost" in log


def test_sdc_pump_commands_pass_the_gate_and_answer_with_invocation_state(room, tmp_path):
    ns, session, endpoint, provider, bridge = room
    pump = provider("pump", "pump0001", "--period-s", "0.5")
    bridge("--name", "pump0001=sdcpump1", "--watchdog-s", "1", "--hold-s", "1")
    wait_for(lambda: keys.alive(ROOM, "pump", "sdcpump1") in tokens(session, keys.alive(ROOM, "*", "*")),
             what="the SDC pump's token", timeout_s=30)
    di = info(session, "pump", "sdcpump1")
    assert di.kind == "pump" and di.drug == "propofol" and di.max_rate_ml_per_h == 1200.0  # drug library and setting range
    answers = Inbox(session, keys.pump_answer(ROOM, "sdcpump1"), PumpAnswer)
    status = Inbox(session, keys.pump_status(ROOM, "sdcpump1"), PumpStatus)
    status.wait(lambda s: s.state == "idle", what="an idle status from the delivery metrics")

    with Node("controller", "controller1", ROOM, ZenohOptions(mode="client", connect=(endpoint,))) as ctl:
        ctl.announce()
        wait_for(lambda: tokens(ctl.session, keys.alive(ROOM, "pump", "sdcpump1")), what="the pump seen by the controller")
        cmd_key = keys.pump_command(ROOM, "sdcpump1")

        def command(seq_hint: str, timeout_s: float = 20.0, **fields) -> PumpAnswer:
            msg = ctl.publish(cmd_key, PumpCommand, controller_id="controller1", t_s=0.0, step=0, **fields)
            return answers.wait(lambda a: a.command_seq == msg.seq, what=f"the answer to {seq_hint}",
                                timeout_s=timeout_s)

        def first() -> PumpAnswer | None:  # until the routes are up both ways (a put with no route is dropped)
            try:
                a = command("a first rate", timeout_s=1.0, action="rate", rate_ml_per_h=0.0)
            except AssertionError:
                return None
            # the bridge answers before it has seen the controller's token: refused, rightly; ask again
            return None if not a.accepted and "no liveliness token" in a.reason else a
        a0 = wait_for(first, what="an answer to a first command", timeout_s=20)
        assert a0 is not None and a0.accepted, a0
        a = command("rate 120", action="rate", rate_ml_per_h=120.0)
        assert a.accepted and a.applied_rate_ml_per_h == 120.0, a
        s = status.wait(lambda s: s.rate_ml_per_h == 120.0, what="the delivered rate from the MDIB")
        assert s.state == "infusing" and s.lease_holder == "controller1"
        assert s.delivered_mg_per_s == pytest.approx(120.0 * 10.0 / 3600.0)
        wait_for(lambda: status.items[-1].infused_ml > 0.0, what="the volume delivered to grow")

        # the gate refuses above the drug library / device maximum: never sent to the provider
        a = command("rate 1300", action="rate", rate_ml_per_h=1300.0)
        assert not a.accepted and "rate" in a.reason and "SDC provider" not in a.reason, a
        # the provider refuses: Fail with its text comes back as the reason
        pump.send("refuse occlusion detected by the test pump")
        a = command("rate 80 (refused by the provider)", action="rate", rate_ml_per_h=80.0)
        assert not a.accepted and "SDC provider: Fail" in a.reason and "occlusion detected by the test pump" in a.reason
        # a bolus: this pump has no bolus operation
        a = command("a bolus", action="bolus", bolus_ml=1.0)
        assert not a.accepted and "no bolus" in a.reason
        a = command("stop", action="stop")
        assert a.accepted and a.applied_rate_ml_per_h == 0.0
        status.wait(lambda s: s.rate_ml_per_h == 0.0 and s.state == "idle", since=len(status) - 1,
                    what="the pump stopped")
        assert command("rate 60", action="rate", rate_ml_per_h=60.0).accepted
        status.wait(lambda s: s.rate_ml_per_h == 60.0, since=len(status) - 1, what="the pump at 60 mL/h")
        alarms = Inbox(session, keys.alarm(ROOM, "pump", "sdcpump1"), Alarm)
    # the controller is gone: the project pump's watchdog, on the SDC pump: hold the rate, then the fallback (0)
    n = len(status)
    held = status.wait(lambda s: s.state == "safe-hold", since=n, what="safe-hold after the controller left")
    assert held.rate_ml_per_h == 60.0
    status.wait(lambda s: s.state == "fallback" and s.rate_ml_per_h == 0.0, since=n,
                what="the fallback rate set on the SDC pump")
    a = alarms.wait(lambda a: a.condition == "controller-silent" and a.active, what="the controller-silent alarm")
    assert a.priority == "high"
    log = (tmp_path / "bridge.log").read_text()
    assert "refused command" in log and "watchdog: fallback rate 0.0 mL/h" in log

