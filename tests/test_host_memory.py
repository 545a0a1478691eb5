"""nsjax.runtime.host_memory: the re-executed process runs with glibc's huge-page tunable, and large blocks then fault in
2 MiB at a time instead of 4 KiB.

Each case runs in a fresh interpreter: glibc reads its tunables when a process starts.
"""

from __future__ import annotations

import os
import pathlib
import platform
import subprocess
import sys

import pytest

from nsjax.runtime import host_memory
from tests.conftest import REPO_ROOT

GLIBC = platform.libc_ver()[0] == "glibc"
THP = pathlib.Path("/sys/kernel/mm/transparent_hugepage/enabled")
THP_MODE = THP.read_text() if THP.exists() else "[never]"

# A worker thread (as XLA's are) allocates, touches and frees 64 MB five times; prints the minor page faults of
# the last four rounds (the first maps the pages in either way).
_FAULTS = """
import ctypes, resource, threading
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_size_t], [ctypes.c_void_p]
SIZE = 64 * 2**20  # above glibc's largest mmap threshold (32 MB), as XLA:CPU's step buffer is
faults = []
def rounds():
    for _ in range(5):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        block = libc.malloc(SIZE)  # straight malloc: numpy would ask for huge pages itself
        ctypes.memset(block, 1, SIZE)
        libc.free(block)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
worker = threading.Thread(target=rounds)
worker.start(); worker.join()
print(sum(faults[1:]))
"""
SMALL_PAGES_PER_4_ROUNDS = 4 * 64 * 2**20 // os.sysconf("SC_PAGE_SIZE")


def _python(code: str, *args: str, env: dict) -> str:
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=REPO_ROOT, timeout=120,
                          env=env, check=True).stdout.strip()  # fmt: skip


def _clean_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", host_memory.OPT_OUT_ENV)}
    return {**env, **extra}


@pytest.mark.skipif(not GLIBC, reason="the tunable is glibc's; other C libraries are left alone")
@pytest.mark.skipif("[never]" in THP_MODE, reason="the kernel has transparent huge pages off: nothing to observe")
def test_large_blocks_fault_in_huge_pages_under_the_tunable():
    default = int(_python(_FAULTS, env=_clean_env()))
    huge = int(_python(_FAULTS, env=host_memory.with_huge_pages(_clean_env())))
    # glibc maps every 64 MB block afresh: 16,384 small pages per round, or 32 huge ones.
    assert default >= 0.9 * SMALL_PAGES_PER_4_ROUNDS, default
    assert huge <= 0.1 * SMALL_PAGES_PER_4_ROUNDS, huge


_REEXEC = """
import os, sys
from nsjax.runtime import host_memory
print(os.getpid(), os.environ.get("GLIBC_TUNABLES"), sys.argv[1:], flush=True)
host_memory.reexec_with_huge_pages()
print(os.getpid(), os.environ.get("GLIBC_TUNABLES"), sys.argv[1:], host_memory.status())
"""


@pytest.mark.skipif(not GLIBC, reason="the tunable is glibc's; other C libraries are left alone")
def test_reexec_runs_the_same_command_once_with_the_tunable_added():
    lines = _python(_REEXEC, "a b", "--flag", env=_clean_env(GLIBC_TUNABLES="glibc.malloc.arena_max=4")).splitlines()
    # Before: the caller's tunables; the re-executed process prints its line, re-executes no more, prints the last.
    assert len(lines) == 3, lines
    pid = lines[0].split()[0]
    assert lines[0] == f"{pid} glibc.malloc.arena_max=4 ['a b', '--flag']"
    assert lines[1].split(" ", 1)[1] == "glibc.malloc.arena_max=4:glibc.malloc.hugetlb=1 ['a b', '--flag']"
    assert lines[2].startswith(
        f"{pid} glibc.malloc.arena_max=4:glibc.malloc.hugetlb=1 ['a b', '--flag'] host memory: huge pages"
    )


def test_opt_out_and_an_explicit_setting_are_left_alone():
    out = _python(_REEXEC, env=_clean_env(**{host_memory.OPT_OUT_ENV: "1"})).splitlines()
    assert len(out) == 2 and out[0].split()[1] == "None" and "NSJAX_SYSTEM_MALLOC is set" in out[1], out
    out = _python(_REEXEC, env=_clean_env(GLIBC_TUNABLES="glibc.malloc.hugetlb=0")).splitlines()
    assert len(out) == 2 and out[1].split()[1] == "glibc.malloc.hugetlb=0", out
    assert "default pages" in out[1] or "not glibc" in out[1], out


def test_the_baseline_environment_drops_only_the_tunable():
    env = host_memory.without_huge_pages(
        {"GLIBC_TUNABLES": "glibc.malloc.arena_max=4:glibc.malloc.hugetlb=1", "X": "1"}
    )
    assert env == {"GLIBC_TUNABLES": "glibc.malloc.arena_max=4", "X": "1", host_memory.OPT_OUT_ENV: "1"}
    assert host_memory.without_huge_pages({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}) == {
        host_memory.OPT_OUT_ENV: "1"
    }
