"""The `mcps` command line: one program, one subcommand per job."""
from __future__ import annotations

import os
from typing import Optional

import typer

app = typer.Typer(no_args_is_help=True, add_completion=False,
                  help="anesthesia-mcps: closed-loop propofol anaesthesia on Zenoh, recorded to MCAP, viewed in Rerun.")


def parse_cpus(text: str) -> set[int]:
    """'1', '0,2' or '0-3' -> a set of CPU numbers."""
    cpus: set[int] = set()
    bad = ValueError(f"CPU lists are numbers and ranges such as 1, 0,2 or 0-3, got {text!r}")
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            if int(hi or lo) < int(lo):
                raise bad
            cpus.update(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise bad from None
    if not cpus or min(cpus) < 0:
        raise bad
    available = os.sched_getaffinity(0)
    if not cpus <= available:
        raise ValueError(f"CPUs {sorted(cpus - available)} are not available here (this process may use "
                         f"{','.join(map(str, sorted(available)))})")
    return cpus


def pin_process(cpus: set[int]) -> None:
    """Run every thread of this process on `cpus` (the threads started later inherit it)."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cpus)
        except ProcessLookupError:  # a thread that has just ended
            pass


@app.callback()
def main(cpus: Optional[str] = typer.Option(
        None, "--cpus", help="Run this process (all its threads) on these CPUs only, e.g. 1 or 0-1 (Linux).")) -> None:
    """anesthesia-mcps: closed-loop propofol anaesthesia on Zenoh, recorded to MCAP, viewed in Rerun."""
    if cpus is None:
        return
    try:
        pin_process(parse_cpus(cpus))  # before any session opens: Zenoh's threads inherit it
    except (ValueError, OSError, AttributeError) as e:
        raise typer.BadParameter(f"cannot run on CPUs {cpus!r}: {e}") from None


def _register() -> None:
    # Each module adds its subcommands to `app`.
    from mcps.app import cli_net, cli_rec, cli_sim, cli_view  # noqa: F401


_register()

if __name__ == "__main__":
    app()
