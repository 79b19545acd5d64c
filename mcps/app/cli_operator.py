"""`mcps cmd`, the operator's command: a module of light imports only (no numba, scipy or controller), so
that `mcps cmd` starts in a fraction of a second (mcps.app.cli registers it alone when it is the one run)."""
from __future__ import annotations

from typing import Optional

import typer

from mcps.app.cli_options import RoomOpt, zenoh_options
from mcps.core.net import ZenohOptions


@zenoh_options
def cmd(
    action: str = typer.Argument(..., help="set-target-bis VALUE | set-target-ce VALUE | bolus MG | pause | resume | "
                                           "switch-algorithm NAME | ack-alarm ID | fault KIND/ID FAULT on|off"),
    args: Optional[list[str]] = typer.Argument(None),
    room: str = RoomOpt, dev_id: Optional[str] = typer.Option(None, "--id", help="Operator id (default: the "
                                                                "signing key's id, else operator1)."),
    signing_key: str = typer.Option("", "--signing-key", help="<id>.key file: sign the command (a controller "
                                    "started with --keys obeys only signed commands of its operators).",
                                    show_default="none: unsigned"),
    *, net: ZenohOptions,
) -> None:
    """The anaesthetist's hand: send one operator command to the room's controller."""
    from mcps.app.operator import send
    send(action, list(args or []), room, dev_id, net, signing_key=signing_key)


COMMANDS = {"cmd": cmd}
