"""The command line explains itself: every option of every `mcps` command has help and shows its default, and
what a command prints through a pipe is never wrapped (a printed path can be copied as it is)."""
from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import typer
from typer.core import TyperGroup, TyperOption

from devices.monitor.model import disturbance_by_name
from mcps.app.cli import app

MCPS = [sys.executable, "-m", "mcps"]
DISTURBANCES = ("none", "step", "struys", "struys-repeat")


def _commands(cmd: Any = None, path: tuple[str, ...] = ()) -> Iterator[tuple[str, Any]]:
    """(`mcps ...` name, click command) of every command and group (`mcps` itself, `mcps check`), walked."""
    cmd = typer.main.get_command(app) if cmd is None else cmd
    yield " ".join(path), cmd
    if isinstance(cmd, TyperGroup):
        for name, sub in sorted(cmd.commands.items()):
            yield from _commands(sub, (*path, name))


def _options() -> Iterator[tuple[str, Any, Any]]:
    for name, cmd in _commands():
        ctx = cmd.make_context(name or "mcps", [], resilient_parsing=True)
        for p in cmd.params:
            if isinstance(p, TyperOption) and p.name != "help":
                yield " ".join(("mcps", *name.split(), p.opts[0])), p, ctx


def test_the_walk_finds_every_command_and_their_options():
    names = {n for n, _ in _commands()}
    assert {"up", "patient", "monitor", "pump", "controller", "cmd", "record", "replay", "info", "report",
            "simulate", "figures", "view", "check device", "check pump"} <= names
    assert len(list(_options())) > 100


def test_every_option_has_help():
    missing = [where for where, p, _ in _options() if not (p.help or "").strip()]
    assert missing == []


def test_every_option_shows_its_default():
    """`[default: X]` in the help (typer shows it for every default but None and an off flag), or the help names
    the default in words (`default: ...`, `off by default`). Exempt: required options, and on/off flags that are
    off unless given."""
    silent = []
    for where, p, ctx in _options():
        if p.required or (p.is_flag and not p.secondary_opts and p.default is False):
            continue
        record = p.get_help_record(ctx)
        text = record[1] if record else ""
        if "default" not in text.lower():
            silent.append(f"{where}: {text!r}")
    assert silent == []


def test_every_disturbance_option_lists_every_profile():
    for name in DISTURBANCES:
        assert disturbance_by_name(name).name == name
    helps = {where: p.help for where, p, _ in _options() if p.opts[0] == "--disturbance"}
    assert len(helps) >= 2  # mcps up and the process that adds the stimulation at least
    for where, text in helps.items():
        assert all(re.search(rf"\b{re.escape(n)}\b", text) for n in DISTURBANCES), (where, text)


def test_noise_seed_says_noise_is_off_by_default():
    """A --noise-seed without a default (mcps up, simulate, monitor) says that without it there is no noise."""
    seeds = [(where, p) for where, p, _ in _options() if p.opts[0] == "--noise-seed" and p.default is None]
    assert len(seeds) >= 2
    for where, p in seeds:
        assert re.search(r"no noise|noise is off|off by default", p.help.lower()), (where, p.help)


@pytest.fixture(scope="module")
def long_path_recording(tmp_path_factory) -> Path:
    """A real recording (mcps up, one minute) under a path far wider than any terminal."""
    deep = tmp_path_factory.mktemp("pipe") / ("a-folder-with-a-long-name-" * 4) / ("and-another-one-" * 5)
    deep.mkdir(parents=True)
    r = subprocess.run([*MCPS, "up", "--duration-min", "1", "--out", str(deep)], capture_output=True, text=True,
                       timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    (path,) = deep.glob("*/session.mcap")
    assert len(str(path)) > 200
    _assert_on_one_line(r.stdout, str(path), "mcps up")
    return path


def _assert_on_one_line(out: str, path: str, what: str) -> None:
    lines = [ln for ln in out.splitlines() if path in ln]
    assert lines, f"{what} did not print {path} whole on one line:\n{out}"


def test_paths_printed_through_a_pipe_stay_on_one_line(long_path_recording):
    path = str(long_path_recording)
    for args in (["info", path], ["report", path, "-o", path + ".html"]):
        r = subprocess.run([*MCPS, *args], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        _assert_on_one_line(r.stdout, path, f"mcps {args[0]}")


def test_every_rich_console_of_the_commands_is_the_one_helper():
    """cli_options.console() is where a console is made (so no command wraps off a terminal)."""
    root = Path(__file__).resolve().parent.parent
    makers = [f"{p.relative_to(root)}:{i}" for d in ("mcps", "recorder", "devices", "controller")
              for p in sorted((root / d).rglob("*.py")) if p.name != "cli_options.py"
              for i, line in enumerate(p.read_text().splitlines(), start=1) if re.search(r"\bConsole\(", line)]
    assert makers == []


def test_a_light_command_runs_without_the_heavy_modules_and_is_the_whole_groups_own():
    from mcps.app.cli import COMMAND_MODULES, LIGHT_COMMANDS, build, requested
    assert requested(["--cpus", "0", "cmd", "pause"]) == "cmd" and requested(["--help"]) is None
    whole = {c.name: c.callback for c in app.registered_commands}
    for name, module in LIGHT_COMMANDS.items():
        alone = {c.name: c.callback for c in build((module,)).registered_commands}
        assert module in COMMAND_MODULES and alone == {name: whole[name]}  # the same function, nothing else
    # run as `mcps cmd`: it answers (here, a usage error) with none of the numerical or device modules imported
    probe = ("import sys; sys.argv = ['mcps', 'cmd', 'bogus']\nfrom mcps.app.cli import main\ntry:\n    main()\n"
             "except SystemExit as e:\n    print(e.code, sorted(m for m in ('numba', 'scipy', 'controller', "
             "'devices', 'recorder') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert out.stdout.split() == ["2", "[]"], out.stdout + out.stderr
    assert "unknown action 'bogus'" in out.stderr
