"""Who sent a pump command: Ed25519 signatures (RFC 8032) over the whole command.

A controller signs every `PumpCommand` it sends with its own private key; the pump verifies it against
the public keys it was provisioned with, one per controller id. A command carrying a controller id
therefore proves it came from the holder of that id's key, so another party on the network can no
longer claim the lease holder's identity (and its lease, sequence numbers or `release`).

What is signed: the canonical bytes of the command, i.e. `messages.encode` of the command with its
`signature` field empty. Every other field is covered (schema tag, source, seq, stamp, controller id,
step, action, rate, bolus, ttl), so changing any of them invalidates the signature. msgspec's JSON
encoding is deterministic (fixed field order, shortest round-trip floats), so the pump re-encodes the
command it decoded and gets the bytes the controller signed.

Provisioning: a key directory holds `<controller_id>.pub` (PEM SubjectPublicKeyInfo, or the raw
32-byte key) for every controller the pump should trust; each controller keeps its
`<controller_id>.key` (PEM PKCS#8, unencrypted, file mode 0600). `mcps keygen --id ID --out DIR`
writes both.

What a signature does not do: it does not stop a replay of a genuine command. The pump's gate does:
a sequence number must be after the last one accepted from that controller, and a command older than
its time-to-live (on the sim clock: for another step) is stale.
"""
from __future__ import annotations

import base64
import binascii
import os
import re
import stat
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import msgspec
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from mcps.core.errors import McpsError
from mcps.core.messages import PumpCommand, encode

PRIVATE_SUFFIX = ".key"
PUBLIC_SUFFIX = ".pub"
SIGNATURE_BYTES = 64
SIGNATURE_CHARS = 88  # base64 of 64 bytes, padded
RAW_KEY_BYTES = 32
_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")  # the messages' Id (and a key segment)


class SigningError(McpsError):
    """A key or signature problem of anesthesia-mcps."""


class KeyFileError(SigningError, ValueError):
    """A key file that cannot be used: unreadable, malformed, wrongly named or too open."""

    def __init__(self, path: Path | str, problem: str) -> None:
        self.path, self.problem = Path(path), problem
        super().__init__(f"key file {self.path}: {problem}")


class WrongSignerError(SigningError, ValueError):
    """A command whose controller id is not the one this key signs for."""

    def __init__(self, key_id: str, controller_id: str) -> None:
        self.key_id, self.controller_id = key_id, controller_id
        super().__init__(f"the key of {key_id!r} does not sign commands of controller {controller_id!r}")


def _check_id(controller_id: str, path: Path | str = "") -> str:
    if not _ID.fullmatch(controller_id or ""):
        problem = f"controller id {controller_id!r} must be 1-64 of A-Z a-z 0-9 _ . -"
        if path:
            raise KeyFileError(path, problem)
        raise SigningError(problem)
    return controller_id


def canonical_bytes(cmd: PumpCommand) -> bytes:
    """The bytes a signature covers: the command encoded with an empty signature."""
    return encode(msgspec.structs.replace(cmd, signature=""))


def _id_from(path: Path, suffix: str) -> str:
    if path.suffix != suffix:
        raise KeyFileError(path, f"expected a file named <controller_id>{suffix}")
    return _check_id(path.stem, path)


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as e:
        raise KeyFileError(path, e.strerror or str(e)) from None


def public_key_from_bytes(data: bytes, path: Path | str = "<bytes>") -> Ed25519PublicKey:
    """An Ed25519 public key from PEM (SubjectPublicKeyInfo) or the raw 32 bytes."""
    if len(data) == RAW_KEY_BYTES:
        return Ed25519PublicKey.from_public_bytes(data)
    try:
        key = serialization.load_pem_public_key(data)
    except ValueError:
        raise KeyFileError(path, f"neither a PEM public key nor {RAW_KEY_BYTES} raw bytes ({len(data)} bytes)") from None
    if not isinstance(key, Ed25519PublicKey):
        raise KeyFileError(path, f"a {type(key).__name__}, not an Ed25519 public key")
    return key


def public_key_pem(key: Ed25519PublicKey) -> bytes:
    return key.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)


def _write_new(path: Path, data: bytes, mode: int) -> None:
    """Create `path` with `mode` (never through an existing file, never readable by others meanwhile)."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    except FileExistsError:
        raise KeyFileError(path, "exists already (remove it first to replace the key)") from None
    except OSError as e:
        raise KeyFileError(path, e.strerror or str(e)) from None
    try:
        os.fchmod(fd, mode)  # whatever the umask
        os.write(fd, data)
    finally:
        os.close(fd)


@dataclass(frozen=True)
class SigningKey:
    """One controller's private key: signs that controller's commands, and only those."""

    controller_id: str
    private: Ed25519PrivateKey

    def __post_init__(self) -> None:
        _check_id(self.controller_id)

    @classmethod
    def generate(cls, controller_id: str) -> SigningKey:
        return cls(controller_id, Ed25519PrivateKey.generate())

    @classmethod
    def load(cls, path: Path | str) -> SigningKey:
        """`<controller_id>.key`: PEM PKCS#8 (or the raw 32-byte seed); refused if group or others may read it."""
        path = Path(path)
        controller_id = _id_from(path, PRIVATE_SUFFIX)
        try:
            mode = path.stat().st_mode
        except OSError as e:
            raise KeyFileError(path, e.strerror or str(e)) from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise KeyFileError(path, f"mode {stat.S_IMODE(mode):04o} lets others read it: chmod 600")
        data = _read(path)
        if len(data) == RAW_KEY_BYTES:
            return cls(controller_id, Ed25519PrivateKey.from_private_bytes(data))
        try:
            key = serialization.load_pem_private_key(data, password=None)
        except (ValueError, TypeError):
            raise KeyFileError(path, "not an unencrypted PEM private key") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise KeyFileError(path, f"a {type(key).__name__}, not an Ed25519 private key")
        return cls(controller_id, key)

    def save(self, path: Path | str) -> Path:
        """Write the private key (PEM PKCS#8, mode 0600) to `path`, which must be `<controller_id>.key`
        and must not exist."""
        path = Path(path)
        if _id_from(path, PRIVATE_SUFFIX) != self.controller_id:
            raise KeyFileError(path, f"the key of {self.controller_id!r} belongs in {self.controller_id}{PRIVATE_SUFFIX}")
        _write_new(path, self.private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                    serialization.NoEncryption()), 0o600)
        return path

    @property
    def public(self) -> Ed25519PublicKey:
        return self.private.public_key()

    def save_public(self, path: Path | str) -> Path:
        """Write the public key (PEM, mode 0644) to `path`, which must be `<controller_id>.pub` and must not exist."""
        path = Path(path)
        if _id_from(path, PUBLIC_SUFFIX) != self.controller_id:
            raise KeyFileError(path, f"the key of {self.controller_id!r} belongs in {self.controller_id}{PUBLIC_SUFFIX}")
        _write_new(path, public_key_pem(self.public), 0o644)
        return path

    def save_pair(self, directory: Path | str) -> tuple[Path, Path]:
        """`<dir>/<id>.key` and `<dir>/<id>.pub` (the directory is made, mode 0700, if missing)."""
        directory = Path(directory)
        try:
            directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as e:
            raise KeyFileError(directory, e.strerror or str(e)) from None
        priv, pub = directory / f"{self.controller_id}{PRIVATE_SUFFIX}", directory / f"{self.controller_id}{PUBLIC_SUFFIX}"
        if pub.exists():  # checked first, so a refusal leaves nothing half written
            raise KeyFileError(pub, "exists already (remove it first to replace the key)")
        self.save(priv)
        self.save_public(pub)
        return priv, pub

    def sign(self, cmd: PumpCommand) -> PumpCommand:
        """`cmd` with its signature (base64 of the 64-byte Ed25519 signature of its canonical bytes)."""
        if cmd.controller_id != self.controller_id:
            raise WrongSignerError(self.controller_id, cmd.controller_id)
        sig = self.private.sign(canonical_bytes(cmd))
        return msgspec.structs.replace(cmd, signature=base64.b64encode(sig).decode("ascii"))


@dataclass(frozen=True)
class Verifier:
    """The pump's trust: controller id -> public key. `verify` returns None for a genuine command, else
    the reason it is refused. The cheap checks (known id, a signature of the right length) come before
    the cryptographic one."""

    trusted: Mapping[str, Ed25519PublicKey]

    def __post_init__(self) -> None:
        for controller_id in self.trusted:
            _check_id(controller_id)

    @classmethod
    def load_dir(cls, directory: Path | str) -> Verifier:
        """Every `<controller_id>.pub` in `directory` (other files are ignored); at least one is needed."""
        directory = Path(directory)
        if not directory.is_dir():
            raise KeyFileError(directory, "not a directory of <controller_id>.pub files")
        trusted = {_id_from(p, PUBLIC_SUFFIX): public_key_from_bytes(_read(p), p)
                   for p in sorted(directory.glob(f"*{PUBLIC_SUFFIX}"))}
        if not trusted:
            raise KeyFileError(directory, f"no <controller_id>{PUBLIC_SUFFIX} file: the pump would trust no controller")
        return cls(trusted)

    def verify(self, cmd: PumpCommand) -> str | None:
        key = self.trusted.get(cmd.controller_id)
        if key is None:
            return f"unknown controller id {cmd.controller_id!r}: no public key provisioned"
        if not cmd.signature:
            return "command not signed"
        if len(cmd.signature) != SIGNATURE_CHARS:
            return "bad signature (malformed)"
        try:
            sig = base64.b64decode(cmd.signature, validate=True)
        except (binascii.Error, ValueError):
            return "bad signature (malformed)"
        try:
            key.verify(sig, canonical_bytes(cmd))
        except InvalidSignature:
            return f"bad signature: not signed by controller {cmd.controller_id!r}'s key, or altered"
        return None

    @property
    def controllers(self) -> tuple[str, ...]:
        return tuple(sorted(self.trusted))
