"""A test run to be interrupted: tests/test_hygiene.py runs this file in a pytest of its own, kills
that pytest and checks that nothing it started survives. Not collected by a plain `pytest` (no
test_ prefix). It starts real device processes through the `procs` fixture, writes their pids to
$MCPS_HYGIENE_OUT/pids, waits until it is killed, and on teardown writes the exit codes of its
processes to $MCPS_HYGIENE_OUT/finalized."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from conftest import wait_for

from mcps.core import keys


@pytest.fixture
def out() -> Path:
    return Path(os.environ["MCPS_HYGIENE_OUT"])


@pytest.fixture
def stopped_on_teardown(procs, out):
    """`procs`, stopped by this fixture's own finalizer, which records how each process ended."""
    yield procs
    procs.stop_all()
    codes = {name: p.returncode for name, p in procs.procs.items()}
    (out / "finalized").write_text(json.dumps(codes))


def test_devices_run_until_the_run_is_killed(stopped_on_teardown, hub, out):
    p = stopped_on_teardown
    p.start("pump", "pump", "--clock", "wall", "--speed", "5")
    p.start("monitor", "monitor", "--clock", "wall")
    session = hub[1]
    wait_for(lambda: sum(r.ok is not None for r in session.liveliness().get(keys.any_alive("or1"), timeout=1.0)) == 2,
             what="both devices announced", timeout_s=60)
    (out / "pids.tmp").write_text(json.dumps({n: q.pid for n, q in p.procs.items()}))
    (out / "pids.tmp").rename(out / "pids")
    wait_for(lambda: False, timeout_s=3600, what="the kill that ends this run", interval_s=0.2)
