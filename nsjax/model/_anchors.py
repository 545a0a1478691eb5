"""Mode anchors: k-means over training GT trajectories, per navigation command.

As in SparseDrive, each command's planning modes start from the centroids of
a k-means clustering of the ground-truth future trajectories that carry that
command; the anchors seed the mode queries (their positional embedding), so
mode m of command c specialises to trajectories like anchor (c, m).
Plain numpy: fitted once, offline, before training.
"""

from __future__ import annotations

import numpy as np

from nsjax import vocab


class AnchorFitError(ValueError):
    """The trajectories given to `fit_mode_anchors` cannot be clustered as asked."""


def _kmeans_pp_init(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding: each next centre drawn with probability ~ squared distance."""
    centres = [x[rng.integers(len(x))]]
    d2 = np.sum((x - centres[0]) ** 2, axis=-1)
    for _ in range(1, k):
        total = d2.sum()
        # All remaining points coincide with a centre: any point will do.
        i = rng.choice(len(x), p=d2 / total) if total > 0 else rng.integers(len(x))
        centres.append(x[i])
        d2 = np.minimum(d2, np.sum((x - x[i]) ** 2, axis=-1))
    return np.stack(centres)


def kmeans(
    x: np.ndarray, k: int, *, seed: int | tuple[int, ...], num_iters: int = 100, tol: float = 1e-7
) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding. x (N, F) -> centres (k, F), deterministic given seed."""
    if len(x) < k:
        raise AnchorFitError(f"k-means needs at least k={k} points, got {len(x)}")
    rng = np.random.default_rng(seed)
    centres = _kmeans_pp_init(x, k, rng)
    for _ in range(num_iters):
        d2 = np.sum((x[:, None, :] - centres[None, :, :]) ** 2, axis=-1)  # (N, k)
        assign = np.argmin(d2, axis=-1)
        new = centres.copy()
        for j in range(k):
            members = x[assign == j]
            if len(members):
                new[j] = members.mean(axis=0)
            else:  # an emptied cluster restarts at the point worst served
                new[j] = x[np.argmax(np.min(d2, axis=-1))]
        shift = np.max(np.abs(new - centres))
        centres = new
        if shift <= tol:
            break
    return centres


def fit_mode_anchors(
    future_xy,
    future_valid,
    command,
    *,
    modes_per_command: int,
    seed: int,
    num_iters: int = 100,
    allow_pooled: bool = False,
) -> np.ndarray:
    """Clusters GT future trajectories into `modes_per_command` anchors per command.

    Only fully valid futures take part. Within a command, anchors are ordered
    by their final lateral offset (y, left positive), then final x, so mode
    indices read right-to-left the same way in every fit.

    Args:
      future_xy: (N, T, 2) m, GT future positions in each sample's ego frame.
      future_valid: (N, T) bool.
      command: (N,) int, `vocab.COMMANDS` code of each sample.
      modes_per_command: K clusters per command.
      seed: k-means++ seed (command c uses the stream (seed, c)).
      num_iters: Lloyd iterations at most.
      allow_pooled: a command with fewer than K valid trajectories takes its
        anchors from a clustering of all commands' trajectories instead of
        raising (for tiny smoke data sets).

    Returns:
      (NUM_COMMANDS * K, T, 2) float32 anchors; row c * K + k is mode k of
      command c, the layout of `Planner`'s modes.
    """
    xy = np.asarray(future_xy, np.float64)
    valid = np.asarray(future_valid, bool)
    cmd = np.asarray(command)
    if xy.ndim != 3 or xy.shape[-1] != 2:
        raise AnchorFitError(f"future_xy must be (N, T, 2); got {xy.shape}")
    if valid.shape != xy.shape[:2]:
        raise AnchorFitError(f"future_valid shape {valid.shape} != future_xy (N, T) {xy.shape[:2]}")
    if cmd.shape != xy.shape[:1]:
        raise AnchorFitError(f"command shape {cmd.shape} != (N,) = {xy.shape[:1]}")
    if modes_per_command < 1:
        raise AnchorFitError(f"modes_per_command must be >= 1; got {modes_per_command}")
    bad = ~np.isin(cmd, np.arange(vocab.NUM_COMMANDS))
    if bad.any():
        raise AnchorFitError(
            f"command codes must lie in [0, {vocab.NUM_COMMANDS}); found {np.unique(cmd[bad]).tolist()}"
        )
    n, t = xy.shape[:2]
    full = valid.all(axis=-1) & np.isfinite(xy).all(axis=(1, 2))
    flat = xy.reshape(n, t * 2)
    k = modes_per_command
    pooled = None
    anchors = []
    for c in range(vocab.NUM_COMMANDS):
        x = flat[full & (cmd == c)]
        if len(x) < k:
            if not allow_pooled:
                raise AnchorFitError(
                    f"command {vocab.COMMANDS[c]!r} has {len(x)} fully valid GT trajectories, fewer than "
                    f"modes_per_command={k} (of {n} samples, {int(full.sum())} fully valid); "
                    "pass allow_pooled=True to fall back to all commands' trajectories"
                )
            if pooled is None:
                pooled = kmeans(flat[full], k, seed=(seed, vocab.NUM_COMMANDS), num_iters=num_iters)
            centres = pooled
        else:
            centres = kmeans(x, k, seed=(seed, c), num_iters=num_iters)
        centres = centres.reshape(k, t, 2)
        order = np.lexsort((centres[:, -1, 0], centres[:, -1, 1]))  # by final y, then final x
        anchors.append(centres[order])
    return np.concatenate(anchors, axis=0).astype(np.float32)
