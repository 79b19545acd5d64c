"""Shared helpers for the integration and system tests: real processes, real Zenoh, real files."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mcps.core.net import ZenohOptions


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, timeout_s: float = 20.0, what: str = "condition", interval_s: float = 0.02):
    """Poll `cond()` until truthy or the deadline; returns its value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def stop_groups(procs, timeout_s: float = 10.0) -> None:
    """SIGINT every still-running process group at once, wait, SIGKILL (and reap) stragglers."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
    for p in procs:
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


class Procs:
    """Device processes started with start_new_session=True and stopped with SIGINT to the group."""

    def __init__(self, tmp: Path, hub_port: int) -> None:
        self.tmp, self.hub_port = tmp, hub_port
        self.procs: dict[str, subprocess.Popen] = {}

    def net_args(self) -> list[str]:
        return ["--connect", f"tcp/127.0.0.1:{self.hub_port}", "--listen", "tcp/127.0.0.1:0"]

    def start(self, name: str, *args: str, net: list[str] | None = None) -> subprocess.Popen:
        """Start `python -m mcps ARGS`; `net` overrides the default (a peer of the test's hub)."""
        log = open(self.tmp / f"{name}.log", "ab")
        net_args = self.net_args() if net is None else net
        p = subprocess.Popen([sys.executable, "-m", "mcps", *args, *net_args], stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def kill9(self, name: str) -> None:
        p = self.procs[name]
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)

    def stop(self, name: str, timeout_s: float = 10.0) -> int:
        p = self.procs[name]
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
                raise AssertionError(f"{name} did not stop on SIGINT")
        return p.returncode

    def stop_all(self) -> None:
        for name in list(self.procs):
            try:
                self.stop(name)
            except (AssertionError, ProcessLookupError):
                pass


@pytest.fixture
def hub(tmp_path):
    """A Zenoh peer listening on a free loopback port that device processes connect to."""
    from mcps.core.net import open_session
    port = free_port()
    s = open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)))
    yield port, s
    s.close()


@pytest.fixture
def procs(tmp_path, hub):
    p = Procs(tmp_path, hub[0])
    yield p
    p.stop_all()
