"""Compiled per-element kernels for the device cores (numba), set up the one way they are used.

A core step is a few dozen arithmetic operations per patient; as numpy expressions on small arrays
each costs a ufunc dispatch (about 0.5 us, several times that when the process has just woken up),
so the kernels that run every sample are compiled loops or ufuncs instead. The rules that keep a
patient's numbers independent of how many patients are stepped together (and so the networked
lockstep equal to the in-process runner, bit for bit):
- strict IEEE arithmetic: no fastmath, so no reassociation and no fused multiply-add;
- no vector maths library: with Intel SVML present, numba would call vector `pow` for full
  lanes and scalar `pow` for the rest, which round differently;
- one loop body per element, the same for every N.
Compiled code is cached next to the sources (`cache=True`), so a process loads it in milliseconds
after the first compilation. LLVM's SLP vectoriser is on (numba leaves it off): it packs the same
operation on neighbouring independent elements into one vector instruction, which rounds exactly as the
scalar ones (no reassociation, no contraction), so it changes speed, never numbers. `parallel_kernel`
runs `prange` iterations on numba's threads: for loops whose iterations are independent (their numbers do
not depend on the thread that runs them).
"""
from __future__ import annotations

import os

os.environ.setdefault("NUMBA_DISABLE_INTEL_SVML", "1")
os.environ.setdefault("NUMBA_SLP_VECTORIZE", "1")

from numba import njit as _njit  # noqa: E402
from numba import prange  # noqa: E402, F401  (for parallel_kernel's loops)
from numba import vectorize as _vectorize


def kernel(fn):
    """A compiled loop (numba njit, strict IEEE, cached)."""
    return _njit(cache=True, fastmath=False, nogil=False)(fn)


def inline_kernel(fn):
    """A compiled piece that other kernels call (numba njit, strict IEEE, cached), inlined into each caller at
    numba's IR level: the same operations as if written out there (numbers unchanged), without the call's cost
    (a plain kernel called from another stays a separate function, and each array argument crossing costs a
    reference count). numba's cache tracks only a caller's own source file: a caller in another file must be
    recompiled (its file touched) after the piece changes."""
    return _njit(cache=True, fastmath=False, nogil=False, inline="always")(fn)


def parallel_kernel(fn):
    """A compiled loop whose `prange` iterations run on numba's threads (strict IEEE, cached)."""
    return _njit(cache=True, fastmath=False, nogil=False, parallel=True)(fn)


def ufunc(*signatures: str):
    """A compiled element-wise numpy ufunc (numba vectorize, strict IEEE, cached): broadcasting and
    scalars work as for numpy's own ufuncs. The plain numpy ufunc is returned, not numba's dynamic
    wrapper (whose Python-level call costs more than the kernel): only the given signatures exist."""
    def wrap(fn):
        return _vectorize(list(signatures), cache=True, fastmath=False)(fn).ufunc
    return wrap
