"""The `mcps` command line: one program, one subcommand per job."""
from __future__ import annotations

import typer

app = typer.Typer(no_args_is_help=True, add_completion=False,
                  help="anesthesia-mcps: closed-loop propofol anaesthesia on Zenoh, recorded to MCAP, viewed in Rerun.")


def _register() -> None:
    # Each module adds its subcommands to `app`.
    from mcps import cli_net, cli_rec, cli_sim, cli_view  # noqa: F401


_register()

if __name__ == "__main__":
    app()
