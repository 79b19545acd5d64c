"""`mcps keygen`: provision a controller's command-signing key pair (mcps.core.signing).

Writes `<out>/<id>.key` (the controller's private key, PEM PKCS#8, mode 0600; it stays with that
controller) and `<out>/<id>.pub` (its public key, PEM; copy it into every pump's key directory).
Never overwrites an existing key.
"""
from __future__ import annotations

from pathlib import Path

import typer

from mcps.core.signing import SigningKey


def keygen(
    controller_id: str = typer.Option(..., "--id", help="The controller id the key signs for (as in `mcps controller --id`)."),
    out: Path = typer.Option(Path("keys"), "--out", help="Directory for <id>.key and <id>.pub (made, mode 0700, if missing)."),
) -> None:
    """Make a controller's Ed25519 command-signing key pair: <id>.key (private, 0600) and <id>.pub."""
    priv, pub = SigningKey.generate(controller_id).save_pair(out)  # SigningError (an McpsError) on any problem
    typer.echo(f"private key {priv} (mode 0600: keep it with controller {controller_id})")
    typer.echo(f"public key  {pub} (copy it into each pump's key directory)")


COMMANDS = {"keygen": keygen}
