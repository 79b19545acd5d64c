"""Signed BIS measurements (mcps.core.signing, identity `source`): a monitor started with `--signing-key` signs
every BisMeasurement; a keyed controller holding its bound monitor's key acts only on samples that verify as
that monitor's. Unit tests of signing, tampering and the monitor's own key; real processes: spoofed samples on
the monitor's key (unsigned, or signed by a key nobody trusts) are ignored under a latched
`bis-unauthenticated` alarm that genuine samples clear, while the closed loop goes on."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import msgspec
import pytest
from conftest import wait_for
from test_input_checks import Watch, closed_loop

from devices.monitor.node import MonitorKeyError, MonitorNode, MonitorNodeConfig
from mcps.core import keys
from mcps.core.errors import McpsError
from mcps.core.messages import BisMeasurement, decode, encode, now_us
from mcps.core.signing import IDENTITY, SigningKey, Verifier, WrongSignerError, identity

MON = SigningKey.generate("monitor1")
TRUST = Verifier({"monitor1": MON.public})


def bis(**over: Any) -> BisMeasurement:
    fields: dict[str, Any] = dict(source="monitor1", seq=7, stamp_us=1_700_000_000_000_000, t_s=7.0, step=-1,
                                  bis=48.5, signal_quality_pct=95.0, valid=True)
    return BisMeasurement(**{**fields, **over})


# -- pure -----------------------------------------------------------------------------------------------------------------
def test_a_bis_measurement_is_signed_by_its_source_and_verifies_after_the_wire():
    assert IDENTITY[BisMeasurement].field == "source" and identity(bis()) == "monitor1"
    signed = MON.sign(bis())
    assert signed.signature and TRUST.verify(signed) is None
    back = decode(encode(signed))  # what a controller receives
    assert isinstance(back, BisMeasurement) and TRUST.verify(back) is None


@pytest.mark.parametrize("change", [{"bis": 100.0}, {"t_s": 8.0}, {"seq": 8}, {"valid": False},
                                    {"signal_quality_pct": 96.0}])
def test_a_changed_field_breaks_the_signature(change):
    tampered = msgspec.structs.replace(MON.sign(bis()), **change)
    assert TRUST.verify(tampered) == "bad signature: not signed by 'monitor1''s key, or altered"


def test_unsigned_impostor_and_unknown_monitors_are_refused_with_their_reason():
    assert TRUST.verify(bis()) == "BIS measurement not signed"
    assert TRUST.verify(SigningKey.generate("monitor1").sign(bis())) is not None  # the name, another key
    assert TRUST.verify(SigningKey.generate("monitor0").sign(bis(source="monitor0"))) == (
        "unknown source 'monitor0': no public key provisioned")
    with pytest.raises(WrongSignerError, match="does not sign measurements of 'monitor0'"):
        MON.sign(bis(source="monitor0"))


def test_a_monitor_refuses_another_identitys_key_before_it_joins_the_network(tmp_path):
    key_file, _ = SigningKey.generate("monitor9").save_pair(tmp_path)
    with pytest.raises(MonitorKeyError, match="is 'monitor9''s, not this monitor's \\('monitor1'\\)") as e:
        MonitorNode(MonitorNodeConfig(dev_id="monitor1", signing_key=str(key_file)))
    assert isinstance(e.value, McpsError) and isinstance(e.value, ValueError)


# -- real processes -------------------------------------------------------------------------------------------------------
def provision(tmp_path: Path) -> dict[str, Path]:
    """mcps up's layout: the pump trusts the controller, the controller itself and its monitor."""
    priv: dict[str, Path] = {}
    pubs: dict[str, Path] = {}
    for i in ("controller1", "monitor1"):
        priv[i], pubs[i] = SigningKey.generate(i).save_pair(tmp_path / "keys")
    for d, ids in (("pump-trusts", ("controller1",)), ("controller-trusts", ("controller1", "monitor1"))):
        (tmp_path / d).mkdir()
        for i in ids:
            (tmp_path / d / f"{i}.pub").write_bytes(pubs[i].read_bytes())
    return priv


def test_spoofed_bis_on_the_monitors_key_is_ignored_under_an_alarm_that_genuine_samples_clear(procs, hub, tmp_path):
    session, room = hub[1], "signedbis"
    priv = provision(tmp_path)
    wall = ["--room", room, "--clock", "wall"]
    procs.start("pump", "pump", *wall, "--speed", "5", "--keys", str(tmp_path / "pump-trusts"))
    procs.start("monitor", "monitor", *wall, "--patient", "patient1", "--signing-key", str(priv["monitor1"]))
    procs.start("controller", "controller", *wall, "--patient", "patient1", "--monitor", "monitor1", "--pump", "pump1",
                "--signing-key", str(priv["controller1"]), "--keys", str(tmp_path / "controller-trusts"))
    procs.start("patient", "patient", *wall, "--speed", "5", "--duration-min", "600")
    w = Watch(session, room)
    wait_for(lambda: closed_loop(w, n=10), what="closed loop on signed BIS", timeout_s=90)
    trust = Verifier.load_dir(tmp_path / "controller-trusts")
    genuine = [decode(json.dumps(b).encode()) for b in w.bis[-5:]]
    assert all(isinstance(b, BisMeasurement) and trust.verify(b) is None for b in genuine)
    assert "ignoring a BIS sample" not in procs.log("controller")

    pub = session.declare_publisher(keys.bis(room, "monitor1"))
    impostor = SigningKey.generate("monitor1")  # the monitor's name, a key nobody trusts
    t0 = max(b["t_s"] for b in w.bis)
    n_states, n_alarms = len(w.states), len(w.alarms)
    for k in range(20):  # one case period apart (speed 5), each one period later in case time: BIS 100
        fake = bis(seq=10_000 + k, stamp_us=now_us(), t_s=t0 + 1.0 + k, bis=100.0)
        pub.put(encode(impostor.sign(fake) if k % 2 else fake))
        time.sleep(0.2)
    raised = wait_for(lambda: [a for a in w.alarms[n_alarms:] if a["condition"] == "bis-unauthenticated"],
                      what="the bis-unauthenticated alarm")
    assert raised[0]["active"] and raised[0]["priority"] == "medium", raised
    assert raised[0]["alarm_id"] == "controller1.bis-unauthenticated"
    assert len([a for a in raised if a["active"]]) == 1  # latched: raised once, not per sample
    acted = [s for s in w.states[n_states:] if s["input_bis"] == 100.0]
    assert acted == [], f"{len(acted)} decisions acted on the spoofed BIS 100"
    log = procs.log("controller")
    assert "ignoring a BIS sample on the key of monitor1" in log
    assert "BIS measurement not signed" in log and "bad signature" in log
    cleared = wait_for(lambda: [a for a in w.alarms[n_alarms:] if a["condition"] == "bis-unauthenticated"
                                and not a["active"]], what="the alarm cleared by genuine samples", timeout_s=30)
    assert cleared[0]["count"] == 20, cleared  # every ignored sample counted
    n = len(w.states)
    wait_for(lambda: closed_loop(w, n=5, since=n), what="the closed loop going on", timeout_s=30)
    assert all(p.poll() is None for p in procs.procs.values())
