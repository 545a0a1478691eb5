"""Left-right mirroring of planning samples: a scene reflected across the ego's heading axis.

Every ego-frame quantity has y -> -y and yaw -> -yaw; the navigation command and
the lateral decision actions swap sides (`left` <-> `right`,
`change_lane_left` <-> `change_lane_right`, ...). The bicycle model and every
loss are symmetric under this reflection, so a mirrored sample is a valid
training sample of a scene that was never driven: it doubles the motions the
planner sees (on the ego split, a left turn teaches the right one).

`ego_pose` is the global pose and stays as it is: only evaluation (TPC's
"scene" mode) reads it, never training.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from nsjax import types, vocab

_SWAP = {"left": "right", "right": "left"}


def _mirrored_codes(names: tuple[str, ...]) -> np.ndarray:
    """(len(names),) int32: the code of each name with its side swapped (itself when it has none)."""

    def swap(name: str) -> str:
        parts = name.split("_")
        return "_".join(_SWAP.get(p, p) for p in parts)

    return np.asarray([names.index(swap(n)) for n in names], np.int32)


MIRRORED_COMMAND = _mirrored_codes(vocab.COMMANDS)
MIRRORED_ACTION = _mirrored_codes(vocab.ACTIONS)


def _flip_y(xy: jnp.ndarray, flip: jnp.ndarray) -> jnp.ndarray:
    """xy (..., 2) with y negated where flip (broadcast over the trailing dims) is True."""
    f = jnp.reshape(flip, flip.shape + (1,) * (xy.ndim - flip.ndim))
    return xy * jnp.where(f, jnp.asarray([1.0, -1.0], xy.dtype), jnp.asarray([1.0, 1.0], xy.dtype))


def _flip_sign(x: jnp.ndarray, flip: jnp.ndarray) -> jnp.ndarray:
    f = jnp.reshape(flip, flip.shape + (1,) * (x.ndim - flip.ndim))
    return jnp.where(f, -x, x)


def _swap_codes(codes: jnp.ndarray, table: np.ndarray, flip: jnp.ndarray) -> jnp.ndarray:
    safe = jnp.clip(codes, 0, len(table) - 1)  # padding codes (e.g. -1) stay as they are below
    swapped = jnp.where((codes >= 0) & (codes < len(table)), jnp.asarray(table)[safe], codes)
    return jnp.where(flip, swapped, codes).astype(codes.dtype)


def _boxes(b: types.Boxes, flip: jnp.ndarray) -> types.Boxes:
    return b.replace(center=_flip_y(b.center, flip), yaw=_flip_sign(b.yaw, flip))


def _trajectory(t: types.Trajectory, flip: jnp.ndarray) -> types.Trajectory:
    return t.replace(xy=_flip_y(t.xy, flip), yaw=_flip_sign(t.yaw, flip))


def mirror(sample: types.Sample, decision: types.Decision, flip: jnp.ndarray) -> tuple[types.Sample, types.Decision]:
    """sample (B, ...), decision (B,), flip (B,) bool -> both with the flipped rows mirrored left-right."""
    agents = sample.agents
    mirrored = sample.replace(
        ego_history=_trajectory(sample.ego_history, flip),
        ego_state=sample.ego_state.replace(yaw_rate=_flip_sign(sample.ego_state.yaw_rate, flip)),
        future=_trajectory(sample.future, flip),
        command=_swap_codes(sample.command, MIRRORED_COMMAND, flip),
        agents=agents.replace(boxes=_boxes(agents.boxes, flip), velocity=_flip_y(agents.velocity, flip)),
        future_boxes=_boxes(sample.future_boxes, flip),
        map=sample.map.replace(points=_flip_y(sample.map.points, flip)),
    )
    return mirrored, decision.replace(action=_swap_codes(decision.action, MIRRORED_ACTION, flip))
