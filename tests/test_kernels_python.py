"""The compiled controller kernels compute what their Python source says.

tests/kernel_cases.py runs short cases through the seed law (model-based), ekf-mpc and miso-mpc (pump lost
mid-case included) once with numba compiling the kernels and once with NUMBA_DISABLE_JIT=1, where the same
functions run as plain Python (and line coverage sees their bodies). The seed law's kernel is plain
arithmetic: equal bit for bit. The MPC kernels call exp/log/pow, which LLVM's intrinsics and CPython's libm
may round differently in the last place: equal to 1e-9 relative there.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent


def _run(disable_jit: bool) -> dict[str, list]:
    env = dict(os.environ)
    if disable_jit:
        env["NUMBA_DISABLE_JIT"] = "1"
    else:
        env.pop("NUMBA_DISABLE_JIT", None)
    out = subprocess.run([sys.executable, str(HERE / "kernel_cases.py")], env=env, capture_output=True, text=True,
                         timeout=600, check=True, cwd=HERE.parent)
    return json.loads(out.stdout)


def test_compiled_kernels_equal_their_python_source():
    compiled, plain = _run(False), _run(True)
    assert set(compiled) == set(plain) == {"model-based", "ekf-mpc", "miso-mpc"}
    for name, series in compiled.items():
        for got, want in zip(series, plain[name], strict=True):
            got_a, want_a = np.asarray(got), np.asarray(want)
            assert got_a.shape == want_a.shape == (300, 2)
            assert np.isfinite(got_a).all() and np.ptp(got_a) > 0  # a case that moved, not a constant
            if name == "model-based":
                assert np.array_equal(got_a, want_a), name
            else:
                np.testing.assert_allclose(got_a, want_a, rtol=1e-9, atol=1e-12, err_msg=name)
