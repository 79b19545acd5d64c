"""`mcps keygen`: provision a signing key pair for a controller or an operator (mcps.core.signing).

Writes `<out>/<id>.key` (the private key, PEM PKCS#8, mode 0600; it stays with that controller or
operator) and `<out>/<id>.pub` (its public key, PEM). Where the public key goes is the trust decision:
a controller's into every pump's key directory (`mcps pump --keys`) and into its peer controllers'
(`mcps controller --keys`, so a standby imports its states); an operator's into the controllers' only
(never a pump's). Never overwrites an existing key.
"""
from __future__ import annotations

from pathlib import Path

import typer

from mcps.core.signing import SigningKey


def keygen(
    key_id: str = typer.Option(..., "--id", help="The id the key signs for: a controller's (`mcps controller --id`) "
                               "or an operator's (`mcps cmd --id`, `mcps controller --operator`)."),
    out: Path = typer.Option(Path("keys"), "--out", help="Directory for <id>.key and <id>.pub (made, mode 0700, if missing)."),
) -> None:
    """Make an Ed25519 signing key pair for a controller or an operator: <id>.key (private, 0600) and <id>.pub."""
    priv, pub = SigningKey.generate(key_id).save_pair(out)  # SigningError (an McpsError) on any problem
    typer.echo(f"private key {priv} (mode 0600: keep it with {key_id})")
    typer.echo(f"public key  {pub} (copy it into the key directory of each device that should trust {key_id}: "
               "pumps for a controller, controllers for an operator or a peer controller)")


COMMANDS = {"keygen": keygen}
