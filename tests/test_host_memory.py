"""nsjax.host_memory: after keep_freed_memory, a large block freed by a worker thread is reused without page faults.

Each case runs in a fresh interpreter: the setting is process-wide and must
come before other threads allocate.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT

# A worker thread (as XLA's are) allocates, touches and frees 64 MB five times; prints the minor page faults of
# the last four rounds (the first one maps the pages in either way) and what keep_freed_memory said.
_CHILD = """
import ctypes, os, resource, sys, threading
from nsjax import host_memory
said = host_memory.keep_freed_memory() if sys.argv[1] == "keep" else "default"
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_size_t], [ctypes.c_void_p]
SIZE = 64 * 2**20  # above glibc's largest mmap threshold (32 MB), as XLA:CPU's step buffer is
faults = []
def rounds():
    for _ in range(5):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        block = libc.malloc(SIZE)  # straight malloc: numpy would ask for huge pages, which fault in 2 MB at a time
        ctypes.memset(block, 1, SIZE)
        libc.free(block)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
worker = threading.Thread(target=rounds)
worker.start(); worker.join()
print(sum(faults[1:]), said)
"""
PAGES_PER_ROUND = 64 * 2**20 // os.sysconf("SC_PAGE_SIZE")


def _run(mode: str, **env) -> tuple[int, str]:
    out = subprocess.run([sys.executable, "-c", _CHILD, mode], capture_output=True, text=True, cwd=REPO_ROOT, timeout=120,
                         env={**os.environ, **env}, check=True).stdout.strip()  # fmt: skip
    faults, said = out.split(" ", 1)
    return int(faults), said


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the setting is glibc's mallopt; other C libraries are left alone")
def test_freed_blocks_are_reused_without_faulting_pages_in_again():
    default_faults, _ = _run("default")
    kept_faults, said = _run("keep")
    assert "kept for reuse" in said
    # glibc's default maps every 64 MB block afresh: each round faults all its pages in again.
    assert default_faults >= 4 * PAGES_PER_ROUND * 0.9, default_faults
    assert kept_faults <= 0.05 * 4 * PAGES_PER_ROUND, kept_faults


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the setting is glibc's mallopt; other C libraries are left alone")
def test_the_opt_out_variable_leaves_the_allocator_alone():
    faults, said = _run("keep", NSJAX_SYSTEM_MALLOC="1")
    assert "NSJAX_SYSTEM_MALLOC is set" in said
    assert faults >= 4 * PAGES_PER_ROUND * 0.9, faults


def test_too_late_once_jax_backend_started():
    out = subprocess.run([sys.executable, "-c", "import jax; jax.devices(); from nsjax import host_memory; "
                          "print(host_memory.keep_freed_memory())"], capture_output=True, text=True, cwd=REPO_ROOT,
                         timeout=120, check=True).stdout  # fmt: skip
    expected = "backend already started" if platform.libc_ver()[0] == "glibc" else "not glibc"
    assert expected in out, out
