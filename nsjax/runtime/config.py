"""Defaults of host tuning (config key `runtime`) and what a setting means on a backend.

Every knob is "auto", "on" or "off". "auto" turns it on where jax's default
backend is the CPU and off on GPU/TPU: each knob fits XLA:CPU on a few cores
(BENCHMARKS.md, section runtime, measures each on against off), and a GPU run
should not carry them. No jax here: `nsjax.runtime.host_memory` resolves
`huge_pages` before jax starts.
"""

from __future__ import annotations

import ml_collections

from nsjax.config import ConfigError

SETTINGS = ("auto", "on", "off")
CPU_BACKEND = "cpu"

# knob -> what "on" does (its measured effect: BENCHMARKS.md, section runtime)
KNOBS = {
    "huge_pages": "glibc's large blocks on transparent huge pages (nsjax.runtime.host_memory)",
    "init_compile_level_1": "the planner's initialisation compiled at LLVM level 1 instead of XLA's default",
    "sequential_scheduler": "the train step compiled with XLA:CPU's concurrency-optimised scheduler off",
    "small_read_ahead": "grain reads the train batches ahead with 2 threads and 8 batches, not its 16 and 500",
    "nice_background_split": "the validation split's background process runs at the lowest CPU priority",
    "compile_ahead": "the initialisation and first train step compile on a worker thread beside the inputs",
}


def get_section() -> ml_collections.ConfigDict:
    """Every knob of `KNOBS` at "auto"."""
    return ml_collections.ConfigDict(dict.fromkeys(KNOBS, "auto"))


def resolve(setting: str, backend: str) -> bool:
    """Whether a knob at `setting` is on where jax's default backend is `backend` ("cpu", "gpu", "tpu", ...)."""
    if setting not in SETTINGS:
        raise ConfigError(f"a runtime setting is one of {', '.join(SETTINGS)}, got {setting!r}")
    return backend == CPU_BACKEND if setting == "auto" else setting == "on"


def check_section(section) -> None:
    """ConfigError naming the first `runtime.<key>` that is unknown or not one of `SETTINGS`."""
    for key in section:
        if key not in KNOBS:
            raise ConfigError(f"runtime.{key}: unknown key (known: {', '.join(KNOBS)})")
        if section[key] not in SETTINGS:
            raise ConfigError(f"runtime.{key}={section[key]!r}: expected one of {', '.join(SETTINGS)}")


def decisions(section, backend: str) -> dict[str, bool]:
    """knob -> on, for every knob of `KNOBS` (`section` None: all at "auto", a config from before the section)."""
    section = get_section() if section is None else section
    check_section(section)
    return {knob: resolve(section.get(knob, "auto"), backend) for knob in KNOBS}
