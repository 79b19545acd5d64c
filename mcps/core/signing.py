"""Who sent a message that steers the pump: Ed25519 signatures (RFC 8032) over the whole message.

Four messages carry a `signature` and an identity field, and one `sign` / `verify` path serves them
all (`IDENTITY`):

- `PumpCommand` (identity: `controller_id`): a controller signs every command; the pump verifies it
  against the keys it was provisioned with, so nobody else can claim the lease holder's identity (and
  its lease, sequence numbers or `release`).
- `ControllerState` (identity: `source`): the active controller signs the states that carry its
  internal model (wall clock); a keyed standby imports a state only if it verifies as the lease
  holder's.
- `OperatorCommand` (identity: `source`): `mcps cmd --signing-key` signs it; a keyed controller obeys
  it only if it verifies as one of its configured operators.
- `BisMeasurement` (identity: `source`): a monitor started with `--signing-key` signs every measurement;
  a keyed controller holding its bound monitor's key acts on a sample only if it verifies as that
  monitor's.

What is signed: the canonical bytes of the message, i.e. `messages.encode` of it with its `signature`
field empty. Every other field is covered (schema tag, source, seq, stamp and the payload), so
changing any of them invalidates the signature. msgspec's JSON encoding is deterministic (fixed field
order, shortest round-trip floats, objects in the order decoded), so a receiver re-encodes the message
it decoded and gets the bytes that were signed.

Provisioning: a key directory holds `<id>.pub` (PEM SubjectPublicKeyInfo, or the raw 32-byte key) for
every identity a receiver should trust; each controller or operator keeps its `<id>.key` (PEM PKCS#8,
unencrypted, file mode 0600). `mcps keygen --id ID --out DIR` writes both. A directory is one trust
decision: give a pump only controllers' keys (an operator's key there would let the operator command the
pump as a controller of that name), a controller its peers' and its operators' keys (an operator command
is then still refused unless its source is a configured operator id).

What a signature does not do: it does not stop a replay of a genuine message. The pump's gate does for
commands (a sequence number must be after the last one accepted from that controller, and a command
older than its time-to-live is stale); a replayed state or operator command is a genuine one sent again.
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
from typing import TypeVar

import msgspec
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from mcps.core.errors import McpsError
from mcps.core.messages import BisMeasurement, ControllerState, OperatorCommand, PumpCommand, encode

PRIVATE_SUFFIX = ".key"
PUBLIC_SUFFIX = ".pub"
SIGNATURE_BYTES = 64
SIGNATURE_CHARS = 88  # base64 of 64 bytes, padded
RAW_KEY_BYTES = 32
_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")  # the messages' Id (and a key segment)
S = TypeVar("S", PumpCommand, ControllerState, OperatorCommand, BisMeasurement)


class SigningError(McpsError):
    """A key or signature problem of anesthesia-mcps."""


class KeyFileError(SigningError, ValueError):
    """A key file that cannot be used: unreadable, malformed, wrongly named or too open."""

    def __init__(self, path: Path | str, problem: str) -> None:
        self.path, self.problem = Path(path), problem
        super().__init__(f"key file {self.path}: {problem}")


class WrongSignerError(SigningError, ValueError):
    """A message whose identity is not the one this key signs for."""

    def __init__(self, key_id: str, identity: str, what: str = "commands of controller") -> None:
        self.key_id, self.identity = key_id, identity
        super().__init__(f"the key of {key_id!r} does not sign {what} {identity!r}")


class UnsignableError(SigningError, TypeError):
    """A message type that carries no signature."""

    def __init__(self, msg_type: type) -> None:
        super().__init__(f"{msg_type.__name__} is not signed (signed: {', '.join(t.__name__ for t in IDENTITY)})")


Signable = PumpCommand | ControllerState | OperatorCommand | BisMeasurement


@dataclass(frozen=True)
class Identity:
    """Where a signed message names its signer, and how refusals speak of it."""

    field: str  # the identity field
    role: str  # who holds such keys: "controller id" / "source"
    noun: str  # the message, in refusals: "command not signed"
    of: str  # "commands of controller" (WrongSignerError)


IDENTITY: dict[type, Identity] = {
    PumpCommand: Identity("controller_id", "controller id", "command", "commands of controller"),
    ControllerState: Identity("source", "source", "controller state", "states of"),
    OperatorCommand: Identity("source", "source", "operator command", "operator commands of"),
    BisMeasurement: Identity("source", "source", "BIS measurement", "measurements of"),
}


def _identity(msg: Signable) -> tuple[Identity, str]:
    ident = IDENTITY.get(type(msg))
    if ident is None:
        raise UnsignableError(type(msg))
    return ident, getattr(msg, ident.field)


def identity(msg: Signable) -> str:
    """The id a signed message claims to come from (its `IDENTITY` field)."""
    return _identity(msg)[1]


def _check_id(key_id: str, path: Path | str = "") -> str:
    if not _ID.fullmatch(key_id or ""):
        problem = f"controller id {key_id!r} must be 1-64 of A-Z a-z 0-9 _ . -"  # (also an operator's)
        if path:
            raise KeyFileError(path, problem)
        raise SigningError(problem)
    return key_id


def canonical_bytes(msg: Signable) -> bytes:
    """The bytes a signature covers: the message encoded with an empty signature."""
    return encode(msgspec.structs.replace(msg, signature=""))


def _id_from(path: Path, suffix: str) -> str:
    if path.suffix != suffix:
        raise KeyFileError(path, f"expected a file named <id>{suffix}")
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
    """One identity's private key (a controller's or an operator's): signs that identity's messages, and
    only those."""

    key_id: str
    private: Ed25519PrivateKey

    def __post_init__(self) -> None:
        _check_id(self.key_id)

    @property
    def controller_id(self) -> str:
        """The id the key signs for (the name from when only controllers signed)."""
        return self.key_id

    @classmethod
    def generate(cls, key_id: str) -> SigningKey:
        return cls(key_id, Ed25519PrivateKey.generate())

    @classmethod
    def load(cls, path: Path | str) -> SigningKey:
        """`<id>.key`: PEM PKCS#8 (or the raw 32-byte seed); refused if group or others may read it."""
        path = Path(path)
        key_id = _id_from(path, PRIVATE_SUFFIX)
        try:
            mode = path.stat().st_mode
        except OSError as e:
            raise KeyFileError(path, e.strerror or str(e)) from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise KeyFileError(path, f"mode {stat.S_IMODE(mode):04o} lets others read it: chmod 600")
        data = _read(path)
        if len(data) == RAW_KEY_BYTES:
            return cls(key_id, Ed25519PrivateKey.from_private_bytes(data))
        try:
            key = serialization.load_pem_private_key(data, password=None)
        except (ValueError, TypeError):
            raise KeyFileError(path, "not an unencrypted PEM private key") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise KeyFileError(path, f"a {type(key).__name__}, not an Ed25519 private key")
        return cls(key_id, key)

    def save(self, path: Path | str) -> Path:
        """Write the private key (PEM PKCS#8, mode 0600) to `path`, which must be `<id>.key`
        and must not exist."""
        path = Path(path)
        if _id_from(path, PRIVATE_SUFFIX) != self.key_id:
            raise KeyFileError(path, f"the key of {self.key_id!r} belongs in {self.key_id}{PRIVATE_SUFFIX}")
        _write_new(path, self.private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                    serialization.NoEncryption()), 0o600)
        return path

    @property
    def public(self) -> Ed25519PublicKey:
        return self.private.public_key()

    def save_public(self, path: Path | str) -> Path:
        """Write the public key (PEM, mode 0644) to `path`, which must be `<id>.pub` and must not exist."""
        path = Path(path)
        if _id_from(path, PUBLIC_SUFFIX) != self.key_id:
            raise KeyFileError(path, f"the key of {self.key_id!r} belongs in {self.key_id}{PUBLIC_SUFFIX}")
        _write_new(path, public_key_pem(self.public), 0o644)
        return path

    def save_pair(self, directory: Path | str) -> tuple[Path, Path]:
        """`<dir>/<id>.key` and `<dir>/<id>.pub` (the directory is made, mode 0700, if missing)."""
        directory = Path(directory)
        try:
            directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as e:
            raise KeyFileError(directory, e.strerror or str(e)) from None
        priv, pub = directory / f"{self.key_id}{PRIVATE_SUFFIX}", directory / f"{self.key_id}{PUBLIC_SUFFIX}"
        if pub.exists():  # checked first, so a refusal leaves nothing half written
            raise KeyFileError(pub, "exists already (remove it first to replace the key)")
        self.save(priv)
        self.save_public(pub)
        return priv, pub

    def sign(self, msg: S) -> S:
        """`msg` with its signature (base64 of the 64-byte Ed25519 signature of its canonical bytes)."""
        ident, who = _identity(msg)
        if who != self.key_id:
            raise WrongSignerError(self.key_id, who, ident.of)
        sig = self.private.sign(canonical_bytes(msg))
        return msgspec.structs.replace(msg, signature=base64.b64encode(sig).decode("ascii"))


@dataclass(frozen=True)
class Verifier:
    """A receiver's trust: id -> public key (a pump's: its controllers; a controller's: its peers and
    operators). `verify` returns None for a genuine message, else the reason it is refused. The cheap
    checks (known id, a signature of the right length) come before the cryptographic one."""

    trusted: Mapping[str, Ed25519PublicKey]

    def __post_init__(self) -> None:
        for key_id in self.trusted:
            _check_id(key_id)

    @classmethod
    def load_dir(cls, directory: Path | str) -> Verifier:
        """Every `<id>.pub` in `directory` (other files are ignored); at least one is needed."""
        directory = Path(directory)
        if not directory.is_dir():
            raise KeyFileError(directory, "not a directory of <id>.pub files")
        trusted = {_id_from(p, PUBLIC_SUFFIX): public_key_from_bytes(_read(p), p)
                   for p in sorted(directory.glob(f"*{PUBLIC_SUFFIX}"))}
        if not trusted:
            raise KeyFileError(directory, f"no <id>{PUBLIC_SUFFIX} file: it would trust no controller or operator")
        return cls(trusted)

    def verify(self, msg: Signable) -> str | None:
        ident, who = _identity(msg)
        key = self.trusted.get(who)
        if key is None:
            return f"unknown {ident.role} {who!r}: no public key provisioned"
        if not msg.signature:
            return f"{ident.noun} not signed"
        if len(msg.signature) != SIGNATURE_CHARS:
            return "bad signature (malformed)"
        try:
            sig = base64.b64decode(msg.signature, validate=True)
        except (binascii.Error, ValueError):
            return "bad signature (malformed)"
        try:
            key.verify(sig, canonical_bytes(msg))
        except InvalidSignature:
            return f"bad signature: not signed by {who!r}'s key, or altered"
        return None

    @property
    def ids(self) -> tuple[str, ...]:
        """Every trusted id, sorted."""
        return tuple(sorted(self.trusted))

    @property
    def controllers(self) -> tuple[str, ...]:
        """The trusted ids (a pump's directory holds only controllers')."""
        return self.ids
