"""Host memory for XLA:CPU: freed blocks stay in the process for the next step instead of going back to the kernel.

XLA:CPU allocates each execution's temporaries as one buffer (261 MB for
`make train`'s step) from one of its worker threads. glibc serves a request
that large from a thread arena with a fresh mmap and unmaps it on free, so
every step page-faults the whole buffer in again: ~66,000 minor page faults
and ~0.18 s of kernel time per step on 2 cores, a third of the step
(benchmarks/bench_train.py, row train_step_reused_vs_fresh_host_memory).
PyTorch's CPU allocator goes through the same malloc and pays the same way.

`keep_freed_memory` sets glibc's malloc to one arena, no mmap for large
blocks and no trimming of the heap's top, so the second step reuses the
first's pages. It changes no number, only where memory comes from; the cost
is that the process keeps its peak heap until it exits (what a training
process does anyway). It must run before the first thread allocates (in
practice: before jax starts its backend); later it does nothing and says so.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys

OPT_OUT_ENV = "NSJAX_SYSTEM_MALLOC"  # set to 1: leave glibc's malloc as it is

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_M_ARENA_MAX = -8
_NEVER_TRIM = 2**31 - 1  # bytes: mallopt takes an int


def _jax_backend_started() -> bool:
    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def keep_freed_memory() -> str:
    """Configures glibc's malloc as the module docstring says; returns one line saying what it did (or why not)."""
    if os.environ.get(OPT_OUT_ENV, "") not in ("", "0"):
        return f"host memory: glibc's default malloc ({OPT_OUT_ENV} is set)"
    if platform.libc_ver()[0] != "glibc":
        return "host memory: not glibc, allocator left as it is"
    if _jax_backend_started():
        # Its worker threads already have their own arenas, which would keep mapping fresh pages.
        return "host memory: jax's backend already started, allocator left as it is"
    libc = ctypes.CDLL(None)
    done = [libc.mallopt(_M_ARENA_MAX, 1), libc.mallopt(_M_MMAP_MAX, 0), libc.mallopt(_M_TRIM_THRESHOLD, _NEVER_TRIM)]
    if not all(done):
        return "host memory: glibc refused mallopt, allocator left as it is"
    return "host memory: freed blocks kept for reuse (glibc malloc: one arena, no mmap, no trim)"
