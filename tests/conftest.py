"""Shared helpers for the integration and system tests: real processes, real Zenoh, real files.

Process hygiene: every process a test starts (through `Procs`, `popen` or `mcps up`'s runner) runs in
a session of its own and gets SIGTERM from Linux when the test process dies (mcps.core.procs), and a
SIGTERM to pytest itself becomes a KeyboardInterrupt, so pytest tears the fixtures down and their
finalizers stop every process group they started. At the end of the session whatever is still
registered here is stopped too.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

import pytest

from mcps.core.messages import Message, decode
from mcps.core.net import ZenohOptions
from mcps.core.procs import popen_guarded, reap_groups

T = TypeVar("T")

# every process started through this module and not yet reaped (stopped at the end of the session)
_LIVE: set[subprocess.Popen] = set()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(cond: Callable[[], T], timeout_s: float = 20.0, what: str = "condition", interval_s: float = 0.02) -> T:
    """Poll `cond()` until truthy or the deadline; returns its value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def popen(cmd: list[str], **kw: Any) -> subprocess.Popen:
    """subprocess.Popen in its own process group, dying with the test process, reaped at session end."""
    p = popen_guarded(cmd, **kw)
    _LIVE.add(p)
    return p


def stop_groups(procs: Iterable[subprocess.Popen], timeout_s: float = 10.0) -> None:
    """SIGINT every still-running process group at once, wait, SIGKILL (and reap) stragglers."""
    procs = list(procs)
    reap_groups(procs, signal.SIGINT, timeout_s)
    _LIVE.difference_update(procs)


class Procs:
    """Device processes started in a session of their own with the parent-death signal, stopped with
    SIGINT to the group."""

    def __init__(self, tmp: Path, hub_port: int) -> None:
        self.tmp, self.hub_port = tmp, hub_port
        self.procs: dict[str, subprocess.Popen] = {}

    def net_args(self) -> list[str]:
        # clients of the hub (a router): every message is routed by it, so no process depends on a direct link
        # that Zenoh's gossip may fail to make between two peers (PROTOCOL.md, Known limitations)
        return ["--mode", "client", "--connect", f"tcp/127.0.0.1:{self.hub_port}"]

    def start(self, name: str, *args: str, net: list[str] | None = None) -> subprocess.Popen:
        """Start `python -m mcps ARGS`; `net` overrides the default (`net_args`: a client of the test's hub)."""
        net_args = self.net_args() if net is None else net
        with open(self.tmp / f"{name}.log", "ab") as log:
            p = popen([sys.executable, "-m", "mcps", *args, *net_args], stdout=log, stderr=subprocess.STDOUT,
                      stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def kill9(self, name: str) -> None:
        p = self.procs[name]
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)
        _LIVE.discard(p)

    def stop(self, name: str, timeout_s: float = 10.0) -> int:
        """SIGINT to the process's group; a process that does not stop in time is killed and fails the test."""
        p = self.procs[name]
        stopped_in_time = p.poll() is not None
        if not stopped_in_time:
            code = reap_groups([p], signal.SIGINT, timeout_s)[0]
            stopped_in_time = code != -signal.SIGKILL
        else:
            reap_groups([p], signal.SIGINT, 0.0)  # anything its group left behind
        _LIVE.discard(p)
        if not stopped_in_time:
            raise AssertionError(f"{name} did not stop on SIGINT")
        return int(p.returncode)

    def stop_all(self) -> None:
        """Every group at once (SIGINT, then SIGKILL after 10 s): a finalizer that always completes."""
        stop_groups(self.procs.values())


M = TypeVar("M", bound=Message)


class Inbox:
    """Every message of one type arriving on a key expression of a test's session, decoded and validated
    (an invalid one fails the test at the next wait); waits wake on arrival, not on a polling period."""

    def __init__(self, session: Any, key_expr: str, msg_type: type[Message]) -> None:
        self.msg_type = msg_type
        self.items: list[Any] = []
        self.errors: list[str] = []
        self._cv = threading.Condition()
        self._sub = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            m = decode(sample.payload.to_bytes(), self.msg_type, str(sample.key_expr))
        except Exception as e:  # noqa: BLE001 - reported by the waiting test
            with self._cv:
                self.errors.append(repr(e))
                self._cv.notify_all()
            return
        with self._cv:
            self.items.append(m)
            self._cv.notify_all()

    def wait(self, pred: Callable[[Any], bool], since: int = 0, timeout_s: float = 20.0, what: str = "a message") -> Any:
        """The first message from index `since` on that satisfies `pred`, waiting for it up to `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                assert not self.errors, self.errors
                for m in self.items[since:]:
                    if pred(m):
                        return m
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
                self._cv.wait(left)

    def __len__(self) -> int:
        with self._cv:
            return len(self.items)

    def close(self) -> None:
        self._sub.undeclare()


def wait_alive(session: Any, key_expr: str, n: int = 1, timeout_s: float = 60.0,
               proc: subprocess.Popen | None = None) -> None:
    """Wait until `n` liveliness tokens match `key_expr` (a device declares its token once it is ready);
    with `proc`, fail at once if that process exits first."""
    def ready() -> bool:
        assert proc is None or proc.poll() is None, f"process {proc.args!r} exited with {proc.returncode}"
        return sum(r.ok is not None for r in session.liveliness().get(key_expr, timeout=1.0)) >= n
    wait_for(ready, what=f"{n} token(s) on {key_expr}", timeout_s=timeout_s)


def _sigterm_to_interrupt(signum: int, frame: object) -> None:  # noqa: ARG001
    """The first SIGTERM interrupts the run like Ctrl-C (pytest then finalizes every fixture);
    further ones are ignored so the teardown can finish."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise KeyboardInterrupt("SIGTERM")


def pytest_configure(config: pytest.Config) -> None:  # noqa: ARG001
    signal.signal(signal.SIGTERM, _sigterm_to_interrupt)


def pytest_unconfigure(config: pytest.Config) -> None:  # noqa: ARG001
    """Whatever a test or fixture left running is stopped before pytest exits."""
    stop_groups(list(_LIVE), timeout_s=5.0)


@pytest.fixture
def hub(request, tmp_path):
    """A Zenoh router listening on a free loopback port that device processes connect to as clients (`Procs`);
    its session is the test's. A module may name another mode as `HUB_MODE` (e.g. "peer", with peer `PROCS_CLASS`)."""
    from mcps.core.net import open_session
    port = free_port()
    s = open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), mode=getattr(request.module, "HUB_MODE", "router")))
    yield port, s
    s.close()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Any:
    rep = yield
    if rep.when == "call":
        item.stash[_FAILED] = rep.failed
    return rep


_FAILED = pytest.StashKey[bool]()


@pytest.fixture
def procs(request, tmp_path, hub):
    """A test's processes; a module may name its own `Procs` subclass as `PROCS_CLASS` (e.g. peers of a peer hub)."""
    p = getattr(request.module, "PROCS_CLASS", Procs)(tmp_path, hub[0])
    try:
        yield p
    finally:
        p.stop_all()
        if request.node.stash.get(_FAILED, False):  # the device logs' last lines, in the failure's report
            for name in p.procs:
                tail = p.log(name).splitlines()[-25:]
                print(f"----- {name}.log (last {len(tail)} lines) -----", *tail, sep="\n")


@pytest.fixture(scope="session")
def session_mcap(tmp_path_factory) -> Path:
    """A short real case (`mcps up --duration-min 3`: real processes on Zenoh, recorded to MCAP), made once per
    test session for the tests that read a recording (the view, the HTML record); its session.mcap."""
    out = tmp_path_factory.mktemp("case")
    r = subprocess.run([sys.executable, "-m", "mcps", "up", "--duration-min", "3", "--out", str(out)],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    (path,) = out.glob("*/session.mcap")
    return path
