"""Oriented-box geometry of the collision metric, vectorised.

Every function here is pure elementwise array code that runs unchanged on
numpy arrays (float64, the evaluation path) and on JAX arrays or tracers
(under `jax.jit`, for use inside a model or a loss): the array module is
picked from the inputs. Boxes are (..., 5) = (x, y, length, width, yaw):
centre in metres, length along the heading, width across it, yaw in
radians counter-clockwise from +x (the ego frame: x forward, y left).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

# nuScenes ego footprint used by ST-P3 / UniAD / VAD / SparseDrive / MomAD.
EGO_LENGTH = 4.084  # m, along the heading
EGO_WIDTH = 1.85  # m
# Trajectory points are the rear-axle-ish reference; the box centre sits
# 0.5 m ahead of it along the heading (UniAD's offset, kept by the others).
EGO_FORWARD_OFFSET = 0.5  # m
# Plans whose first and last points are closer than this are "stationary":
# their finite-difference heading is noise, so the box points straight ahead.
STATIONARY_DISTANCE = 0.5  # m
STRAIGHT_AHEAD_YAW = 0.0  # rad; +x is forward in the ego frame
# Gaps up to this count as touching, so that exactly touching boxes still
# touch after the round-off of rotating them; far below any physical size.
TOUCH_TOLERANCE = 1e-9  # m


def _scoped(fn):
    """Runs `fn` inside `jax.named_scope(fn.__name__)` so profiles read by name."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with jax.named_scope(fn.__name__):
            return fn(*args, **kwargs)

    return wrapper


def _xp(*arrays):
    """jax.numpy when any input is a JAX array or tracer, else numpy."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


@_scoped
def trajectory_headings(
    traj,
    *,
    stationary_distance: float = STATIONARY_DISTANCE,
    straight_yaw: float = STRAIGHT_AHEAD_YAW,
):
    """Heading of each trajectory point from its neighbours.

    The ego's current position (the origin of the ego frame) is prepended,
    then point k gets the direction of the central difference
    p[k+1] - p[k-1] (p[-1] = origin) and the last point the backward
    difference p[T-1] - p[T-2]. When the first and last points are less than
    `stationary_distance` apart the whole plan gets `straight_yaw`.

    Args:
      traj: (..., T, 2) positions, m, in the current ego frame.
    Returns:
      (..., T) yaw, rad.
    """
    xp = _xp(traj)
    zeros = xp.zeros(traj.shape[:-2] + (1, 2), dtype=traj.dtype)
    pts = xp.concatenate([zeros, traj], axis=-2)  # (..., T+1, 2)
    central = pts[..., 2:, :] - pts[..., :-2, :]  # (..., T-1, 2)
    last = pts[..., -1:, :] - pts[..., -2:-1, :]  # (..., 1, 2)
    delta = xp.concatenate([central, last], axis=-2)
    yaw = xp.arctan2(delta[..., 1], delta[..., 0])
    span = traj[..., -1, :] - traj[..., 0, :]
    stationary = xp.sqrt(xp.sum(span * span, axis=-1)) < stationary_distance
    return xp.where(stationary[..., None], xp.asarray(straight_yaw, dtype=yaw.dtype), yaw)


@_scoped
def ego_boxes(
    traj,
    *,
    length: float = EGO_LENGTH,
    width: float = EGO_WIDTH,
    forward_offset: float = EGO_FORWARD_OFFSET,
    stationary_distance: float = STATIONARY_DISTANCE,
):
    """The ego footprint at each point of a plan.

    Args:
      traj: (..., T, 2) positions, m, in the current ego frame.
    Returns:
      (..., T, 5) boxes (x, y, length, width, yaw) with the centre pushed
      `forward_offset` along the heading of `trajectory_headings`.
    """
    xp = _xp(traj)
    yaw = trajectory_headings(traj, stationary_distance=stationary_distance)
    cx = traj[..., 0] + forward_offset * xp.cos(yaw)
    cy = traj[..., 1] + forward_offset * xp.sin(yaw)
    full = xp.ones_like(cx)
    return xp.stack([cx, cy, length * full, width * full, yaw], axis=-1)


@_scoped
def boxes_intersect(a, b, *, tolerance: float = TOUCH_TOLERANCE):
    """Whether oriented boxes overlap or touch (separating axis theorem).

    Two rectangles are disjoint iff their projections on one of the four edge
    normals are separated by a gap > `tolerance`; touching (gap 0) counts as
    intersecting, as shapely's `intersects` does.

    Args:
      a, b: (..., 5) boxes (x, y, length, width, yaw), broadcastable against
        each other; lengths and widths must be positive.
    Returns:
      (...) bool, the broadcast shape.
    """
    xp = _xp(a, b)
    ca, sa = xp.cos(a[..., 4]), xp.sin(a[..., 4])
    cb, sb = xp.cos(b[..., 4]), xp.sin(b[..., 4])
    la, wa = 0.5 * a[..., 2], 0.5 * a[..., 3]  # half extents
    lb, wb = 0.5 * b[..., 2], 0.5 * b[..., 3]
    tx = b[..., 0] - a[..., 0]
    ty = b[..., 1] - a[..., 1]
    # |cos| and |sin| of the relative yaw give every cross projection.
    cos_d = xp.abs(cb * ca + sb * sa)
    sin_d = xp.abs(sb * ca - cb * sa)
    # Axis u = a's heading, v = a's normal, p = b's heading, q = b's normal.
    gap_u = xp.abs(tx * ca + ty * sa) - (la + lb * cos_d + wb * sin_d)
    gap_v = xp.abs(ty * ca - tx * sa) - (wa + lb * sin_d + wb * cos_d)
    gap_p = xp.abs(tx * cb + ty * sb) - (lb + la * cos_d + wa * sin_d)
    gap_q = xp.abs(ty * cb - tx * sb) - (wb + la * sin_d + wa * cos_d)
    gap = xp.maximum(xp.maximum(gap_u, gap_v), xp.maximum(gap_p, gap_q))
    return gap <= tolerance


@_scoped
def trajectory_collisions(
    traj,
    agent_boxes,
    agent_valid,
    *,
    length: float = EGO_LENGTH,
    width: float = EGO_WIDTH,
    forward_offset: float = EGO_FORWARD_OFFSET,
    stationary_distance: float = STATIONARY_DISTANCE,
    tolerance: float = TOUCH_TOLERANCE,
):
    """Whether the ego box at each step overlaps any valid agent box of that step.

    Args:
      traj: (..., T, 2) plan, m, current ego frame.
      agent_boxes: (..., T, A, 5) agents' boxes at each future step, same frame.
      agent_valid: (..., T, A) bool.
    Returns:
      (..., T) bool.
    """
    xp = _xp(traj, agent_boxes, agent_valid)
    ego = ego_boxes(
        traj, length=length, width=width, forward_offset=forward_offset, stationary_distance=stationary_distance
    )[..., None, :]
    if xp is jnp:
        hit = boxes_intersect(ego, agent_boxes, tolerance=tolerance)
        return xp.any(hit & agent_valid, axis=-1)
    # numpy: boxes whose circumscribed circles are apart cannot touch, so the
    # exact test runs only on the few pairs that pass this cheap bound.
    shape = np.broadcast_shapes(ego.shape[:-1], agent_boxes.shape[:-1], agent_valid.shape)
    la, wa = agent_boxes[..., 2], agent_boxes[..., 3]
    # The 1 um margin keeps the bound conservative against round-off in sqrt.
    reach = 0.5 * (math.hypot(length, width) + np.sqrt(la * la + wa * wa)) + tolerance + 1e-6
    dx = agent_boxes[..., 0] - ego[..., 0]
    dy = agent_boxes[..., 1] - ego[..., 1]
    near = np.broadcast_to(agent_valid, shape) & (dx * dx + dy * dy <= reach * reach)
    if near.size and near.mean() > 0.25:  # crowded: gathering the pairs costs more than testing them all
        return np.any(boxes_intersect(ego, agent_boxes, tolerance=tolerance) & near, axis=-1)
    idx = np.nonzero(near)
    pick = lambda x: np.broadcast_to(x, shape + (5,))[idx]  # noqa: E731
    hit = np.zeros(shape, dtype=bool)
    hit[idx] = boxes_intersect(pick(ego), pick(agent_boxes), tolerance=tolerance)
    return hit.any(axis=-1)
