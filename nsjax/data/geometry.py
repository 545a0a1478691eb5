"""Planar geometry for the converters: frames, headings, polyline resampling.

All functions are vectorised numpy; angles in radians, lengths in metres.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def yaw_from_quaternion(q) -> float:
    """Yaw (rotation about z) of a (w, x, y, z) quaternion: the heading of its x axis."""
    w, x, y, z = (float(v) for v in q)
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def yaws_from_quaternions(q) -> np.ndarray:
    """(N,) yaw of each (w, x, y, z) quaternion of q (N, 4): `yaw_from_quaternion` over an array."""
    q = np.asarray(q, np.float64).reshape(-1, 4)
    w, x, y, z = q.T
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_from_yaw(yaw: float) -> list[float]:
    """(w, x, y, z) quaternion of a rotation by `yaw` about z."""
    return [float(np.cos(yaw / 2.0)), 0.0, 0.0, float(np.sin(yaw / 2.0))]


def rotation_matrix(q) -> np.ndarray:
    """(3, 3) rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def to_local(points, origin, yaw):
    """Global (..., 2) points into the frame at `origin` (2,) with heading `yaw` (x forward, y left)."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(points, np.float64) - np.asarray(origin, np.float64)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def rotate_to_local(vectors, yaw):
    """Global (..., 2) free vectors (velocities) into a frame with heading `yaw`."""
    return to_local(vectors, np.zeros(2), yaw)


def heading_from_motion(xy, *, min_step: float = 0.2) -> np.ndarray:
    """(K,) heading of a (K, 2) path from central differences of its positions.

    Where the ego moves less than `min_step` (m) across the difference window
    the heading is undefined by motion; it is carried over from the nearest
    moving frame (a stationary car keeps its heading). A path that never
    moves gets heading 0.
    """
    xy = np.asarray(xy, np.float64)
    k = len(xy)
    if k < 2:
        return np.zeros(k)
    d = np.empty_like(xy)
    d[1:-1] = xy[2:] - xy[:-2]
    d[0] = xy[1] - xy[0]
    d[-1] = xy[-1] - xy[-2]
    moving = np.linalg.norm(d, axis=-1) >= min_step
    yaw = np.arctan2(d[:, 1], d[:, 0])
    if not moving.any():
        return np.zeros(k)
    idx = np.where(moving, np.arange(k), -1)
    fwd = np.maximum.accumulate(idx)  # last moving frame at or before each frame
    first = int(np.argmax(moving))
    fwd = np.where(fwd < 0, first, fwd)
    return yaw[fwd]


def polyline_lengths(points) -> np.ndarray:
    """(N,) cumulative arc length of (N, 2) points, starting at 0."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=-1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample(points, num: int) -> np.ndarray:
    """(num, 2) points evenly spaced by arc length along a (N, 2) polyline."""
    points = np.asarray(points, np.float64)
    s = polyline_lengths(points)
    if s[-1] <= 0.0:
        return np.repeat(points[:1], num, axis=0)
    t = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=-1)


def cut_polyline(points, max_length: float) -> list[np.ndarray]:
    """Pieces of a (N, 2) polyline, each at most `max_length` m long, sharing end points."""
    points = np.asarray(points, np.float64)[:, :2]
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=-1) > 1e-6])
    points = points[keep]
    if len(points) < 2:
        return []
    s = polyline_lengths(points)
    n = max(1, int(np.ceil(s[-1] / max_length)))
    edges = np.linspace(0.0, s[-1], n + 1)
    pieces = []
    for a, b in zip(edges[:-1], edges[1:]):
        inner = (s > a) & (s < b)
        ts = np.concatenate([[a], s[inner], [b]])
        pieces.append(np.stack([np.interp(ts, s, points[:, 0]), np.interp(ts, s, points[:, 1])], axis=-1))
    return pieces


def cut_and_resample(points, max_length: float, num: int) -> np.ndarray:
    """(n, num, 2): a (N, 2) polyline cut into n pieces <= max_length m, each resampled to `num` points.

    Same result as `resample` over each piece of `cut_polyline`, in one
    vectorised interpolation along the whole line.
    """
    points = np.asarray(points, np.float64)[:, :2]
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=-1) > 1e-6])
    points = points[keep]
    if len(points) < 2:
        return np.zeros((0, num, 2))
    s = polyline_lengths(points)
    n = max(1, int(np.ceil(s[-1] / max_length)))
    edges = np.linspace(0.0, s[-1], n + 1)
    t = edges[:-1, None] + (edges[1:] - edges[:-1])[:, None] * np.linspace(0.0, 1.0, num)[None]
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=-1)
