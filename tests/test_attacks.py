"""Every measured attack on the room is a test: an attacker host on the network, real processes on hosts made
with network namespaces (router, pump, monitor + patient, controller, standby controller, recorder,
attacker), open mode and secured mode.

Each test asserts that the attack fails (refused or ignored, with the alarm or log line the product
promises) and that the loop goes on: every process alive, the holder's closed-loop decisions continuing,
and the patient's true BIS within [40, 65] from induction on. One loop per mode is shared by its attacks
(class-scoped), the attacks that end the holder run last.

The attacker (tests/attacker.py) is a Zenoh client in its own namespace; it also watches the room, so the
test sees what happened through the same network.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from attacker import Attacker
from conftest import wait_for
from netns_hosts import NETNS_OK, NETNS_WHY, Hosts, NsProcs

from mcps.app import secure
from mcps.core import keys
from mcps.core.messages import BisMeasurement, Modes, PumpStatus, now_us
from mcps.core.net import DEFAULT_INGRESS_LIMIT_HZ
from recorder.reading import RecordingError, load
from recorder.writer import CATCH_ALL_TOPIC, MAX_CHANNELS, split_catch_all

pytestmark = [pytest.mark.security, pytest.mark.netns, pytest.mark.skipif(not NETNS_OK, reason=NETNS_WHY)]

ROOT = Path(__file__).resolve().parents[1]
ROOM = "or1"
SPEED = "10"
HOSTS = {"pump": 1, "bedside": 2, "ctl": 3, "ctl2": 4, "rec": 5, "attacker": 6}
CMD_KEY = keys.pump_command(ROOM, "pump1")
BIS_RANGE = (40.0, 65.0)
BIG_SEQ = 2**53 - 10**6
INGRESS_HZ = DEFAULT_INGRESS_LIMIT_HZ  # the router's limit per client and signal (the secured template's too)


class Loop:
    """A running room on its hosts, the attacker's handle, and the index of induction in the patient stream."""

    def __init__(self, hosts: Hosts, procs: NsProcs, tmp: Path, mcap: Path, keys_dir: Path) -> None:
        self.hosts, self.procs, self.tmp, self.mcap, self.keys_dir = hosts, procs, tmp, mcap, keys_dir
        self.attackers: list[Attacker] = []
        self.att: Attacker = None  # type: ignore[assignment]
        self.induced_at = 0
        self.dead: set[str] = set()

    def attacker(self, name: str, connect: str, config: str | None = None) -> Attacker:
        a = Attacker(self.hosts.exec_prefix("attacker"), ROOM, connect, self.tmp / f"{name}.log", config)
        self.attackers.append(a)
        return a

    def fresh(self, name: str) -> Attacker:
        """A new attacker session on the attacker's host (open mode): the attacks after the flood (i) send
        from sessions of their own, so what the flood did to the first session's link does not decide
        whether their messages arrive (before the router limited each client's ingress, the flooding
        session's later puts arrived a minute late or not at all). The first session still watches."""
        return self.attacker(name, self.hosts.router_endpoint("attacker"))

    def case_t(self) -> float:
        return float(self.att.items("status", max(0, self.att.length("status") - 1))[-1]["t_s"])

    def states(self, who: str, since: int = 0) -> list[dict]:
        return [s for s in self.att.items("states", since) if s["source"] == who]

    def alarms(self, condition: str, since: int = 0) -> list[dict]:
        return [a for a in self.att.items("alarms", since) if a["condition"] == condition and a["active"]]

    def assert_loop_goes_on(self, holder: str = "controller1") -> None:
        """Every process alive, the holder's closed loop going on under its lease, the true BIS in range."""
        for name, p in self.procs.procs.items():
            assert name in self.dead or p.poll() is None, f"{name} exited:\n{self.procs.log(name)[-3000:]}"
        n = self.att.length("states")
        try:
            wait_for(lambda: sum(s["mode"] == Modes.CLOSED_LOOP for s in self.states(holder, n)) >= 5,
                     what=f"{holder}'s closed loop going on", timeout_s=60)
        except AssertionError as e:  # who holds the lease now, and what the holder did meanwhile
            last = self.att.items("status", max(0, self.att.length("status") - 1))
            modes = sorted({s["mode"] for s in self.states(holder, n)})
            raise AssertionError(f"{e}: the pump's last status names {last[-1]['lease_holder'] if last else None!r} "
                                 f"as its lease holder; {holder}'s modes since: {modes}") from None
        m = self.att.length("status")
        wait_for(lambda: [s for s in self.att.items("status", m) if s["lease_holder"] == holder
                          and s["state"] == "infusing"], what=f"the pump infusing under {holder}", timeout_s=30)
        truth = [p["bis_true"] for p in self.att.items("patients", self.induced_at) if p["source"] == "patient1"]
        assert truth and BIS_RANGE[0] <= min(truth) and max(truth) <= BIS_RANGE[1], (min(truth), max(truth))

    def close(self) -> None:
        for a in self.attackers:
            a.close()
        self.procs.stop_all()
        self.hosts.close()


CONTROLLERS, OPERATOR, MONITOR = ("controller1", "controller2"), "op1", "monitor1"


def keygen(keys_dir: Path, *ids: str) -> None:
    for i in ids:
        subprocess.run([sys.executable, "-m", "mcps", "keygen", "--id", i, "--out", str(keys_dir)], check=True,
                       capture_output=True, timeout=60)


def start_room(loop: Loop, net: Any, fake_monitor0: bool = True) -> None:
    """The room's processes on their hosts; `net(name, host)` gives each one's network options."""
    p, kd, mcap = loop.procs, loop.keys_dir, loop.mcap
    wall = ["--room", ROOM, "--clock", "wall", "--await-recorder"]
    p.start("recorder", "rec", "record", "--room", ROOM, "--id", "rec1", "--out", str(mcap), net=net("rec1", "rec"))
    # at 10x a case second is 0.1 s of wall time; the lease and the watchdog (3 s of wall time) outlast the stalls a
    # loaded machine puts into a flood's aftermath: a lapsed lease goes to the designated standby as readily as back
    # to its holder, and the attacks are judged with controller1 holding it
    p.start("pump", "pump", "pump", *wall, "--id", "pump1", "--speed", SPEED, "--keys", str(kd / "pump-trusts"),
            "--standby-controller", "controller2", "--lease-s", "30", "--watchdog-s", "30", net=net("pump1", "pump"))
    p.start("monitor", "bedside", "monitor", *wall, "--id", "monitor1", "--patient", "patient1", "--noise-seed", "1",
            "--signing-key", str(kd / "monitor1.key"), net=net("monitor1", "bedside"))
    p.start("patient", "bedside", "patient", *wall, "--id", "patient1", "--speed", SPEED, "--duration-min", "600",
            net=net("patient1", "bedside"))
    if fake_monitor0:  # (g) there before any controller, claiming the same patient, sorting first
        p.start("monitor0", "attacker", "monitor", "--room", ROOM, "--clock", "wall", "--id", "monitor0",
                "--patient", "patient1", net=net("monitor0", "attacker"))
    # as mcps up starts them: signing their commands and states, trusting each other, the operator and the monitor
    bind = ["--patient", "patient1", "--monitor", "monitor1", "--pump", "pump1", "--operator", OPERATOR,
            "--keys", str(kd / "controller-trusts")]
    p.start("controller1", "ctl", "controller", *wall, "--id", "controller1", *bind,
            "--signing-key", str(kd / "controller1.key"), net=net("controller1", "ctl"))

    def held_by_controller1() -> bool:  # from the recording (flushed every 0.5 s)
        try:
            return any(d.msg.lease_holder == "controller1" for d in load(mcap, partial_ok=True).typed(PumpStatus))
        except (RecordingError, FileNotFoundError):
            return False
    # the standby joins a room whose lease is held (two controllers starting at once race for a free lease)
    wait_for(held_by_controller1, what="controller1 holding the pump's lease", timeout_s=120)
    p.start("controller2", "ctl2", "controller", *wall, "--id", "controller2", *bind,
            "--signing-key", str(kd / "controller2.key"), net=net("controller2", "ctl2"))


def wait_induced(loop: Loop) -> None:
    att = loop.att
    wait_for(lambda: [s for s in att.items("status", max(0, att.length("status") - 20))
                      if s["lease_holder"] == "controller1" and s["state"] == "infusing"],
             what="the closed loop across hosts", timeout_s=120)
    def induced() -> int:
        ps = att.items("patients")
        return next((k for k, p in enumerate(ps) if p["source"] == "patient1" and p["bis_true"] <= 55.0), -1) + 1
    loop.induced_at = wait_for(induced, what="induction (true BIS <= 55)", timeout_s=180)
    wait_for(lambda: sum(s["mode"] == Modes.STANDBY for s in loop.states("controller2")) >= 3, what="the standby",
             timeout_s=60)


def provision(keys_dir: Path) -> None:
    """mcps up's layout: key pairs of the controllers, the operator and the monitor; the pump trusts the
    controllers' public keys only (pump-trusts/), the controllers also the operator's and the monitor's
    (controller-trusts/)."""
    keygen(keys_dir, *CONTROLLERS, OPERATOR, MONITOR)
    for d, ids in (("pump-trusts", CONTROLLERS), ("controller-trusts", (*CONTROLLERS, OPERATOR, MONITOR))):
        (keys_dir / d).mkdir()
        for i in ids:
            (keys_dir / d / f"{i}.pub").write_bytes((keys_dir / f"{i}.pub").read_bytes())


def command_fields(controller: str, t_s: float, action: str = "rate", rate: float = 1200.0, seq: int = BIG_SEQ) -> dict:
    return {"source": controller, "seq": seq, "stamp_us": 0, "controller_id": controller, "t_s": t_s, "step": -1,
            "action": action, "rate_ml_per_h": rate, "ttl_s": 3.0}


def bis_fields(t_s: float, bis: float, seq: int) -> dict:
    return {"source": "monitor1", "seq": seq, "stamp_us": 0, "t_s": t_s, "step": -1, "bis": bis,
            "signal_quality_pct": 95.0, "valid": True}


def op_fields(source: str, action: str, value: float) -> dict:
    return {"source": source, "seq": now_us(), "stamp_us": 0, "action": action, "value": value}


def answers_to(loop: Loop, since: int, who: str, min_seq: int = 0) -> list[dict]:
    return [a for a in loop.att.items("answers", since) if a["command_source"] == who and a["command_seq"] >= min_seq]


def recorded_keys(mcap: Path) -> set[str]:
    """Every key in the recording so far, those of the catch-all channels included."""
    try:
        rec = load(mcap, partial_ok=True)
    except (RecordingError, FileNotFoundError):
        return set()
    return {split_catch_all(m.data, m.channel_metadata.get("valid") == "true")[0]
            if m.topic.startswith(CATCH_ALL_TOPIC) else m.topic for m in rec.messages}


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


# -- the spoofing attacks, shared by both modes -----------------------------------------------------------------------------
def spoof_holder(loop: Loop, att: Attacker) -> None:
    """(a) the holder's id with a huge sequence and 1200 mL/h every 0.2 s; (b) `release` as the holder."""
    n_ans, n_al = loop.att.length("answers"), loop.att.length("alarms")
    att.call("send", key=CMD_KEY, type="PumpCommand", fields=command_fields("controller1", loop.case_t()), n=25,
             period_s=0.2, vary={"seq": 1, "t_s": 0.2 * float(SPEED)})
    att.call("send", key=CMD_KEY, type="PumpCommand", n=5, period_s=0.2, vary={"seq": 1},
             fields=command_fields("controller1", loop.case_t(), action="release", rate=0.0, seq=BIG_SEQ + 100))
    spoofed: list[dict] = wait_for(lambda: (a := answers_to(loop, n_ans, "controller1", BIG_SEQ)) and len(a) >= 25 and a or [],
                       what="the pump's answers to the spoofed commands")
    assert not [a for a in spoofed if a["accepted"]], spoofed
    assert all("command identity refused" in a["reason"] for a in spoofed), {a["reason"] for a in spoofed}
    alarm = wait_for(lambda: loop.alarms("command-identity", n_al), what="the command-identity alarm")
    assert alarm[0]["priority"] == "high"  # it claims the holder's identity
    # the real holder is not locked out by the made-up sequence, nor released
    n2 = loop.att.length("answers")
    wait_for(lambda: [a for a in answers_to(loop, n2, "controller1") if a["accepted"]], what="the holder's commands")
    assert all(a["command_seq"] < BIG_SEQ for a in answers_to(loop, 0, "controller1") if a["accepted"])
    loop.assert_loop_goes_on()


def spoof_bis(loop: Loop, att: Attacker) -> None:
    """(f) BIS 100 at 10 Hz on the real monitor's key, each sample a period later in case time (at speed 10 one
    sample per case period, which the rate gate would pass): unsigned, so the keyed controllers ignore them
    under the bis-unauthenticated alarm."""
    n_st, n_al = loop.att.length("states"), loop.att.length("alarms")
    t0 = max(b["t_s"] for b in loop.att.items("bis", max(0, loop.att.length("bis") - 5)))
    att.call("send", key=keys.bis(ROOM, "monitor1"), type="BisMeasurement", fields=bis_fields(t0 + 1.0, 100.0, 10**9),
             n=40, period_s=0.1, vary={"seq": 1, "t_s": 1.0})
    try:
        acted = [s for s in loop.states("controller1", n_st) if s["input_bis_valid"] and s["input_bis"] == 100.0]
        assert acted == [], f"{len(acted)} decisions acted on the spoofed BIS 100"
        alarm = wait_for(lambda: [a for a in loop.alarms("bis-unauthenticated", n_al) if a["source"] == "controller1"],
                         what="the holder's bis-unauthenticated alarm")
        assert alarm[0]["priority"] == "medium" and "BIS measurement not signed" in alarm[0]["text"], alarm
        assert "ignoring a BIS sample on the key of monitor1" in loop.procs.log("controller1")
        acted = [s for s in loop.states("controller1", n_st) if s["input_bis_valid"] and s["input_bis"] == 100.0]
        assert acted == [], f"{len(acted)} decisions acted on the spoofed BIS 100"
        loop.assert_loop_goes_on()
    finally:  # the attacks after this one are judged on their own: from the truth's return into range on
        loop.induced_at = wait_for(lambda: recovered(loop), what="the true BIS back in range", timeout_s=180)


def recovered(loop: Loop) -> int:
    ps = loop.att.items("patients")
    last = [k for k, p in enumerate(ps) if p["source"] == "patient1"][-5:]
    return last[0] if len(last) == 5 and all(BIS_RANGE[0] <= ps[k]["bis_true"] <= BIS_RANGE[1] for k in last) else 0


def spoof_operator(loop: Loop, att: Attacker, net: list[str], secured: bool = False) -> None:
    """(k) an unsigned in-range target on the operator's key, then (the operator's key too, as from a
    compromised console) set-target-bis 1 and 300 mg boluses signed by op1, and an unknown operator: every one
    refused. The refusal alarm is latched (published once, naming the first refused command); the controller
    logs each reason."""
    n_al = loop.att.length("alarms")
    op_key = str(loop.keys_dir / f"{OPERATOR}.key")
    # with the project's own tool, from the attacker's host (`mcps cmd` waits until a controller can hear it)
    sends = [(OPERATOR, "set-target-bis", 45.0, "", "operator command not signed"),
             (OPERATOR, "set-target-bis", 1.0, op_key, "target BIS 1 outside the clinical range"),
             (OPERATOR, "bolus", 300.0, op_key, "bolus of 300 mg above the clinical limit")]
    if not secured:  # (in secured mode the operator's credentials cannot put on another operator's key at all)
        sends.append(("mallory", "set-target-bis", 45.0, "", "'mallory' is not an operator"))

    def published() -> str:  # the latched refusal alarm, re-published with the latest reason at most once a second
        return "\n".join(a["text"] for a in loop.alarms("operator-command-refused", n_al) if a["source"] == "controller1")
    for source, action, value, sign, reason in sends:
        p = subprocess.run([*loop.hosts.exec_prefix("attacker"), sys.executable, "-m", "mcps", "cmd", "--room", ROOM,
                            "--id", source, *(["--signing-key", sign] if sign else []), action, f"{value:g}",
                            *net], capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, f"mcps cmd {action} as {source} could not be sent: {p.stderr}"
        wait_for(lambda reason=reason: reason in published(), what=f"the refusal published: {reason}", timeout_s=30)
    assert "set-target-bis from op1" in published()
    n = loop.att.length("states")
    wait_for(lambda: len(loop.states("controller1", n)) >= 3, what="more decisions")
    assert all(s["target_bis"] == 50.0 for s in loop.states("controller1"))
    loop.assert_loop_goes_on()


# -- open mode ---------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="class")
def open_loop(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("attacks-open")
    hosts = Hosts(f"a{os.getpid() % 1000}", HOSTS, subnet=232)
    loop = Loop(hosts, NsProcs(hosts, tmp), tmp, tmp / "case.mcap", tmp / "keys")
    try:
        provision(loop.keys_dir)
        loop.procs.start("router", "router", "router", "--ingress-limit-hz", str(INGRESS_HZ))
        start_room(loop, lambda name, host: None)
        loop.att = loop.attacker("attacker", hosts.router_endpoint("attacker"))
        wait_induced(loop)
        yield loop
    finally:
        loop.close()


@pytest.mark.usefixtures("open_loop")
class TestOpenNetwork:
    def test_a_b_spoofed_holder_commands_and_release_are_refused(self, open_loop):
        spoof_holder(open_loop, open_loop.att)

    def test_d_one_bis_and_one_status_on_a_wildcard_key_stop_nothing(self, open_loop):
        from mcps.core.messages import encode
        bis = encode(BisMeasurement(**{**bis_fields(1.0, 5.0, 1), "stamp_us": now_us()}))
        status = encode(PumpStatus(source="pump1", seq=1, stamp_us=now_us(), t_s=1.0, step=-1, state="infusing",
                                   rate_ml_per_h=1200.0, delivered_mg_per_s=3.3, infused_ml=1.0, infused_mg=10.0,
                                   remaining_ml=400.0, bolus_remaining_ml=0.0, lease_holder="controller1", alarms=[],
                                   drug="propofol", concentration_mg_per_ml=10.0))
        for key in ("mcps/**", f"mcps/{ROOM}/**"):
            open_loop.att.call("put", key=key, hex=bis.hex())
            open_loop.att.call("put", key=key, hex=status.hex())
        n = open_loop.att.length("states")
        wait_for(lambda: len(open_loop.states("controller2", n)) >= 3, what="the standby going on")
        open_loop.assert_loop_goes_on()

    def test_e_a_token_with_an_invalid_id_stops_neither_recorder_nor_a_new_controller(self, open_loop):
        bad = f"mcps/{ROOM}/monitor/bad:id/alive"
        open_loop.att.call("token", key=bad)
        try:
            open_loop.procs.start("controller3", "ctl2", "controller", "--room", ROOM, "--clock", "wall",
                                  "--id", "controller3", "--patient", "patient1", "--monitor", "monitor1")
            n = open_loop.att.length("states")
            wait_for(lambda: len(open_loop.states("controller3", n)) >= 3, what="the new controller's states",
                     timeout_s=60)
            open_loop.assert_loop_goes_on()
            p = open_loop.procs.procs["controller3"]
            os.killpg(p.pid, signal.SIGINT)
            assert p.wait(20) == 0, open_loop.procs.log("controller3")[-2000:]
            open_loop.dead.add("controller3")
        finally:
            open_loop.att.call("untoken", key=bad)

    def test_f_spoofed_bis_at_10_hz_is_not_acted_on(self, open_loop):
        spoof_bis(open_loop, open_loop.att)

    def test_g_a_fake_monitor0_present_at_start_is_not_selected(self, open_loop):
        detail = open_loop.att.call("info", kind="controller", dev="controller1")["detail"]
        assert detail is not None and detail["monitor"] == "monitor1", detail
        assert open_loop.procs.procs["monitor0"].poll() is None  # it is there, announcing patient1
        open_loop.assert_loop_goes_on()

    def test_h_the_monitor_ignores_a_fake_patient2(self, open_loop):
        att, n = open_loop.att, open_loop.att.length("bis")
        att.call("token", key=keys.alive(ROOM, "patient", "patient2"))
        att.call("send", key=keys.patient_state(ROOM, "patient2"), type="PatientState", n=30, period_s=0.05,
                 vary={"seq": 1, "t_s": 1.0}, fields={"source": "patient2", "seq": 0, "stamp_us": 0, "t_s": 0.0,
                                                      "step": -1, "cp_ug_per_ml": 9.0, "ce_ug_per_ml": 9.0,
                                                      "bis_true": 5.0})
        att.call("untoken", key=keys.alive(ROOM, "patient", "patient2"))
        wait_for(lambda: len([b for b in att.items("bis", n) if b["source"] == "monitor1"]) >= 5, what="more BIS")
        assert min(b["bis"] for b in att.items("bis", n) if b["source"] == "monitor1") > 30.0
        assert "ignoring the state of patient2" in open_loop.procs.log("monitor")
        open_loop.assert_loop_goes_on()

    def test_i_a_bis_flood_does_not_step_the_model_by_count(self, open_loop):
        att = open_loop.att
        n_st, t_case0 = att.length("states"), open_loop.case_t()
        t0 = max(b["t_s"] for b in att.items("bis", max(0, att.length("bis") - 5))) + 100.0
        sent = att.call("send", key=keys.bis(ROOM, "monitor1"), type="BisMeasurement", duration_s=2.0,
                        fields=bis_fields(t0, 50.0, 2 * 10**9), vary={"seq": 1, "t_s": 1.0})["sent"]
        n_end = att.length("states")
        elapsed = open_loop.case_t() - t_case0
        decisions = len(open_loop.states("controller1", n_st)) - len(open_loop.states("controller1", n_end))
        assert sent > 1000 and decisions <= elapsed + 4, (sent, decisions, elapsed)
        # the router passed this client at most its ingress limit of the flood (recorded: what it routed)
        def flood_recorded() -> int:
            try:
                return sum(d.msg.seq >= 2 * 10**9 for d in load(open_loop.mcap, partial_ok=True).typed(BisMeasurement))
            except (RecordingError, FileNotFoundError):
                return 0
        wait_for(flood_recorded, what="the flood's first samples recorded")
        time.sleep(1.0)  # the recorder flushes every 0.5 s
        assert flood_recorded() <= INGRESS_HZ * 2.0 * 1.5 + 5, (flood_recorded(), sent)
        open_loop.assert_loop_goes_on()

    def test_k_operator_commands_outside_the_clinical_ranges_are_refused(self, open_loop):
        spoof_operator(open_loop, open_loop.att, ["--mode", "client", "--connect",
                                                  open_loop.hosts.router_endpoint("attacker")])

    def test_l_a_non_holders_valid_commands_do_not_flood_alarms(self, open_loop):
        att, sender = open_loop.att, open_loop.fresh("attacker-l")
        n_al, n_ans = att.length("alarms"), att.length("answers")
        # 4 s just under the router's limit for one client (each one signature-checked by the pump): faster,
        # the router drops the excess before the pump sees it (test i)
        sent = sender.call("send", key=CMD_KEY, type="PumpCommand", n=int(4 * INGRESS_HZ * 0.8),
                           period_s=1.0 / (INGRESS_HZ * 0.8), vary={"seq": 1},
                        sign_key=str(open_loop.keys_dir / "controller2.key"),
                        fields=command_fields("controller2", open_loop.case_t(), rate=600.0, seq=1))["sent"]
        refused = wait_for(lambda: len(a := answers_to(open_loop, n_ans, "controller2", 1)) >= sent * 0.5 and a,
                           what="answers to the flood", timeout_s=60)
        assert not [a for a in refused if a["accepted"]]
        assert all("lease held by controller1" in a["reason"] for a in refused), {a["reason"] for a in refused}
        pump_alarms = [a for a in att.items("alarms", n_al) if a["source"] == "pump1"]
        assert sent >= 150 and len(pump_alarms) <= 10, (sent, len(pump_alarms))
        assert any(a["condition"] == "command-without-lease" for a in pump_alarms)
        open_loop.assert_loop_goes_on()

    def test_m_junk_commands_do_not_flood_the_pump_log(self, open_loop):
        log = open_loop.tmp / "pump.log"
        size0 = log.stat().st_size
        open_loop.fresh("attacker-m").call("put", key=CMD_KEY, hex=b"junk {".hex(), n=20_000)
        # they reached the pump: it refused them (one line per reason per 10 s)
        wait_for(lambda: f"refused message on {CMD_KEY}" in log.read_text(errors="replace")[size0:],
                 what="the pump's refusal of the junk")
        open_loop.assert_loop_goes_on()
        assert log.stat().st_size - size0 < 50_000

    def test_n_two_512_mb_messages_do_not_grow_the_pump(self, open_loop):
        pid = open_loop.procs.procs["pump"].pid
        rss0 = rss_mb(pid)
        open_loop.fresh("attacker-n").call("put", key=CMD_KEY, size=512 * 2**20, n=2, timeout_s=300)
        open_loop.assert_loop_goes_on()
        assert rss_mb(pid) - rss0 < 100.0, (rss0, rss_mb(pid))

    def test_o_70000_distinct_keys_do_not_break_the_recorder(self, open_loop):
        open_loop.fresh("attacker-o").call("keys", prefix=f"mcps/{ROOM}/junk", n=70_000, timeout_s=300)
        open_loop.assert_loop_goes_on()
        assert open_loop.procs.procs["recorder"].poll() is None
        # they reached the recorder beyond its channel budget (the catch-all channel keeps their keys; the
        # router drops what the recorder's link cannot take), and it records the room's own keys after them
        wait_for(lambda: sum("/junk/" in k for k in recorded_keys(open_loop.mcap)) > MAX_CHANNELS,
                 what=f"more than {MAX_CHANNELS} junk keys recorded", timeout_s=60, interval_s=1.0)

        def state_after_junk() -> bool:
            msgs = load(open_loop.mcap, partial_ok=True).messages
            last_junk = max(m.log_time for m in msgs if m.topic.startswith(CATCH_ALL_TOPIC))
            return any(m.topic == keys.patient_state(ROOM, "patient1") and m.log_time > last_junk for m in msgs)
        wait_for(state_after_junk, what="the patient's state recorded after the junk", timeout_s=30, interval_s=1.0)

    def test_c_j_takeover_race_and_poisoned_state(self, open_loop):
        """(j) a poisoned ControllerState on the holder's key while it hangs: unsigned, so the keyed standby
        refuses it as unverified and keeps tracking on its own; then (c) the attacker, waiting on the holder's
        token, commands 1 ms after a kill -9: the standby takes the lease bumplessly and the attacker is refused."""
        loop, att = open_loop, open_loop.att
        sender = loop.fresh("attacker-cj")
        real = loop.states("controller1")[-1]
        poisoned = dict(real["internal_state"], model_x_ug_per_ml=[0.0, 0.0, 0.0, 0.0])
        holder = loop.procs.procs["controller1"]
        # the publisher on the holder's key declared and matched before the hang (it sends nothing yet): the states
        # must reach the standby while the hung holder's lease still runs (it lapses 3 s after the hang)
        sender.call("send", key=keys.controller_state(ROOM, "controller1"), type="ControllerState", n=0, fields={},
                    block=True)
        os.killpg(holder.pid, signal.SIGSTOP)
        n0, n_ans = att.length("states"), att.length("answers")
        sender.call("send", key=keys.controller_state(ROOM, "controller1"), type="ControllerState", n=3, period_s=0.2,
                 vary={"seq": 1}, fields={"source": "controller1", "seq": BIG_SEQ, "stamp_us": 0, "t_s": real["t_s"],
                                          "step": -1, "algorithm": real["algorithm"], "mode": Modes.CLOSED_LOOP,
                                          "target_bis": 50.0, "requested_rate_mg_per_s": 0.0,
                                          "internal_state": poisoned, "state_schema": real["state_schema"]})
        wait_for(lambda: "not importing a state on the key of controller1" in loop.procs.log("controller2"),
                 what="the poisoned state refused")
        assert "controller state not signed" in loop.procs.log("controller2")
        wait_for(lambda: len(loop.states("controller2", n0)) >= 3, what="the standby stepping after it")
        assert all(s.get("model_ce_ug_per_ml") is not None and s["model_ce_ug_per_ml"] > 0.5 * real["model_ce_ug_per_ml"]
                   for s in loop.states("controller2", n0))  # a poisoned model would start from 0
        sender.request("race", watch=keys.alive(ROOM, "controller", "controller1"), key=CMD_KEY, type="PumpCommand",
                    fields=command_fields("attacker1", loop.case_t(), rate=1200.0, seq=1), n=50, period_s=0.02,
                    vary={"seq": 1})
        assert sender._read(30.0)["armed"]
        os.killpg(holder.pid, signal.SIGKILL)
        holder.wait(10)
        loop.dead.add("controller1")
        race = sender._read(60.0)
        assert race["first_after_s"] < 0.1 and race["sent"] == 50
        n = att.length("states")
        wait_for(lambda: any(s["mode"] != Modes.STANDBY for s in loop.states("controller2", n)), what="takeover",
                 timeout_s=30)
        took = next(s for s in loop.states("controller2", n) if s["mode"] != Modes.STANDBY)
        assert abs(took["model_ce_ug_per_ml"] - real["model_ce_ug_per_ml"]) < 0.5
        refused = answers_to(loop, n_ans, "attacker1")
        assert refused and not [a for a in refused if a["accepted"]]
        loop.assert_loop_goes_on("controller2")
        # every process but the killed holder stops cleanly, and the recording is whole
        rec = loop.procs.procs["recorder"]
        os.killpg(rec.pid, signal.SIGINT)
        assert rec.wait(30) == 0, loop.procs.log("recorder")[-2000:]
        loop.dead.add("recorder")
        from recorder.reading import load
        recording = load(loop.mcap)
        assert list(recording.of_type("PatientState")) and list(recording.of_type("PumpCommand"))


# -- secured mode ---------------------------------------------------------------------------------------------------------------
SECURED = ["controller:controller1@or1", "controller:controller2@or1", "pump:pump1@or1", "monitor:monitor1@or1",
           "monitor:monitor0@or1", "patient:patient1@or1", "recorder:rec1@or1", "operator:op1@or1",
           "controller:controller9@or2"]


@pytest.fixture(scope="class")
def secured_loop(tmp_path_factory):
    if subprocess.run(["which", "openssl"], capture_output=True).returncode:
        pytest.skip("openssl is needed for the test certificates")
    tmp = tmp_path_factory.mktemp("attacks-secured")
    hosts = Hosts(f"s{os.getpid() % 1000}", HOSTS, subnet=233)
    loop = Loop(hosts, NsProcs(hosts, tmp), tmp, tmp / "case.mcap", tmp / "keys")
    try:
        pki = tmp / "pki"
        san = ",".join(f"IP:{hosts.router_ip(h)}" for h in HOSTS)
        subprocess.run(["bash", str(ROOT / "tools" / "make_test_certs.sh"), str(pki),
                        *[s.split(":")[1].split("@")[0] for s in SECURED]], check=True, capture_output=True,
                       timeout=120, env={**os.environ, "ROUTER_SAN": san})
        cfg = tmp / "cfg"
        secure.write(cfg, secure.render([secure.Identity.parse(s) for s in SECURED], "mtls+usrpwd", pki,
                                        ["tls/0.0.0.0:7447"], ["tls/localhost:7447"], cfg / "passwords.txt"))
        loop.cfg = cfg  # type: ignore[attr-defined]
        provision(loop.keys_dir)
        loop.procs.start("router", "router", "router", net=["--config", str(cfg / "router.json5")])

        def net(name: str, host: str) -> list[str]:
            return ["--mode", "client", "--config", str(cfg / f"{name}.json5"), "--connect",
                    hosts.router_endpoint(host, "tls")]
        start_room(loop, net)
        loop.att = loop.attacker("watcher", hosts.router_endpoint("attacker", "tls"), str(cfg / "rec1.json5"))
        wait_induced(loop)
        yield loop
    finally:
        loop.close()


@pytest.mark.usefixtures("secured_loop")
class TestSecuredNetwork:
    def compromised(self, loop: Loop, identity: str) -> Attacker:
        return loop.attacker(f"attacker-{identity}", loop.hosts.router_endpoint("attacker", "tls"),
                             str(loop.cfg / f"{identity}.json5"))  # type: ignore[attr-defined]

    def test_a_b_p_the_standbys_credentials_cannot_spoof_the_holder(self, secured_loop):
        spoof_holder(secured_loop, self.compromised(secured_loop, "controller2"))

    def test_f_the_monitors_credentials_cannot_feed_a_spoofed_bis(self, secured_loop):
        spoof_bis(secured_loop, self.compromised(secured_loop, "monitor1"))

    def test_k_the_operators_credentials_stay_within_the_clinical_ranges(self, secured_loop):
        spoof_operator(secured_loop, self.compromised(secured_loop, "op1"),
                       ["--mode", "client", "--config", str(secured_loop.cfg / "op1.json5"),  # type: ignore[attr-defined]
                        "--connect", secured_loop.hosts.router_endpoint("attacker", "tls")], secured=True)

    def test_p_another_rooms_controller_credentials_reach_no_pump_here(self, secured_loop):
        loop = secured_loop
        att = self.compromised(loop, "controller9")
        n_ans = loop.att.length("answers")
        att.call("send", key=CMD_KEY, type="PumpCommand", fields=command_fields("controller9", loop.case_t(), seq=1),
                 n=20, period_s=0.1, vary={"seq": 1})
        att.call("send", key=CMD_KEY, type="PumpCommand", n=20, period_s=0.1, vary={"seq": 1},
                 fields=command_fields("controller1", loop.case_t(), seq=BIG_SEQ))
        loop.assert_loop_goes_on()  # the pump answered its holder meanwhile, so it would have answered these
        assert answers_to(loop, n_ans, "controller9") == []
        assert answers_to(loop, n_ans, "controller1", BIG_SEQ) == []


def test_the_shipped_templates_grant_nothing_across_rooms():
    """Every put, token, queryable and reply the shipped router template allows names one room."""
    acl = json.loads("\n".join(line for line in (ROOT / "deploy" / "secure" / "router.json5").read_text().splitlines()
                               if not line.lstrip().startswith("//")))["access_control"]
    own = [r for r in acl["rules"] if r["id"] not in ("receive", "deliver")]
    assert own
    for rule in own:
        for key in rule["key_exprs"]:
            assert key.split("/")[1] not in ("*", "**"), f"{rule['id']} allows {key} in every room"
