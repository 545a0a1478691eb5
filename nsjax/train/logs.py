"""Training logs: JSON lines and TensorBoard event files."""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np

from nsjax.train import events


class MetricsLogger:
    """Writes one JSON line and one TensorBoard scalar set per log step."""

    def __init__(self, workdir, *, enabled: bool = True, resume_step: int | None = None):
        self.enabled = enabled
        self.path = pathlib.Path(workdir) / "logs" / "metrics.jsonl"
        self._tb = None
        if enabled:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if resume_step is not None:
                self._drop_after(resume_step)
            self._tb = events.EventWriter(pathlib.Path(workdir) / "tensorboard")

    def _drop_after(self, step: int) -> None:
        """A resumed run redoes the steps after its checkpoint: drop their old lines (atomic rewrite)."""
        if not self.path.is_file():
            return
        lines = self.path.read_text().splitlines(keepends=True)
        keep = [line for line in lines if _step_of(line) is not None and _step_of(line) <= step]
        if len(keep) != len(lines):
            tmp = self.path.with_suffix(".jsonl.tmp")
            tmp.write_text("".join(keep))
            tmp.replace(self.path)

    def write(self, step: int, scalars: dict[str, float]) -> None:
        if not self.enabled:
            return
        clean = {k: float(v) for k, v in scalars.items()}
        with open(self.path, "a") as f:
            f.write(
                json.dumps({"step": step, **{k: (v if math.isfinite(v) else str(v)) for k, v in clean.items()}}) + "\n"
            )
        self._tb.add_scalars(step, clean)
        self._tb.flush()

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def _step_of(line: str) -> int | None:
    try:
        return int(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):
        return None  # a line cut by a crash mid-write: dropped with the redone steps


class TrainingDiverged(RuntimeError):
    """A loss or norm became NaN or infinite."""


def check_finite(step: int, scalars: dict[str, float]) -> None:
    bad = {k: v for k, v in scalars.items() if not np.isfinite(v)}
    if bad:
        raise TrainingDiverged(f"non-finite values at step {step}: {bad}; stopping (last good checkpoint is kept)")
