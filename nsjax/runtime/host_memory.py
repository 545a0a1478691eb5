"""Host memory for XLA:CPU: glibc's large blocks on transparent huge pages (knob `runtime.huge_pages`).

XLA:CPU allocates each execution's temporaries as one buffer (hundreds of MB
for `make train`'s step) from one of its worker threads. glibc maps a block
that large afresh and unmaps it on free, so every step faults the whole
buffer in again, 4 KiB at a time, and the kernel's time on those faults is a
large part of a step on 2 cores. PyTorch's CPU allocator goes through the
same malloc and pays the same way.

With glibc's tunable `glibc.malloc.hugetlb=1`, malloc asks for transparent
huge pages (madvise) on the blocks it maps, which then fault in 2 MiB at a
time (BENCHMARKS.md: train_step_huge_vs_small_host_pages, and the runtime
section's row). Keeping freed blocks in one arena instead (mallopt) removes
the faults too, but serialises every thread's malloc on one lock, which
slowed XLA's compile and the loop.

Tunables are read when a process starts, so `nsjax` and the benchmark and
experiment scripts re-execute themselves once with it added to
GLIBC_TUNABLES (`reexec_with_huge_pages`); their children inherit it. It
changes no number, only how pages are mapped. The knob is resolved before
jax starts, so "auto" reads the backend jax will pick from JAX_PLATFORMS and
the installed jax plugins (`backend_before_start`). NSJAX_SYSTEM_MALLOC=1
leaves glibc as it is; a GLIBC_TUNABLES that already sets the tunable is left alone.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import pathlib
import platform
import sys

from nsjax.runtime import config as runtime_config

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


def backend_before_start(environ, plugins) -> str:
    """The backend jax will default to, told without starting it: the first of JAX_PLATFORMS where set, else
    "tpu" or "gpu" where such a plugin is installed (`plugins`: their names), else "cpu". A GPU plugin on a
    machine without a GPU reads as "gpu": huge pages are then left off, which changes no number."""
    platforms = [p.strip() for p in environ.get("JAX_PLATFORMS", "").split(",") if p.strip()]
    if platforms:
        return platforms[0]
    for backend, marks in (("tpu", ("tpu",)), ("gpu", ("cuda", "rocm"))):
        if any(mark in name.lower() for name in plugins for mark in marks):
            return backend
    return runtime_config.CPU_BACKEND


def installed_plugins() -> list[str]:
    """Names of the installed jax backend plugins (entry points, `jax_plugins` modules, libtpu), without importing jax."""
    names = [e.name for e in importlib.metadata.entry_points(group="jax_plugins")]
    spec = importlib.util.find_spec("jax_plugins")
    for folder in (spec.submodule_search_locations or []) if spec else []:
        names += [p.name for p in pathlib.Path(folder).iterdir() if not p.name.startswith("_")]
    return names + (["libtpu"] if importlib.util.find_spec("libtpu") else [])


def wanted(setting: str = "auto") -> bool:
    """Whether `runtime.huge_pages` at `setting` turns huge pages on in this process's environment."""
    return runtime_config.resolve(setting, backend_before_start(os.environ, installed_plugins()))


def reexec_with_huge_pages(setting: str = "auto") -> None:
    """Replaces this process by itself, same command line, with the tunable set where `runtime.huge_pages` at
    `setting` resolves on; returns where there is nothing to do.

    Call it first thing in a script's entry point (nothing printed or
    started yet). A process whose command cannot be run again as it was
    (code read from stdin, an interactive interpreter) is left as it is.
    """
    env = with_huge_pages(os.environ) if wanted(setting) else None
    argv = list(getattr(sys, "orig_argv", []))
    if env is None or len(argv) < 2 or argv[1] in ("-", "-i") or not sys.executable:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *argv[1:]], env)


def status(setting: str = "auto") -> str:
    """One line: how this process's host memory is mapped (`setting`: the `runtime.huge_pages` it started with)."""
    if _opted_out(os.environ):
        return f"host memory: glibc's default pages ({OPT_OUT_ENV} is set)"
    if platform.libc_ver()[0] != "glibc":
        return "host memory: not glibc, allocator left as it is"
    ours = [t for t in _tunables(os.environ) if _is_ours(t)]
    if ours != [f"{TUNABLE}=1"] and not wanted(setting):
        return f"host memory: glibc's default pages (runtime.huge_pages={setting} on this backend)"
    if ours != [f"{TUNABLE}=1"]:
        return f"host memory: glibc's default pages ({TUNABLE} not set by nsjax: {ours or 'unset'})"
    try:
        thp = _THP_SETTING.read_text().strip()
    except OSError:
        thp = "unknown"
    return f"host memory: huge pages for large blocks (GLIBC_TUNABLES {TUNABLE}=1; kernel THP: {thp})"
