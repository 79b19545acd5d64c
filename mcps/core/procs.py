"""Child processes that never outlive their parent: the parent-death signal and process groups.

Every `mcps` process that `mcps up` or a test starts runs in its own session (process group), so one
signal to the group stops it and whatever it started, and asks Linux for a parent-death signal
(`prctl(PR_SET_PDEATHSIG)`, prctl(2)): when the process that started it dies, even by SIGKILL, the
child gets SIGTERM, which every node turns into a clean close of its Zenoh session (and the recorder
into a finished MCAP file). Linux sends the signal when the *thread* that forked the child ends, so
start children from a thread that lives as long as the parent (the main thread).

The race between fork and prctl (the parent dies before the child asked) is closed by comparing
`getppid()` with the parent's pid taken before the fork: if they differ the parent is already gone
and the child exits at once.

The signal is sent once. A child that got it at a moment it could not act on it (seen once in some
twenty runs of a killed test run: a monitor in its start-up outlived its parent) would live on, so
`popen_guarded` also names the parent in the child's environment (MCPS_PARENT_PID) and every `mcps`
process watches it (`watch_parent`): once its parent is gone it sends itself SIGTERM, and exits hard
if that has not ended it within a grace period.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

from mcps.core.errors import McpsError

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
PARENT_ENV = "MCPS_PARENT_PID"  # the pid of the process that started this one with popen_guarded
PARENT_POLL_S = 0.5
PARENT_GONE_GRACE_S = 10.0  # after its own SIGTERM, how long an orphan may take to close before it exits hard
EXIT_PARENT_GONE = 3
PR_GET_PDEATHSIG = 2


class ProcessSetupError(McpsError, OSError):
    """The parent-death signal could not be requested for a child process."""

    def __init__(self, what: str, errno_: int = 0) -> None:
        detail = f": {os.strerror(errno_)}" if errno_ else ""
        super().__init__(f"cannot {what}{detail}")


def _load_prctl() -> Callable[..., int] | None:
    if not sys.platform.startswith("linux"):
        return None
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    fn = libc.prctl
    fn.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    fn.restype = ctypes.c_int
    return fn


# resolved once, in the parent: a preexec function runs between fork and exec and should do no more
# than call it (no imports, no library look-ups in a forked copy of a multi-threaded process)
_PRCTL = _load_prctl()


def parent_death_signal_supported() -> bool:
    """True where the parent-death signal exists (Linux)."""
    return _PRCTL is not None


def die_with_parent(parent_pid: int, sig: int = signal.SIGTERM) -> None:
    """In a child: receive `sig` when the parent dies; exit now if `parent_pid` is already gone.

    Called between fork and exec (see `child_preexec`) the setting survives the exec of the child's
    program (prctl(2): it is cleared only by fork and by set-user-ID programs)."""
    if _PRCTL is None:
        raise ProcessSetupError("request a parent-death signal on this platform (Linux only)")
    if _PRCTL(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        raise ProcessSetupError("request a parent-death signal", ctypes.get_errno())
    if os.getppid() != parent_pid:  # the parent died before the request: nobody would signal us
        os._exit(1)


def parent_death_signal() -> int:
    """The parent-death signal of this process (0: none)."""
    if _PRCTL is None:
        return 0
    out = ctypes.c_int(0)
    if _PRCTL(PR_GET_PDEATHSIG, ctypes.addressof(out), 0, 0, 0) != 0:
        raise ProcessSetupError("read the parent-death signal", ctypes.get_errno())
    return out.value


def child_preexec(sig: int = signal.SIGTERM) -> Callable[[], None]:
    """A `preexec_fn` for subprocess.Popen: the child gets `sig` when this process dies."""
    parent = os.getpid()

    def preexec() -> None:
        die_with_parent(parent, sig)
    return preexec


def watch_parent(poll_s: float = PARENT_POLL_S, grace_s: float = PARENT_GONE_GRACE_S) -> bool:
    """In a process started by `popen_guarded`: a daemon thread that, once the parent is gone, sends this
    process SIGTERM (a clean close) and after `grace_s` exits hard. True if watching.

    Not watching: no MCPS_PARENT_PID, or one that names a live process that is not our parent (inherited
    by a grandchild started some other way). A named parent that is already gone counts as gone."""
    raw = os.environ.get(PARENT_ENV, "")
    if not raw.isdigit():
        return False
    parent = int(raw)
    if os.getppid() != parent:
        try:
            os.kill(parent, 0)
            return False  # alive, but not ours: not ours to watch
        except ProcessLookupError:
            pass  # gone already
        except PermissionError:
            return False

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(grace_s)
        os._exit(EXIT_PARENT_GONE)
    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    return True


def popen_guarded(cmd: list[str], **kw: Any) -> subprocess.Popen:
    """subprocess.Popen in a session of its own (its process group) with the parent-death signal.

    Everything else is Popen's; a caller's own `preexec_fn` still runs, after the request."""
    own = kw.pop("preexec_fn", None)
    guard = child_preexec() if parent_death_signal_supported() else None

    def preexec() -> None:
        if guard is not None:
            guard()
        if own is not None:
            own()
    kw.setdefault("start_new_session", True)
    env = kw.get("env")
    kw["env"] = {**(os.environ if env is None else env), PARENT_ENV: str(os.getpid())}
    return subprocess.Popen(cmd, preexec_fn=preexec, **kw)


def signal_group(pid: int, sig: int) -> bool:
    """Send `sig` to the process group led by `pid`; False if it is gone already."""
    try:
        os.killpg(pid, sig)
    except ProcessLookupError:
        return False
    return True


def group_alive(pgid: int) -> bool:
    """True while any process is left in the process group `pgid`."""
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def reap_groups(procs: Iterable[subprocess.Popen], sig: int = signal.SIGINT, timeout_s: float = 10.0) -> list[int]:
    """Stop the process groups of `procs` (each a session leader): `sig` to every group at once, wait
    up to `timeout_s` for the leaders, then SIGKILL whatever is left of each group and reap the leader.
    Returns the leaders' exit codes, in order."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            signal_group(p.pid, sig)
    deadline = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    for p in procs:
        signal_group(p.pid, signal.SIGKILL)  # the leader's own children too, if it left any behind
        if p.returncode is None:
            p.wait()
    return [int(p.returncode) for p in procs]
