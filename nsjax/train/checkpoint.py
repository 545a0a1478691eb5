"""The checkpoints moved to `nsjax.workdir.checkpoint`; this name stays while `nsjax.report` restores its
planner through it. New code imports `nsjax.workdir.checkpoint`."""

from __future__ import annotations

from nsjax.workdir.checkpoint import CheckpointError, load_planner, require_trained  # noqa: F401
