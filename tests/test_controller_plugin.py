"""The example plug-in (tests/example_controller.py, written only against the contract) in real processes:
wall clock with operator commands, a standby and its takeover, the audit of the recording; lockstep equal
to the in-process run; and the controller process refusing an incompatible pump."""
from __future__ import annotations

import json
from pathlib import Path

import example_controller  # noqa: F401  (registers "proportional" in this process too)
import numpy as np
from conftest import wait_for

from mcps.app.audit import audit
from mcps.app.sim import CaseConfig, run_case
from mcps.core import keys
from mcps.core.messages import Modes, OperatorCommand, encode, now_us
from recorder.reading import load

PLUGIN = str(Path(__file__).with_name("example_controller.py"))
CONTROLLER = ["controller", "--plugin", PLUGIN, "--algorithm", "proportional", "--operator", "optest"]


class Watch:
    """Messages of the room seen by the test's hub session, decoded as JSON."""

    def __init__(self, session, room: str = "or1") -> None:
        self.session = session
        self.states: list[dict] = []
        self.status: list[dict] = []
        self.commands: list[dict] = []
        self.alarms: list[dict] = []
        add = lambda box: (lambda s: box.append(json.loads(s.payload.to_bytes())))  # noqa: E731
        self.subs = [session.declare_subscriber(keys.any_of(room, "controller", "state"), add(self.states)),
                     session.declare_subscriber(keys.any_of(room, "pump", "status"), add(self.status)),
                     session.declare_subscriber(keys.pump_command(room, "*"), add(self.commands)),
                     session.declare_subscriber(f"mcps/{room}/*/*/alarm", add(self.alarms))]
        self.seq = 0

    def of(self, who: str, since: int = 0) -> list[dict]:
        return [s for s in self.states[since:] if s["source"] == who]

    def operator(self, action: str, value: float = 0.0, room: str = "or1") -> None:
        self.seq += 1
        self.session.put(keys.operator_command(room, "optest"), encode(OperatorCommand(
            source="optest", seq=self.seq, stamp_us=now_us(), action=action, value=value)))

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def alive(session, room: str, kind: str, dev: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(keys.alive(room, kind, dev), timeout=0.5))


def test_plugin_in_wall_clock_operator_commands_standby_takeover_and_audit(procs, hub, tmp_path):
    session = hub[1]
    w = Watch(session)
    mcap = tmp_path / "case.mcap"
    wall, speed = ["--clock", "wall"], ["--speed", "5"]
    procs.start("recorder", "record", "--out", str(mcap))
    wait_for(lambda: alive(session, "or1", "recorder", "recorder1"), what="recorder")
    procs.start("monitor", "monitor", *wall, "--await-recorder")
    procs.start("pump", "pump", *wall, *speed, "--standby-controller", "controller2", "--await-recorder")
    procs.start("controller", *CONTROLLER, *wall, "--await-recorder")
    procs.start("patient", "patient", *wall, *speed, "--duration-min", "600", "--await-recorder")
    wait_for(lambda: sum(s["mode"] == Modes.CLOSED_LOOP and s["algorithm"] == "proportional"
                         for s in w.of("controller1")) >= 10, what="the plug-in in closed loop", timeout_s=90)
    first = w.of("controller1")[-1]
    assert first["state_schema"] == "proportional/1" and set(first["internal_state"]) == {"schema", "last_rate_mg_per_s"}

    n = len(w.states)
    w.operator("pause")
    wait_for(lambda: sum(s["mode"] == Modes.PAUSED for s in w.of("controller1", n)) >= 5, what="paused states")
    held = {round(s["requested_rate_mg_per_s"], 12) for s in w.of("controller1", n) if s["mode"] == Modes.PAUSED}
    assert len(held) == 1  # the rate at the pause, held
    n = len(w.states)
    w.operator("resume")
    w.operator("set-target-bis", 45.0)
    wait_for(lambda: any(s["target_bis"] == 45.0 and s["mode"] != Modes.PAUSED for s in w.of("controller1", n)),
             what="resumed at the new target")
    w.operator("bolus", 5.0)
    wait_for(lambda: any(c["action"] == "bolus" and abs(c["bolus_ml"] - 0.5) < 1e-12 for c in w.commands),
             what="the bolus command (5 mg of 10 mg/mL)")

    procs.start("controller2", *CONTROLLER, *wall, "--id", "controller2", "--await-recorder")
    wait_for(lambda: sum(s["mode"] == Modes.STANDBY for s in w.of("controller2")) >= 5, what="controller2 standing by",
             timeout_s=60)
    assert not any(c["controller_id"] == "controller2" for c in w.commands)  # a standby never commands
    last = w.of("controller1")[-1]
    n = len(w.states)
    procs.kill9("controller")
    wait_for(lambda: any(s["mode"] != Modes.STANDBY for s in w.of("controller2", n)), what="takeover", timeout_s=30)
    took = next(s for s in w.of("controller2", n) if s["mode"] != Modes.STANDBY)
    # it tracked the active one's operator-set target (it was started with the default, 50) and its state
    assert took["target_bis"] == 45.0 and last["target_bis"] == 45.0
    assert took["state_schema"] == "proportional/1"
    wait_for(lambda: any(c["controller_id"] == "controller2" for c in w.commands), what="controller2 commanding")
    w.close()
    for name in ("patient", "controller2", "monitor", "pump", "recorder"):
        procs.stop(name)
    rec = load(mcap)
    recorded = [json.loads(m.data) for m in rec.of_type("ControllerState")]
    assert any(s["mode"] == Modes.PAUSED and s["source"] == "controller1" for s in recorded)
    result = audit(rec, "controller1")
    assert result.verified and result.samples > 20, result.first_divergence


def test_plugin_in_lockstep_equals_the_in_process_run(procs, hub):
    session = hub[1]
    w = Watch(session, "ls")
    sim = ["--clock", "sim", "--room", "ls"]
    procs.start("monitor", "monitor", *sim)
    procs.start("pump", "pump", *sim)
    procs.start("controller", *CONTROLLER, *sim)
    for kind, dev in (("monitor", "monitor1"), ("pump", "pump1"), ("controller", "controller1")):
        wait_for(lambda kind=kind, dev=dev: alive(session, "ls", kind, dev), what=f"{kind} alive")
    procs.start("patient", "patient", *sim, "--patient", "13", "--duration-min", "3")
    steps = 180
    wait_for(lambda: len({s["step"] for s in w.status}) >= steps, what="three lockstep minutes", timeout_s=120)
    w.close()
    by_step: dict[int, float] = {}
    for s in w.status:
        by_step.setdefault(s["step"], s["delivered_mg_per_s"])
    rate = np.array([by_step[k] for k in range(steps)])
    ref = run_case(CaseConfig(patient_ids=(13,), controller="proportional", duration_s=steps))
    np.testing.assert_array_equal(rate, ref.rate_mg_per_s[:steps, 0])
    assert rate.max() > 0


def test_controller_process_refuses_an_incompatible_pump(procs, hub):
    session = hub[1]
    w = Watch(session, "inc")
    room = ["--room", "inc", "--clock", "wall"]
    procs.start("controller", *CONTROLLER, *room)
    procs.start("monitor", "monitor", *room)
    procs.start("pump", "pump", *room, "--dt", "0.5")
    procs.start("patient", "patient", *room, "--speed", "5", "--duration-min", "30")
    wait_for(lambda: "refusing closed loop with pump/pump1" in procs.log("controller"), what="the refusal")
    assert "sample time 0.5 s, controller needs 1.0 s" in procs.log("controller")
    wait_for(lambda: any(a["condition"] == "incompatible-device" for a in w.alarms), what="the incompatibility alarm")
    assert w.commands == [] and w.states == []  # never closed the loop
    w.close()
