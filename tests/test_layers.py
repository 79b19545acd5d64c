"""The house's layering holds: the import-linter contracts of pyproject.toml are kept (the foundation
`mcps.core` imports nothing above it; devices, controller and recorder import only the foundation and not
one another; the application `mcps.app` sits on top)."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _lint_imports() -> subprocess.CompletedProcess:
    exe = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.fail("lint-imports (import-linter) is not installed: it is a test dependency")
    return subprocess.run([exe, "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_import_contracts_are_kept():
    p = _lint_imports()
    assert p.returncode == 0, p.stdout + p.stderr
    assert "0 broken" in p.stdout


def test_a_back_edge_would_be_caught(tmp_path):
    """The contract is live: a foundation module importing the application breaks it."""
    probe = ROOT / "mcps" / "core" / "_layer_probe.py"
    probe.write_text("import mcps.app.sim  # noqa: F401\n")
    try:
        p = _lint_imports()
    finally:
        probe.unlink()
    assert p.returncode != 0
    assert "mcps.core._layer_probe" in p.stdout
