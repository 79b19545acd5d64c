"""The `mcps` command line: one program, one subcommand per job.

The subcommands live in cli_net (devices, controller, router, schemas), cli_operator (`mcps cmd`), up
(`mcps up`), cli_rec (recordings), cli_sim (in-process) and cli_view (Rerun); this module registers them. A project
error (`McpsError`) ends any command with `error: <its message>` and exit code 2, as typer's own usage
errors do; anything else is a bug and shows its traceback.

`main` is the program: a light command (`LIGHT_COMMANDS`, today `mcps cmd`) is registered alone when it is
the one run, so it starts without importing the devices, controllers and their numba kernels (measured:
`mcps cmd --help` 0.78 s, `mcps --help` 3.51 s). `app`, the whole command group, is built when first asked for (tests, docs).
"""
from __future__ import annotations

import importlib
import os
import sys
from typing import Any, Optional

import typer
from typer.core import TyperGroup

from mcps.app.cli_options import parse_cpus
from mcps.core.errors import McpsError
from mcps.core.procs import watch_parent


class McpsGroup(TyperGroup):
    """The command group: a command that raises McpsError ends with its message and exit code 2."""

    def invoke(self, ctx: Any) -> Any:  # typer's (vendored) click Context
        try:
            return super().invoke(ctx)
        except McpsError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None


HELP = "anesthesia-mcps: closed-loop propofol anaesthesia on Zenoh, recorded to MCAP, viewed in Rerun."
COMMAND_MODULES = ("cli_net", "cli_operator", "up", "cli_rec", "cli_sim", "cli_trial", "cli_view", "keys_cli",
                   "sdc.cli")  # of mcps.app, each listing its commands in COMMANDS (name -> function)
LIGHT_COMMANDS = {"cmd": "cli_operator"}  # commands of modules with light imports: registered alone when run


def pin_process(cpus: set[int]) -> None:
    """Run every thread of this process on `cpus` (the threads started later inherit it)."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cpus)
        except ProcessLookupError:  # a thread that has just ended
            pass


def main_options(cpus: Optional[str] = typer.Option(
        None, "--cpus", help="Run this process (all its threads) on these CPUs only, e.g. 1 or 0-1 (Linux).",
        show_default="every CPU it may use")) -> None:
    """anesthesia-mcps: closed-loop propofol anaesthesia on Zenoh, recorded to MCAP, viewed in Rerun."""
    watch_parent()  # started by mcps up or a test: never outlive it (mcps.core.procs)
    if cpus is None:
        return
    try:
        pin_process(parse_cpus(cpus))  # before any session opens: Zenoh's threads inherit it
    except (ValueError, OSError, AttributeError) as e:
        raise typer.BadParameter(f"cannot run on CPUs {cpus!r}: {e}") from None


def build(modules: tuple[str, ...] = COMMAND_MODULES) -> typer.Typer:
    """The command group with the commands of `modules` (sdc11073, the [sdc] extra, is imported only when the
    bridge runs), and `mcps check device|pump` (the conformance kit) with the whole group."""
    group = typer.Typer(cls=McpsGroup, no_args_is_help=True, add_completion=False, help=HELP)
    group.callback()(main_options)
    for name in modules:
        for command_name, command in importlib.import_module(f"mcps.app.{name}").COMMANDS.items():
            group.command(command_name)(command)
    if modules == COMMAND_MODULES:
        from mcps.app import check
        group.add_typer(check.app, name="check")
    return group


def requested(argv: list[str]) -> str | None:
    """The command named on a command line (`argv` without the program), None if none is."""
    rest = iter(argv)
    for arg in rest:
        if arg == "--cpus":
            next(rest, None)  # its value
        elif not arg.startswith("-"):
            return arg
    return None


def main() -> None:
    """The `mcps` program."""
    light = LIGHT_COMMANDS.get(requested(sys.argv[1:]) or "")
    build((light,) if light else COMMAND_MODULES)(prog_name="mcps")


_app: typer.Typer | None = None


def __getattr__(name: str) -> Any:
    """`app`: the whole command group, built at the first use (PEP 562), not at every import."""
    global _app
    if name != "app":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    if _app is None:
        _app = build()
    return _app


if __name__ == "__main__":
    main()
