"""Command identity (mcps.core.signing): Ed25519 over the whole PumpCommand, keys on disk, `mcps keygen`."""
from __future__ import annotations

import base64
import os
import stat
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mcps.core.errors import McpsError
from mcps.core.messages import PumpCommand, decode, encode, now_us
from mcps.core.signing import (
    KeyFileError,
    SigningError,
    SigningKey,
    Verifier,
    WrongSignerError,
    canonical_bytes,
    public_key_pem,
)

KEY1 = SigningKey.generate("controller1")
KEY2 = SigningKey.generate("controller2")
VERIFIER = Verifier({"controller1": KEY1.public, "controller2": KEY2.public})


def received(c: PumpCommand) -> PumpCommand:
    """`c` as the pump gets it: encoded, sent, decoded and validated."""
    msg = decode(encode(c), PumpCommand)
    assert isinstance(msg, PumpCommand)
    return msg


def command(**over) -> PumpCommand:
    fields: dict = dict(source="controller1", seq=7, stamp_us=1_700_000_000_000_000, controller_id="controller1",
                        t_s=12.5, step=-1, action="rate", rate_ml_per_h=123.456, bolus_ml=0.0, ttl_s=5.0)
    fields.update(over)
    return PumpCommand(**fields)


def test_round_trip_over_the_wire_verifies():
    signed = KEY1.sign(command())
    assert signed.signature and VERIFIER.verify(signed) is None
    got = received(signed)  # what the pump acts on: re-encoded, the same bytes
    assert VERIFIER.verify(got) is None
    assert canonical_bytes(got) == canonical_bytes(command())


def test_signature_is_not_part_of_what_it_signs():
    signed = KEY1.sign(command())
    assert canonical_bytes(signed) == encode(msgspec.structs.replace(signed, signature=""))
    assert KEY1.sign(signed).signature == signed.signature  # Ed25519 is deterministic


TAMPER = {
    "source": "controller2", "seq": 8, "stamp_us": 1_700_000_000_000_001, "controller_id": "controller2",
    "t_s": 12.6, "step": 3, "action": "bolus", "rate_ml_per_h": 1200.0, "bolus_ml": 5.0, "ttl_s": 3600.0,
}


@pytest.mark.parametrize("name", sorted(TAMPER))
def test_tampering_with_any_field_is_refused(name):
    assert set(TAMPER) | {"signature", "schema"} >= set(PumpCommand.__struct_fields__) | {"schema"}  # every field
    signed = KEY1.sign(command())
    forged = msgspec.structs.replace(signed, **{name: TAMPER[name]})
    why = VERIFIER.verify(forged)
    assert why is not None and "signature" in why


@settings(max_examples=200, deadline=None)
@given(seq=st.integers(0, (1 << 53) - 1), rate=st.floats(0.0, 100000.0), stamp=st.integers(0, (1 << 53) - 1),
       new_rate=st.floats(0.0, 100000.0))
def test_property_a_changed_rate_never_verifies(seq, rate, stamp, new_rate):
    signed = KEY1.sign(command(seq=seq, rate_ml_per_h=rate, stamp_us=stamp))
    assert VERIFIER.verify(received(signed)) is None
    forged = msgspec.structs.replace(signed, rate_ml_per_h=new_rate)
    assert (VERIFIER.verify(forged) is None) == (new_rate == rate)


def test_a_flipped_signature_bit_is_refused():
    signed = KEY1.sign(command())
    raw = bytearray(base64.b64decode(signed.signature))
    raw[10] ^= 0x01
    forged = msgspec.structs.replace(signed, signature=base64.b64encode(bytes(raw)).decode())
    assert "bad signature" in (VERIFIER.verify(forged) or "")


def test_wrong_key_unknown_id_and_missing_signature_are_refused():
    # another controller's key signing in controller1's name: the key refuses, and a forged one fails
    with pytest.raises(WrongSignerError):
        KEY2.sign(command())
    forged = msgspec.structs.replace(command(), signature=KEY2.sign(command(controller_id="controller2")).signature)
    assert "bad signature" in (VERIFIER.verify(forged) or "")
    intruder = SigningKey.generate("intruder")
    assert "unknown controller id 'intruder'" in (VERIFIER.verify(intruder.sign(command(controller_id="intruder"))) or "")
    impostor = SigningKey.generate("controller1")  # a key of the right name that the pump was never given
    assert "bad signature" in (VERIFIER.verify(impostor.sign(command())) or "")
    assert VERIFIER.verify(command()) == "command not signed"
    assert "malformed" in (VERIFIER.verify(command(signature="abcd")) or "")
    assert "malformed" in (VERIFIER.verify(command(signature="!" * 88)) or "")


def test_key_files_round_trip_and_private_key_is_0600(tmp_path):
    priv, pub = KEY1.save_pair(tmp_path / "keys")
    assert priv.name == "controller1.key" and pub.name == "controller1.pub"
    assert stat.S_IMODE(priv.stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "keys").stat().st_mode) == 0o700
    loaded = SigningKey.load(priv)
    assert loaded.controller_id == "controller1"
    verifier = Verifier.load_dir(tmp_path / "keys")
    assert verifier.controllers == ("controller1",)
    assert verifier.verify(loaded.sign(command())) is None
    assert VERIFIER.verify(loaded.sign(command())) is None  # the same key as before it was saved


def test_raw_public_key_file_is_accepted(tmp_path):
    from cryptography.hazmat.primitives import serialization
    raw = KEY2.public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    (tmp_path / "controller2.pub").write_bytes(raw)
    (tmp_path / "controller1.pub").write_bytes(public_key_pem(KEY1.public))
    (tmp_path / "README").write_text("not a key")
    v = Verifier.load_dir(tmp_path)
    assert v.controllers == ("controller1", "controller2")
    assert v.verify(KEY2.sign(command(controller_id="controller2"))) is None


def test_bad_key_files_are_refused_with_mcps_errors(tmp_path):
    priv, _ = KEY1.save_pair(tmp_path)
    with pytest.raises(KeyFileError, match="exists already"):
        KEY1.save_pair(tmp_path)  # never overwrites a key
    os.chmod(priv, 0o644)
    with pytest.raises(KeyFileError, match="chmod 600"):
        SigningKey.load(priv)
    with pytest.raises(KeyFileError, match="belongs in controller1.key"):
        KEY1.save(tmp_path / "controller2.key")
    (tmp_path / "bad.pub").write_bytes(b"-----BEGIN PUBLIC KEY-----\nnope\n-----END PUBLIC KEY-----\n")
    with pytest.raises(KeyFileError, match="bad.pub"):
        Verifier.load_dir(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(KeyFileError, match="trust no controller"):
        Verifier.load_dir(tmp_path / "empty")
    bad_id = tmp_path / "no spaces.key"
    bad_id.write_bytes(b"x")
    os.chmod(bad_id, 0o600)
    with pytest.raises(KeyFileError, match="controller id"):
        SigningKey.load(bad_id)
    with pytest.raises(KeyFileError, match="No such file"):
        SigningKey.load(tmp_path / "missing.key")
    for cls in (KeyFileError, WrongSignerError):
        assert issubclass(cls, SigningError) and issubclass(cls, McpsError)


def test_mcps_keygen_writes_a_usable_pair(tmp_path):
    out = tmp_path / "keys"
    run = subprocess.run([sys.executable, "-m", "mcps", "keygen", "--id", "controller1", "--out", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "controller1.key" in run.stdout and "controller1.pub" in run.stdout
    key = SigningKey.load(out / "controller1.key")
    assert Verifier.load_dir(out).verify(key.sign(command(stamp_us=now_us()))) is None
    again = subprocess.run([sys.executable, "-m", "mcps", "keygen", "--id", "controller1", "--out", str(out)],
                           capture_output=True, text=True, timeout=120)
    assert again.returncode != 0 and "exists already" in again.stdout + again.stderr
    assert SigningKey.load(out / "controller1.key").public.public_bytes_raw() == key.public.public_bytes_raw()


def test_keygen_refuses_a_bad_id(tmp_path):
    run = subprocess.run([sys.executable, "-m", "mcps", "keygen", "--id", "bad id", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode != 0 and "controller id" in run.stdout + run.stderr
    assert not any(Path(tmp_path).iterdir())
