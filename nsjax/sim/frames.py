"""Rigid 2-D frame changes between poses (x, y, yaw), on numpy arrays with any leading dims."""

from __future__ import annotations

import numpy as np


def wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def rotate(vectors, angle):
    """Rotates (..., 2) vectors counter-clockwise by `angle` (broadcast over the leading dims)."""
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    x, y = vectors[..., 0:1], vectors[..., 1:2]
    return np.concatenate([c * x - s * y, s * x + c * y], axis=-1)


def to_global(points, pose):
    """(..., 2) points in the frame of `pose` (3,) -> global."""
    pose = np.asarray(pose, np.float64)
    return rotate(np.asarray(points, np.float64), pose[2]) + pose[:2]


def to_local(points, pose):
    """(..., 2) global points -> the frame of `pose` (3,)."""
    pose = np.asarray(pose, np.float64)
    return rotate(np.asarray(points, np.float64) - pose[:2], -pose[2])


def change_frame(points, from_pose, to_pose):
    """(..., 2) points in the frame of `from_pose` -> the frame of `to_pose`."""
    return to_local(to_global(points, from_pose), to_pose)
