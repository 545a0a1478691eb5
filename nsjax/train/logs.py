"""Training logs: JSON lines and TensorBoard event files."""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np

from nsjax.train import events


class MetricsLogger:
    """Writes one JSON line and one TensorBoard scalar set per log step."""

    def __init__(self, workdir, *, enabled: bool = True):
        self.enabled = enabled
        self.path = pathlib.Path(workdir) / "logs" / "metrics.jsonl"
        self._tb = None
        if enabled:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._tb = events.EventWriter(pathlib.Path(workdir) / "tensorboard")

    def write(self, step: int, scalars: dict[str, float]) -> None:
        if not self.enabled:
            return
        clean = {k: float(v) for k, v in scalars.items()}
        with open(self.path, "a") as f:
            f.write(json.dumps({"step": step, **{k: (v if math.isfinite(v) else str(v)) for k, v in clean.items()}}) + "\n")
        self._tb.add_scalars(step, clean)
        self._tb.flush()

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


class TrainingDiverged(RuntimeError):
    """A loss or norm became NaN or infinite."""


def check_finite(step: int, scalars: dict[str, float]) -> None:
    bad = {k: v for k, v in scalars.items() if not np.isfinite(v)}
    if bad:
        raise TrainingDiverged(f"non-finite values at step {step}: {bad}; stopping (last good checkpoint is kept)")
