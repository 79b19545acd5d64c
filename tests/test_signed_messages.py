"""Identity of every message that steers the pump (mcps.core.signing): one sign/verify path for PumpCommand
(controller_id), ControllerState and OperatorCommand (source). Unit tests of signing every kind, tampering,
wrong keys and unknown ids; real processes: a keyed standby does not import a forged state on the holder's
key (unsigned, or signed by another key), and a keyed controller refuses forged operator commands (unsigned,
wrong key, a trusted key that is not an operator's) with a published reason and obeys a signed one."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
from conftest import wait_for
from test_input_checks import Watch, closed_loop

from controller.base import ControllerSetup, Observation, create, encode_state
from controller.discovery import DEFAULT_TRAITS
from mcps.core import keys
from mcps.core.errors import McpsError
from mcps.core.messages import (
    BisMeasurement,
    ControllerState,
    DeviceInfo,
    Modes,
    OperatorCommand,
    PumpCommand,
    decode,
    encode,
    now_us,
)
from mcps.core.signing import (
    IDENTITY,
    SigningKey,
    UnsignableError,
    Verifier,
    WrongSignerError,
    canonical_bytes,
    identity,
)

C1, C2, OP1 = SigningKey.generate("controller1"), SigningKey.generate("controller2"), SigningKey.generate("operator1")
TRUST = Verifier({k.key_id: k.public for k in (C1, C2, OP1)})


def internal_state() -> tuple[dict[str, Any], str]:
    """A real model-based controller's exported state after 30 samples (what a standby imports)."""
    ctrl = create("model-based", ControllerSetup((DEFAULT_TRAITS,), 1.0, 3.33))
    for k in range(30):
        ctrl.step(Observation(float(k), np.array([95.0 - k]), np.array([True]), np.array([1.5])))
    exported = ctrl.export_state()
    assert exported is not None
    return encode_state(exported)


STATE, SCHEMA = internal_state()


def state(**over: Any) -> ControllerState:
    fields: dict[str, Any] = dict(source="controller1", seq=41, stamp_us=1_700_000_000_000_000, t_s=41.0, step=-1,
                                  algorithm="model-based", mode=Modes.CLOSED_LOOP, target_bis=50.0,
                                  requested_rate_mg_per_s=1.25, target_ce_ug_per_ml=3.1, model_ce_ug_per_ml=2.9,
                                  innovation_ug_per_ml=0.01, input_bis=61.5, input_bis_seq=40,
                                  input_delivered_mg_per_s=1.5, loop_latency_us=900, internal_state=STATE,
                                  state_schema=SCHEMA)
    fields.update(over)
    return ControllerState(**fields)


def operator(**over: Any) -> OperatorCommand:
    fields: dict[str, Any] = dict(source="operator1", seq=0, stamp_us=1_700_000_000_000_000,
                                  action="set-target-bis", value=45.0)
    fields.update(over)
    return OperatorCommand(**fields)


def command(**over: Any) -> PumpCommand:
    fields: dict[str, Any] = dict(source="controller1", seq=7, stamp_us=1, controller_id="controller1", t_s=1.0,
                                  step=-1, action="rate", rate_ml_per_h=100.0)
    fields.update(over)
    return PumpCommand(**fields)


KINDS: dict[str, tuple[Callable[..., Any], SigningKey]] = {"command": (command, C1), "state": (state, C1),
                                                            "operator": (operator, OP1)}


def received(msg: Any) -> Any:
    """`msg` as a receiver acts on it: encoded, sent, decoded and validated."""
    return decode(encode(msg), type(msg))


# -- unit ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", sorted(KINDS))
def test_every_kind_signs_and_verifies_over_the_wire(kind):
    make, key = KINDS[kind]
    signed = key.sign(make())
    assert signed.signature and identity(signed) == key.key_id
    assert TRUST.verify(signed) is None and TRUST.verify(received(signed)) is None
    assert canonical_bytes(received(signed)) == canonical_bytes(make())  # the signature is not part of what it signs


TAMPER: dict[str, dict[str, Any]] = {
    "state": {"source": "controller2", "seq": 42, "stamp_us": 2, "t_s": 42.0, "step": 3, "algorithm": "pid",
              "mode": Modes.FALLBACK, "target_bis": 1.0, "requested_rate_mg_per_s": 3.0, "target_ce_ug_per_ml": 9.0,
              "model_ce_ug_per_ml": 0.0, "innovation_ug_per_ml": 1.0, "input_bis": 99.0, "input_bis_valid": False,
              "input_bis_seq": 1, "input_delivered_mg_per_s": 0.0, "loop_latency_us": 1,
              "requested_remifentanil_rate_mg_per_s": 0.005, "input_remifentanil_delivered_mg_per_s": 0.005,
              "internal_state": {**STATE, "model_x_ug_per_ml": [0.0, 0.0, 0.0, 0.0]}, "state_schema": "pid/1"},
    "operator": {"source": "operator2", "seq": 1, "stamp_us": 2, "action": "bolus", "value": 20.0,
                 "algorithm": "pid", "alarm_id": "x"},
}


@pytest.mark.parametrize("kind,name", [(k, n) for k in sorted(TAMPER) for n in sorted(TAMPER[k])])
def test_tampering_with_any_field_of_a_state_or_operator_command_is_refused(kind, name):
    make, key = KINDS[kind]
    assert set(TAMPER[kind]) | {"signature", "schema"} >= set(type(make()).__struct_fields__) | {"schema"}
    forged = msgspec.structs.replace(key.sign(make()), **{name: TAMPER[kind][name]})
    why = TRUST.verify(forged)
    assert why is not None and ("signature" in why or "unknown source" in why)


def test_a_changed_number_deep_in_the_internal_state_is_refused():
    signed = C1.sign(state())
    x = list(signed.internal_state["model_x_ug_per_ml"])  # type: ignore[index]
    x[3] = x[3] + 1e-12
    forged = msgspec.structs.replace(signed, internal_state={**STATE, "model_x_ug_per_ml": x})
    assert "bad signature" in (TRUST.verify(forged) or "")


def test_unsigned_wrong_key_and_unknown_id_are_refused_for_every_kind():
    assert TRUST.verify(state()) == "controller state not signed"
    assert TRUST.verify(operator()) == "operator command not signed"
    assert TRUST.verify(command()) == "command not signed"
    impostor_c1, impostor_op1 = SigningKey.generate("controller1"), SigningKey.generate("operator1")
    assert "bad signature" in (TRUST.verify(impostor_c1.sign(state())) or "")
    assert "bad signature" in (TRUST.verify(impostor_op1.sign(operator())) or "")
    # another trusted key's signature pasted onto a message in the holder's name
    pasted = msgspec.structs.replace(state(), signature=C2.sign(state(source="controller2")).signature)
    assert "bad signature" in (TRUST.verify(pasted) or "")
    mallory = SigningKey.generate("mallory")
    assert "unknown source 'mallory'" in (TRUST.verify(mallory.sign(operator(source="mallory"))) or "")
    assert "unknown source 'mallory'" in (TRUST.verify(mallory.sign(state(source="mallory"))) or "")
    assert "malformed" in (TRUST.verify(operator(signature="abcd")) or "")


def test_a_key_signs_only_its_own_identity_and_only_signed_kinds():
    with pytest.raises(WrongSignerError, match="'controller2' does not sign states of 'controller1'"):
        C2.sign(state())
    with pytest.raises(WrongSignerError, match="operator commands of 'operator1'"):
        C1.sign(operator())
    info = DeviceInfo(source="controller1", seq=0, stamp_us=0, kind="controller", room="or1", software_version="t",
                      clock="wall", dt_s=1.0, schema_versions={})
    with pytest.raises(UnsignableError, match="DeviceInfo is not signed"):
        C1.sign(info)  # type: ignore[type-var]
    with pytest.raises(UnsignableError):
        TRUST.verify(info)  # type: ignore[arg-type]
    assert issubclass(UnsignableError, McpsError) and issubclass(WrongSignerError, McpsError)
    assert set(IDENTITY) == {PumpCommand, ControllerState, OperatorCommand, BisMeasurement}
    for t in IDENTITY:
        fields = getattr(t, "__struct_fields__")  # noqa: B009 (a msgspec class attribute mypy does not see on type)
        assert "signature" in fields and IDENTITY[t].field in fields


def test_one_directory_trusts_controllers_and_operators(tmp_path):
    for k in (C1, OP1):
        k.save_pair(tmp_path)
    v = Verifier.load_dir(tmp_path)
    assert v.ids == ("controller1", "operator1")
    assert v.verify(OP1.sign(operator())) is None and v.verify(C1.sign(state())) is None
    assert SigningKey.load(tmp_path / "operator1.key").key_id == "operator1"


# -- real processes -----------------------------------------------------------------------------------------------------
def provision(tmp_path: Path) -> tuple[Path, Path, dict[str, Path]]:
    """mcps up's layout: private keys, a pump trusting the controllers, the controllers trusting each other
    and operator1."""
    priv: dict[str, Path] = {}
    pubs: dict[str, Path] = {}
    for k in (C1, C2, OP1):
        priv[k.key_id], pubs[k.key_id] = k.save_pair(tmp_path / "keys")
    pump, ctrl = tmp_path / "pump-trusts", tmp_path / "controller-trusts"
    for d, ids in ((pump, ("controller1", "controller2")), (ctrl, ("controller1", "controller2", "operator1"))):
        d.mkdir()
        for i in ids:
            (d / f"{i}.pub").write_bytes(pubs[i].read_bytes())
    return pump, ctrl, priv


def start_keyed_loop(procs: Any, room: str, tmp_path: Path) -> tuple[Path, dict[str, Path]]:
    pump_trusts, ctrl_trusts, priv = provision(tmp_path)
    wall = ["--room", room, "--clock", "wall"]
    procs.start("pump", "pump", *wall, "--speed", "2", "--keys", str(pump_trusts))
    procs.start("monitor", "monitor", *wall)
    procs.start("controller", "controller", *wall, "--signing-key", str(priv["controller1"]), "--keys", str(ctrl_trusts))
    procs.start("patient", "patient", *wall, "--speed", "2", "--duration-min", "600")
    return ctrl_trusts, priv


def test_a_keyed_standby_imports_only_the_authenticated_holders_state(procs, hub, tmp_path):
    session, room = hub[1], "signedstate"
    ctrl_trusts, priv = start_keyed_loop(procs, room, tmp_path)
    w = Watch(session, room)
    wait_for(lambda: closed_loop(w, n=30), what="closed loop on signed commands", timeout_s=90)
    assert all(s["signature"] for s in w.of("controller1")[-5:])  # wall clock: states with the model are signed
    procs.start("controller2", "controller", "--room", room, "--clock", "wall", "--id", "controller2",
                "--signing-key", str(priv["controller2"]), "--keys", str(ctrl_trusts))
    wait_for(lambda: sum(s["mode"] == Modes.STANDBY for s in w.of("controller2")) >= 5, what="standby", timeout_s=60)
    assert "not importing" not in procs.log("controller2")  # the holder's genuine states verify
    real = w.of("controller1")[-1]
    poisoned = dict(real["internal_state"], model_x_ug_per_ml=[0.0, 0.0, 0.0, 0.0])
    pub = session.declare_publisher(keys.controller_state(room, "controller1"))
    impostor = SigningKey.generate("controller1")  # the holder's name, a key nobody trusts

    def poison(k: int) -> ControllerState:
        return ControllerState(source="controller1", seq=50_000 + k, stamp_us=now_us(), t_s=real["t_s"], step=-1,
                               algorithm="model-based", mode=Modes.CLOSED_LOOP, target_bis=50.0,
                               requested_rate_mg_per_s=0.0, internal_state=poisoned, state_schema=real["state_schema"])
    os.killpg(procs.procs["controller"].pid, signal.SIGSTOP)  # hung: still the holder, publishing nothing more
    n0 = len(w.states)
    forged = [poison(0), impostor.sign(poison(1)),
              msgspec.structs.replace(poison(2), signature=C2.sign(msgspec.structs.replace(
                  poison(2), source="controller2")).signature)]  # another trusted key's signature
    def standby_states(n: int) -> Callable[[], bool]:
        return lambda: len(w.of("controller2", n0)) >= n
    for k in range(3):  # repeated: the standby steps on each of its samples after these
        for st in forged:
            pub.put(encode(st))
        wait_for(standby_states(2 * (k + 1)), what="standby states after the forgeries")
    wait_for(lambda: "not importing" in procs.log("controller2"), what="refusal logged")
    log2 = procs.log("controller2")
    assert "controller state not signed" in log2 or "bad signature" in log2
    after = w.of("controller2", n0)
    # the standby's own model went on from the holder's last genuine state (the poisoned one would start from 0)
    assert after and all(s.get("model_ce_ug_per_ml") is not None and s["model_ce_ug_per_ml"] > 0.5 * real["model_ce_ug_per_ml"]
                         for s in after)
    procs.kill9("controller")
    n = len(w.states)
    wait_for(lambda: any(s["mode"] != Modes.STANDBY for s in w.of("controller2", n)), what="takeover", timeout_s=30)
    took = next(s for s in w.of("controller2", n) if s["mode"] != Modes.STANDBY)
    # bumpless from its own tracking (the model went on rising during induction; a poisoned one would be near 0)
    mine = w.of("controller2", n0)
    last = mine[next(i for i, s in enumerate(mine) if s is took) - 1]  # its last state standing by
    assert took.get("model_ce_ug_per_ml") is not None and took["model_ce_ug_per_ml"] > 0.5 * real["model_ce_ug_per_ml"]
    assert abs(took["model_ce_ug_per_ml"] - last["model_ce_ug_per_ml"]) < 0.5
    assert "differs from the pump's delivery history" not in procs.log("controller2")  # nothing poisoned got in
    pub.undeclare()
    w.close()


def test_a_keyed_controller_obeys_only_operators_signed_commands(procs, hub, tmp_path):
    session, room = hub[1], "signedop"
    _, priv = start_keyed_loop(procs, room, tmp_path)
    w = Watch(session, room)
    wait_for(lambda: closed_loop(w, n=5), what="closed loop on signed commands", timeout_s=90)
    net = ["--room", room, "--connect", f"tcp/127.0.0.1:{hub[0]}"]

    def cmd(*args: str) -> None:
        subprocess.run([sys.executable, "-m", "mcps", "cmd", *args, *net], check=True, timeout=60)
    n_alarms = len(w.alarms)
    cmd("set-target-bis", "45")  # unsigned, in operator1's name
    cmd("--signing-key", str(SigningKey.generate("operator1").save_pair(tmp_path / "impostor")[0]),
        "set-target-bis", "45")  # operator1's name, a key the controller does not trust
    cmd("--signing-key", str(priv["controller2"]), "set-target-bis", "45")  # a trusted key, not an operator's

    def refused() -> list[str]:
        # raised ones only: after OPERATOR_QUIET_S without a refusal the alarm clears (same condition, not active)
        return [a["text"] for a in w.alarms[n_alarms:] if a["condition"] == "operator-command-refused" and a["active"]]
    wait_for(lambda: len(refused()) >= 3, what="three published refusals")
    r = refused()
    assert any("set-target-bis from operator1" in t and "operator command not signed" in t for t in r)
    assert any("set-target-bis from operator1" in t and "bad signature" in t for t in r)
    assert any("'controller2' is not an operator" in t for t in r)
    assert all(s["target_bis"] == 50.0 for s in w.of("controller1"))  # nothing changed
    bad = subprocess.run([sys.executable, "-m", "mcps", "cmd", "--id", "operator2", "--signing-key",
                          str(priv["operator1"]), "set-target-bis", "45", *net], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode != 0 and "cannot sign commands of 'operator2'" in bad.stdout + bad.stderr
    n = len(w.states)
    cmd("--signing-key", str(priv["operator1"]), "set-target-bis", "45")
    wait_for(lambda: any(s["target_bis"] == 45.0 for s in w.of("controller1", n)), what="the signed target obeyed")
    assert len(refused()) == 3
    w.close()
