"""What the `runtime` knobs decide, in the terms the core takes: XLA compile options, grain's read options,
a niceness, whether to compile ahead. The core asks here and applies the answer; it tunes nothing itself."""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from nsjax.runtime import config as runtime_config

# The initialisation runs once, so its compile is what costs; LLVM's levels 1-3 do not reassociate float
# arithmetic, so level 1 draws the same parameters to the bit (level 0 does change them). The train step keeps
# XLA's default level: its compile did not get cheaper at level 1.
INIT_LEVEL_1 = {"xla_backend_optimization_level": 1}
# XLA:CPU's concurrency-optimised scheduler runs independent ops of a step side by side, each asking the same
# few cores for its own threads. A compile option, not XLA_FLAGS: an option this XLA lacks is then a catchable
# error (an unknown XLA flag aborts the process), and no other program's compilation changes.
SEQUENTIAL_SCHEDULER = {"xla_cpu_enable_concurrency_optimized_scheduler": False}
# grain's default read-ahead (16 threads, 500 batches) is sized for remote disks: on a local store it holds
# hundreds of MB of batches and runs 16 threads against the loop's GIL, while two threads stay far ahead of a step.
SMALL_READ_AHEAD = {"num_threads": 2, "prefetch_buffer_size": 8}
BACKGROUND_NICENESS = 19  # the lowest priority: the background split runs only where a core would idle


@dataclasses.dataclass(frozen=True)
class Tuning:
    """Each knob of `nsjax.runtime.config.KNOBS`, decided on or off for this process's backend."""

    huge_pages: bool
    init_compile_level_1: bool
    sequential_scheduler: bool
    small_read_ahead: bool
    nice_background_split: bool
    compile_ahead: bool

    def init_compiler_options(self) -> dict | None:
        """The initialisation's compile options (None: XLA's defaults)."""
        return dict(INIT_LEVEL_1) if self.init_compile_level_1 else None

    def step_compiler_options(self) -> dict | None:
        """The train step's compile options (None: XLA's defaults, also where this XLA lacks the option)."""
        if not self.sequential_scheduler or not xla_knows(tuple(SEQUENTIAL_SCHEDULER.items())):
            return None
        return dict(SEQUENTIAL_SCHEDULER)

    def read_options(self) -> dict:
        """Keyword arguments of `grain.ReadOptions` for the train batches ({}: grain's defaults)."""
        return dict(SMALL_READ_AHEAD) if self.small_read_ahead else {}

    def background_niceness(self) -> int:
        """The increment of the background split process's niceness (0: the caller's priority)."""
        return BACKGROUND_NICENESS if self.nice_background_split else 0


def decide(section=None, backend: str | None = None) -> Tuning:
    """The knobs of a config's `runtime` section (None: all "auto") on `backend` (None: jax's default backend)."""
    backend = jax.default_backend() if backend is None else backend
    return Tuning(**runtime_config.decisions(section, backend))


@functools.cache
def xla_knows(options: tuple) -> bool:
    """Whether this XLA compiles with `options` ((name, value) pairs), tried on a trivial program."""
    try:
        jax.jit(lambda x: x + 1, compiler_options=dict(options)).lower(np.float32(0)).compile()
    except Exception:  # noqa: BLE001 - XLA reports an unknown option as an INVALID_ARGUMENT runtime error
        return False
    return True
