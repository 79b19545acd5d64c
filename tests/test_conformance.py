"""The conformance kit (`mcps check device|pump`) against real processes on real Zenoh, and the foreign devices
of tests/foreign/ (Zenoh and the standard library only) that pass it and close the loop with the project's
patient and pump; a deliberately broken monitor fails it with the right reasons. The kit's pure rules have
unit tests of their own."""
from __future__ import annotations

import ast
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import conftest
import pytest
from conftest import Inbox, popen, wait_alive

from mcps.app.check import PRIMARY, Sample, check_info, check_messages, check_stamp
from mcps.core import keys
from mcps.core.messages import (
    BisMeasurement,
    ControllerState,
    DeviceInfo,
    Modes,
    PumpAnswer,
    PumpStatus,
    encode,
    now_us,
    schema_versions,
)
from mcps.core.net import DEFAULT_DT_S
from mcps.core.signing import SigningKey

ROOM = "conf1"
FOREIGN = Path(__file__).parent / "foreign"


class PeerProcs(conftest.Procs):
    """Processes as peers of a peer hub: the foreign devices (Zenoh and the standard library only) are peers,
    as a third party's device would join the embedded default."""

    def net_args(self) -> list[str]:
        return ["--connect", f"tcp/127.0.0.1:{self.hub_port}", "--listen", "tcp/127.0.0.1:0"]


HUB_MODE = "peer"  # conftest's `hub` fixture: this module's hub is a peer (the other modules' a router)
PROCS_CLASS = PeerProcs  # conftest's `procs` fixture builds this module's processes with it


def start_foreign(procs, name: str, script: str, *args: str) -> subprocess.Popen:
    """A foreign device process (a script of tests/foreign/, a peer of the test's hub), stopped with the rest."""
    with open(procs.tmp / f"{name}.log", "ab") as log:
        p = popen([sys.executable, str(FOREIGN / script), *args, *procs.net_args()], stdout=log,
                  stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    procs.procs[name] = p
    return p


def run_kit(procs, *args: str, timeout_s: float = 120.0) -> tuple[int, dict[str, tuple[str, str]], str]:
    """`mcps check ARGS` as a process of the room: its exit code, its table's rows (check -> (result, reason))
    and its whole output."""
    name = f"kit{len(procs.procs)}"  # a log of its own per run
    p = procs.start(name, "check", *args)
    code = p.wait(timeout_s)
    out = procs.log(name)
    rows: dict[str, tuple[str, str]] = {}
    for line in out.splitlines():
        for status in ("PASS", "FAIL", "WARN"):
            check, sep, reason = line.partition(f"  {status}  ")
            if sep and check.strip():
                rows[check.strip()] = (status, reason.strip())
                break
    return code, rows, out


# -- the foreign files ------------------------------------------------------------------------------------------------
def test_foreign_devices_import_nothing_but_zenoh_and_the_standard_library():
    files = sorted(FOREIGN.glob("*.py"))
    assert {f.name for f in files} >= {"foreign_monitor.py", "foreign_controller.py", "broken_monitor.py"}
    allowed = set(sys.stdlib_module_names) | {"zenoh", "__future__"}
    for f in files:
        imported = set()
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.Import):
                imported |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                assert node.level == 0, f"{f.name}: a relative import"
                imported.add(str(node.module).split(".")[0])
            elif isinstance(node, ast.Call) and getattr(node.func, "id", "") in ("__import__", "import_module"):
                raise AssertionError(f"{f.name}: a dynamic import")
        assert "zenoh" in imported and imported <= allowed, f"{f.name} imports {sorted(imported - allowed)}"


# -- the kit's rules, pure --------------------------------------------------------------------------------------------
def bis_sample(seq: int, *, stamp_us: int | None = None, step: int | None = None, t_s: float | None = None,
               source: str = "m1") -> Sample:
    now = now_us()
    msg = BisMeasurement(source=source, seq=seq, stamp_us=now if stamp_us is None else stamp_us,
                         t_s=float(seq) if t_s is None else t_s, step=seq if step is None else step, bis=50.0, signal_quality_pct=90.0,
                         valid=True)
    return Sample(keys.bis(ROOM, "m1"), encode(msg), now)


def rows(samples: list[Sample], clock: str = "wall") -> dict[str, tuple[str, str]]:
    return {r.check: (r.status, r.reason) for r in check_messages(samples, "m1", clock, 2.0)}


def test_a_conforming_sample_passes_every_message_rule():
    got = rows([bis_sample(k) for k in range(3, 8)])
    assert all(s == "pass" for s, _ in got.values()), got
    assert "bis from 3" in got["sequence"][1]
    sim = rows([bis_sample(k, step=k // 2) for k in range(4)], clock="sim")  # a re-sent step repeats it
    assert all(s == "pass" for s, _ in sim.values()), sim


@pytest.mark.parametrize("samples,check,reason", [
    ([bis_sample(0), bis_sample(2)], "sequence", "seq jumped from 0 to 2"),
    ([bis_sample(0), bis_sample(0)], "sequence", "seq 0 repeated"),
    ([bis_sample(1), bis_sample(0)], "sequence", "seq went back from 1 to 0"),
    ([bis_sample(0, stamp_us=now_us() // 10**3)], "stamp", "is not microseconds since the Unix epoch"),
    ([bis_sample(0, stamp_us=now_us() // 10**3)], "stamp", "milliseconds?"),
    ([bis_sample(0, stamp_us=now_us() - 60 * 10**6)], "stamp", "-60."),
    ([bis_sample(0, step=-1)], "t_s and step", "a wall-clock monitor's messages carry the case's step"),
    ([bis_sample(0, step=4), bis_sample(1, step=3)], "t_s and step", "step went back from 4 to 3"),
    ([bis_sample(0, t_s=5.0), bis_sample(1, t_s=4.0)], "t_s and step", "t_s went back from 5 to 4"),
    ([bis_sample(0, source="m2")], "source is the device id", "'m2'"),
    ([Sample(keys.bis(ROOM, "m1"), b'{"schema": "mcps.BisMeasurement/2"}', 0)], "messages decode",
     "missing required field"),
])
def test_each_broken_message_rule_fails_with_its_reason(samples, check, reason):
    status, why = rows(samples)[check]
    assert status == "fail" and reason in why, why


def test_a_pump_numbers_its_statuses_in_both_clocks_and_its_answers_carry_the_commands_step():
    now = now_us()

    def status(seq: int, step: int) -> Sample:
        st = PumpStatus(source="pump1", seq=seq, stamp_us=now, t_s=float(seq), step=step, state="idle",
                        rate_ml_per_h=0.0, delivered_mg_per_s=0.0, infused_ml=0.0, infused_mg=0.0, remaining_ml=50.0,
                        bolus_remaining_ml=0.0, lease_holder="", alarms=[], drug="propofol", concentration_mg_per_ml=10.0)
        return Sample(keys.pump_status(ROOM, "pump1"), encode(st), now)
    answer = PumpAnswer(source="pump1", seq=0, stamp_us=now, command_source="c", command_seq=0, t_s=1.0, step=-1,
                        accepted=True, applied_rate_ml_per_h=1.0)  # a wall-clock decision about no BIS sample
    got = check_messages([status(0, 0), status(1, 1), Sample(keys.pump_answer(ROOM, "pump1"), encode(answer), now)],
                         "pump1", "wall", 2.0)
    assert {r.check: r.status for r in got}["t_s and step"] == "pass"
    got = check_messages([status(0, -1)], "pump1", "wall", 2.0)
    status_, why = {r.check: (r.status, r.reason) for r in got}["t_s and step"]
    assert status_ == "fail" and "a pump's statuses carry the step of the delivery period" in why


def test_sim_clock_steps_count_from_zero_and_never_go_back():
    status, why = rows([bis_sample(0, step=3), bis_sample(1, step=2)], clock="sim")["t_s and step"]
    assert status == "fail" and "step went back from 3 to 2" in why
    status, why = rows([bis_sample(0, step=-1)], clock="sim")["t_s and step"]
    assert status == "fail" and "a sim-clock message carries the case's step" in why


def test_info_rules_name_what_a_controller_would_refuse():
    from controller.discovery import LoopNeeds
    good = DeviceInfo(source="m1", seq=0, stamp_us=now_us(), kind="monitor", room=ROOM, software_version="x",
                      clock="wall", dt_s=1.0, schema_versions={"BisMeasurement": 2}, detail={"patient": "p1"})
    assert all(r.status == "pass" for r in check_info(good, ROOM, "monitor", "m1", LoopNeeds())), \
        check_info(good, ROOM, "monitor", "m1", LoopNeeds())
    for change, check, reason in (
            ({"kind": "pump"}, "info identity", "kind 'pump' on the key of monitor m1"),
            ({"schema_versions": {}}, "info schema versions", "schema_versions is empty"),
            ({"schema_versions": {"BisMeasurement": 3}}, "info schema versions", "BisMeasurement v3"),
            ({"schema_versions": {"DeviceInfo": 2}}, "controller compatibility", "do not list BisMeasurement"),
            ({"dt_s": 0.5}, "controller compatibility", "sample time 0.5 s"),
            ({"clock": "sim"}, "controller compatibility", "clock sim"),
            ({"detail": {"bis_min": "80", "bis_max": "20"}}, "controller compatibility", "BIS range 80-20")):
        info = DeviceInfo(**{f: getattr(good, f) for f in DeviceInfo.__struct_fields__} | change)
        got = {r.check: (r.status, r.reason) for r in check_info(info, ROOM, "monitor", "m1", LoopNeeds())}
        assert got[check][0] == "fail" and reason in got[check][1], (change, got[check])
    no_patient = DeviceInfo(**{f: getattr(good, f) for f in DeviceInfo.__struct_fields__} | {"detail": {}})
    advice = {r.check: r.status for r in check_info(no_patient, ROOM, "monitor", "m1", LoopNeeds())}
    assert advice["monitor announces its patient"] == "warn"  # advice, not a failure
    newer = DeviceInfo(**{f: getattr(good, f) for f in DeviceInfo.__struct_fields__}
                       | {"schema_versions": {"BisMeasurement": 2, "Frobnication": 1}})
    advice = {r.check: r.status for r in check_info(newer, ROOM, "monitor", "m1", LoopNeeds())}
    assert advice["info message types known"] == "warn" and advice["info schema versions"] == "pass"
    assert check_stamp(now_us(), now_us(), 1.0) == ""
    assert "seconds?" in check_stamp(int(time.time()), now_us(), 1.0)
    assert set(schema_versions()) >= {"BisMeasurement"} and DEFAULT_DT_S == 1.0


# -- the kit against live devices -------------------------------------------------------------------------------------
def test_the_projects_pump_passes_check_pump(procs, hub):
    pump = procs.start("pump", "pump", "--room", ROOM)
    wait_alive(hub[1], keys.alive(ROOM, "pump", "pump1"), proc=pump)
    code, table, out = run_kit(procs, "pump", "--room", ROOM, "--id", "pump1")
    assert code == 0 and out.rstrip().endswith("all passed"), out
    for check in ("valid rate command accepted", "lease: another controller refused", "sequence: repeated refused",
                  "sequence: older refused", "sequence: jump refused", "staleness: old stamp refused",
                  "staleness: future stamp refused", "staleness: millisecond stamp refused",
                  "limits: rate above the maximum refused", "limits: bolus above the maximum refused",
                  "decode error answered: negative rate", "decode error answered: stamp as a float",
                  "decode error answered: unknown schema version", "source must be the controller_id",
                  "controller without a token refused", "stop accepted", "release accepted",
                  "left stopped and free", "answers: sequence"):
        assert table[check][0] == "PASS", (check, table.get(check))
    assert "control lease held by conformance-kit" in table["lease: another controller refused"][1]
    assert "undecodable command: Expected `int`, got `float`" in table["decode error answered: stamp as a float"][1]


def test_a_signed_pump_passes_check_pump_with_the_kits_keys(procs, hub, tmp_path):
    trusted, private = tmp_path / "pump-keys", tmp_path / "kit-keys"
    for who in ("kit", "kit2", "kit3"):
        _, pub = SigningKey.generate(who).save_pair(private)
        trusted.mkdir(exist_ok=True)
        (trusted / pub.name).write_bytes(pub.read_bytes())
    pump = procs.start("pump", "pump", "--room", ROOM, "--keys", str(trusted))
    wait_alive(hub[1], keys.alive(ROOM, "pump", "pump1"), proc=pump)
    code, table, out = run_kit(procs, "pump", "--room", ROOM, "--id", "pump1",
                               *(f"--signing-key={private / f'{who}.key'}" for who in ("kit", "kit2", "kit3")))
    assert code == 0 and out.rstrip().endswith("all passed"), out
    assert table["identity: an unsigned command refused"][0] == "PASS", out
    assert "command identity refused (kit)" in table["identity: a command changed after signing refused"][1]
    assert "control lease held by kit" in table["lease: another controller refused"][1]
    assert "controller kit3 has no liveliness token" in table["controller without a token refused"][1]
    # with one key the cases that need another signed controller are not checked, and say so
    code, table, out = run_kit(procs, "pump", "--room", ROOM, "--id", "pump1", f"--signing-key={private / 'kit.key'}")
    assert code == 0 and "(2 warnings), all passed" in out, out
    assert table["lease: another controller refused"] == ("WARN", "not checked: a signed pump refuses an unsigned "
                                                          "command before its lease (give a second --signing-key)")
    # and without any, the first command's refusal says what is missing
    code, table, out = run_kit(procs, "pump", "--room", ROOM, "--id", "pump1")
    assert code == 1 and "give the kit --signing-key" in table["valid rate command accepted"][1], out


def test_the_projects_lockstep_pump_passes_check_pump(procs, hub):
    pump = procs.start("pump", "pump", "--room", ROOM, "--clock", "sim")
    wait_alive(hub[1], keys.alive(ROOM, "pump", "pump1"), proc=pump)
    code, table, out = run_kit(procs, "pump", "--room", ROOM, "--id", "pump1")
    assert code == 0 and out.rstrip().endswith("all passed"), out
    for check in ("staleness: a later step refused", "staleness: a delivered step refused",
                  "re-sent command answered again", "decode error answered: negative rate", "left stopped and free",
                  "answers: t_s and step"):
        assert table[check][0] == "PASS", (check, table.get(check))
    assert "staleness: old stamp refused" not in table  # the lockstep gate does not age commands
    assert "already delivered" in table["staleness: a delivered step refused"][1]


def test_check_pump_refuses_to_drive_a_pump_another_controller_holds(procs, hub):
    pump = procs.start("pump", "pump", "--room", ROOM, "--lease-s", "600", "--watchdog-s", "600")
    wait_alive(hub[1], keys.alive(ROOM, "pump", "pump1"), proc=pump)
    holder = start_foreign(procs, "holder", "foreign_controller.py", "--room", ROOM, "--id", "holder")
    status = Inbox(hub[1], keys.pump_status(ROOM, "pump1"), PumpStatus)
    answers = Inbox(hub[1], keys.pump_answer(ROOM, "pump1"), PumpAnswer)
    try:
        # the foreign controller binds no patient here, so it never commands: take the lease in its name (again
        # until accepted: the pump may not have seen its token yet)
        wait_alive(hub[1], keys.alive(ROOM, "controller", "holder"), proc=holder)

        def take(seq: int) -> bool:
            cmd = {"schema": "mcps.PumpCommand/2", "source": "holder", "seq": seq, "stamp_us": now_us(),
                   "controller_id": "holder", "t_s": 0.0, "step": -1, "action": "stop"}
            n = len(answers)
            hub[1].put(keys.pump_command(ROOM, "pump1"), json.dumps(cmd))
            accepted = answers.wait(lambda a: a.command_source == "holder" and a.command_seq == seq, since=n,
                                    timeout_s=5.0, what=f"the answer to {seq}").accepted
            time.sleep(0.0 if accepted else 0.1)
            return bool(accepted)
        assert any(take(seq) for seq in range(20)), [a.reason for a in answers.items]
        status.wait(lambda s: s.lease_holder == "holder", since=0, what="the lease held by holder")
        code, table, out = run_kit(procs, "pump", "--room", ROOM, "--id", "pump1")
        assert code == 1 and table["pump free"][0] == "FAIL" and "lease held by holder" in table["pump free"][1], out
        assert "valid rate command accepted" not in table  # nothing was sent
    finally:
        status.close()
        answers.close()


def test_the_foreign_monitor_passes_check_device(procs, hub):
    patient = procs.start("patient", "patient", "--room", ROOM, "--speed", "10", "--duration-min", "30")
    monitor = start_foreign(procs, "monitor", "foreign_monitor.py", "--room", ROOM, "--id", "vendor-bis")
    wait_alive(hub[1], keys.alive(ROOM, "patient", "patient1"), proc=patient)
    wait_alive(hub[1], keys.alive(ROOM, "monitor", "vendor-bis"), proc=monitor)
    code, table, out = run_kit(procs, "device", "--room", ROOM, "--kind", "monitor", "--id", "vendor-bis",
                               "--samples", "8")
    assert code == 0 and out.rstrip().endswith("all passed"), out
    for check in ("liveliness token", "info decodes", "info identity", "info schema versions",
                  "controller compatibility", "monitor announces its patient", "sample", "messages decode",
                  "source is the device id", "sequence", "stamp", "t_s and step"):
        assert table[check][0] == "PASS", (check, table.get(check))
    assert table["monitor announces its patient"][1] == "detail patient=patient1"


def test_the_broken_monitor_fails_check_device_with_every_reason(procs, hub):
    broken = start_foreign(procs, "broken", "broken_monitor.py", "--room", ROOM, "--id", "broken-bis")
    wait_alive(hub[1], keys.alive(ROOM, "monitor", "broken-bis"), proc=broken)
    code, table, out = run_kit(procs, "device", "--room", ROOM, "--kind", "monitor", "--id", "broken-bis")
    assert code == 1, out
    for check, reason in (("info identity", "kind 'pump' on the key of monitor broken-bis"),
                          ("info schema versions", "schema_versions is empty"),
                          ("source is the device id", "'someone-else'"),
                          ("sequence", "seq jumped from "),
                          ("stamp", "is not microseconds since the Unix epoch"),
                          ("t_s and step", "step went back from ")):
        assert table[check][0] == "FAIL" and reason in table[check][1], (check, table.get(check), out)
    jump = re.search(r"seq jumped from (\d+) to (\d+)", table["sequence"][1])
    assert jump is not None and int(jump[2]) == int(jump[1]) + 2
    assert table["liveliness token"][0] == "PASS" and table["messages decode"][0] == "PASS"


def test_a_missing_device_fails_at_its_token(procs, hub):  # noqa: ARG001 - the hub is what the kit joins
    code, table, out = run_kit(procs, "device", "--room", ROOM, "--kind", "monitor", "--id", "nobody",
                               "--timeout-s", "1")
    assert code == 1 and table["liveliness token"][0] == "FAIL" and "no token on" in table["liveliness token"][1], out


# -- the foreign devices close the loop with the project's patient and pump --------------------------------------------
def test_foreign_monitor_and_controller_close_the_loop_with_the_projects_patient_and_pump(procs, hub):
    session = hub[1]
    bis = Inbox(session, keys.bis(ROOM, "vendor-bis"), BisMeasurement)  # the project's decoder checks every sample
    answers = Inbox(session, keys.pump_answer(ROOM, "pump1"), PumpAnswer)
    status = Inbox(session, keys.pump_status(ROOM, "pump1"), PumpStatus)
    try:
        pump = procs.start("pump", "pump", "--room", ROOM, "--speed", "10")
        patient = procs.start("patient", "patient", "--room", ROOM, "--speed", "10", "--duration-min", "30")
        monitor = start_foreign(procs, "monitor", "foreign_monitor.py", "--room", ROOM, "--id", "vendor-bis")
        ctl = start_foreign(procs, "controller", "foreign_controller.py", "--room", ROOM, "--id", "vendor-ctl")
        for kind, dev, p in (("pump", "pump1", pump), ("patient", "patient1", patient),
                             ("monitor", "vendor-bis", monitor), ("controller", "vendor-ctl", ctl)):
            wait_alive(session, keys.alive(ROOM, kind, dev), proc=p)
        first = bis.wait(lambda b: True, what="a BIS sample")
        assert first.bis > 80.0  # awake
        status.wait(lambda s: s.lease_holder == "vendor-ctl" and s.delivered_mg_per_s > 0, timeout_s=30.0,
                    what="the pump infusing under the foreign controller's lease")
        low = bis.wait(lambda b: b.bis < 60.0, timeout_s=60.0, what="BIS below 60 (anaesthetised)")
        assert low.t_s > first.t_s and low.step > first.step  # the patient's t_s and step, copied
        for kind, dev in (("controller", "vendor-ctl"), ("monitor", "vendor-bis")):  # both pass the kit in the loop
            code, table, out = run_kit(procs, "device", "--room", ROOM, "--kind", kind, "--id", dev)
            assert code == 0 and out.rstrip().endswith("all passed"), out
        mine = [a for a in answers.items if a.command_source == "vendor-ctl"]
        assert len(mine) >= 10 and all(a.accepted for a in mine), [a.reason for a in mine if not a.accepted]
        n = len(status)
        assert procs.stop("controller") == 0  # it stops the pump and releases its lease on the way out
        status.wait(lambda s: s.rate_ml_per_h == 0.0 and s.lease_holder == "", since=n, timeout_s=20.0,
                    what="the pump stopped and free after the foreign controller left")
    finally:
        for inbox in (bis, answers, status):
            inbox.close()


def test_the_projects_patient_monitor_and_pump_pass_check_device(procs, hub):
    started = {("patient", "patient1"): procs.start("patient", "patient", "--room", ROOM, "--speed", "10",
                                                    "--duration-min", "30"),
               ("monitor", "monitor1"): procs.start("monitor", "monitor", "--room", ROOM),
               ("pump", "pump1"): procs.start("pump", "pump", "--room", ROOM, "--speed", "10")}
    for (kind, dev), p in started.items():
        wait_alive(hub[1], keys.alive(ROOM, kind, dev), proc=p)
    for kind, dev in started:
        code, table, out = run_kit(procs, "device", "--room", ROOM, "--kind", kind, "--id", dev)
        assert code == 0 and out.rstrip().endswith("all passed"), out
        assert table["sample"] == ("PASS", f"5 {PRIMARY[kind]} messages"), out


def test_the_projects_controller_binds_the_foreign_monitor_and_closes_the_loop(procs, hub):
    session = hub[1]
    states = Inbox(session, keys.controller_state(ROOM, "controller1"), ControllerState)
    config = Inbox(session, keys.device_config(ROOM, "controller", "controller1"), DeviceInfo)
    try:
        started = {("pump", "pump1"): procs.start("pump", "pump", "--room", ROOM, "--speed", "10"),
                   ("patient", "patient1"): procs.start("patient", "patient", "--room", ROOM, "--speed", "10",
                                                        "--duration-min", "30"),
                   ("monitor", "vendor-bis"): start_foreign(procs, "monitor", "foreign_monitor.py", "--room", ROOM,
                                                            "--id", "vendor-bis"),
                   ("controller", "controller1"): procs.start("controller", "controller", "--room", ROOM)}
        for (kind, dev), p in started.items():
            wait_alive(session, keys.alive(ROOM, kind, dev), proc=p)
        st = states.wait(lambda s: s.mode == Modes.CLOSED_LOOP and s.requested_rate_mg_per_s > 0, timeout_s=60.0,
                         what="the project's controller in closed loop on the foreign monitor's BIS")
        assert st.input_bis_valid and st.input_bis_seq >= 0
        config.wait(lambda i: i.detail.get("monitor") == "vendor-bis", what="the loop built with monitor vendor-bis")
    finally:
        states.close()
        config.close()


def test_a_controller_must_list_the_state_it_publishes():
    from controller.discovery import LoopNeeds
    info = DeviceInfo(source="c1", seq=0, stamp_us=now_us(), kind="controller", room=ROOM, software_version="x",
                      clock="wall", dt_s=1.0, schema_versions={"PumpCommand": 2})
    got = {r.check: (r.status, r.reason) for r in check_info(info, ROOM, "controller", "c1", LoopNeeds())}
    assert got["info schema versions"] == ("fail", "does not list what it publishes: ControllerState")


def test_a_lockstep_pumps_answers_carry_the_commands_step():
    now = now_us()

    def answer(seq: int, step: int, reason: str = "") -> Sample:
        a = PumpAnswer(source="pump1", seq=seq, stamp_us=now, command_source="c", command_seq=seq, t_s=3.0, step=step,
                       accepted=not reason, applied_rate_ml_per_h=1.0, reason=reason)
        return Sample(keys.pump_answer(ROOM, "pump1"), encode(a), now)

    def verdict(samples: list[Sample]) -> tuple[str, str]:
        return {r.check: (r.status, r.reason) for r in check_messages(samples, "pump1", "sim", 2.0)}["t_s and step"]
    # an answer to a command for a delivered step, and one to a command it could not decode
    assert verdict([answer(0, 3), answer(1, 2, "stale command: step 2 already delivered"),
                    answer(2, -1, "undecodable command: Expected `int`")])[0] == "pass"
    status, why = verdict([answer(0, -1)])
    assert status == "fail" and "a sim-clock message carries the case's step" in why
