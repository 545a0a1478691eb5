"""Host memory for XLA:CPU: glibc's large blocks on transparent huge pages.

XLA:CPU allocates each execution's temporaries as one buffer (261 MB for
`make train`'s step) from one of its worker threads. glibc maps a block that
large afresh and unmaps it on free, so every step faults the whole buffer in
again, 4 KiB at a time: ~66,000 minor page faults and ~0.18 s of kernel time
per step on 2 cores, a third of the step. PyTorch's CPU allocator goes
through the same malloc and pays the same way.

With glibc's tunable `glibc.malloc.hugetlb=1`, malloc asks for transparent
huge pages (madvise) on the blocks it maps, which then fault in 2 MiB at a
time. Measured on `make train`'s loop (200 steps, 2 cores, two runs each):
149-162 vs 94-108 samples/s after the first 50 steps, 67-71 vs 89-94 s wall,
peak memory 2.19 vs 2.05-2.13 GB; the step alone: benchmarks/bench_train.py,
row train_step_huge_vs_small_host_pages. Keeping freed blocks in one arena
instead (mallopt) removes the faults too, but serialises every thread's
malloc on one lock: XLA's compile got 8 s slower and the loop reached only
131 samples/s.

Tunables are read when a process starts, so `nsjax` and the benchmark and
experiment scripts re-execute themselves once with it added to
GLIBC_TUNABLES (`reexec_with_huge_pages`); their children inherit it. It
changes no number, only how pages are mapped. NSJAX_SYSTEM_MALLOC=1 leaves
glibc as it is; a GLIBC_TUNABLES that already sets the tunable is left alone.
"""

from __future__ import annotations

import os
import pathlib
import platform
import sys

TUNABLE = "glibc.malloc.hugetlb"
OPT_OUT_ENV = "NSJAX_SYSTEM_MALLOC"  # set to 1: leave glibc's malloc as it is
_THP_SETTING = pathlib.Path("/sys/kernel/mm/transparent_hugepage/enabled")


def _opted_out(environ) -> bool:
    return environ.get(OPT_OUT_ENV, "") not in ("", "0")


def _tunables(environ) -> list[str]:
    return [t for t in environ.get("GLIBC_TUNABLES", "").split(":") if t]


def _is_ours(tunable: str) -> bool:
    """Whether a GLIBC_TUNABLES entry ("name=value") sets `TUNABLE`, to whatever value."""
    return tunable.split("=", 1)[0] == TUNABLE


def with_huge_pages(environ) -> dict | None:
    """`environ` with `TUNABLE`=1 added to GLIBC_TUNABLES; None where there is nothing to add (set, opted out, not glibc)."""
    if _opted_out(environ) or platform.libc_ver()[0] != "glibc":
        return None
    tunables = _tunables(environ)
    if any(map(_is_ours, tunables)):
        return None
    return {**environ, "GLIBC_TUNABLES": ":".join(tunables + [f"{TUNABLE}=1"])}


def without_huge_pages(environ) -> dict:
    """`environ` for a child on glibc's default malloc: the tunable removed, the opt-out set (a benchmark's baseline)."""
    tunables = [t for t in _tunables(environ) if not _is_ours(t)]
    env = {k: v for k, v in environ.items() if k != "GLIBC_TUNABLES"}
    if tunables:
        env["GLIBC_TUNABLES"] = ":".join(tunables)
    return {**env, OPT_OUT_ENV: "1"}


def reexec_with_huge_pages() -> None:
    """Replaces this process by itself, same command line, with the tunable set; returns where there is nothing to do.

    Call it first thing in a script's entry point (nothing printed or
    started yet). A process whose command cannot be run again as it was
    (code read from stdin, an interactive interpreter) is left as it is.
    """
    env = with_huge_pages(os.environ)
    argv = list(getattr(sys, "orig_argv", []))
    if env is None or len(argv) < 2 or argv[1] in ("-", "-i") or not sys.executable:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *argv[1:]], env)


def status() -> str:
    """One line: how this process's host memory is mapped."""
    if _opted_out(os.environ):
        return f"host memory: glibc's default pages ({OPT_OUT_ENV} is set)"
    if platform.libc_ver()[0] != "glibc":
        return "host memory: not glibc, allocator left as it is"
    setting = [t for t in _tunables(os.environ) if _is_ours(t)]
    if setting != [f"{TUNABLE}=1"]:
        return f"host memory: glibc's default pages ({TUNABLE} not set by nsjax: {setting or 'unset'})"
    try:
        thp = _THP_SETTING.read_text().strip()
    except OSError:
        thp = "unknown"
    return f"host memory: huge pages for large blocks (GLIBC_TUNABLES {TUNABLE}=1; kernel THP: {thp})"
