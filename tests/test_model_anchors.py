"""nsjax.model.fit_mode_anchors: known clusters, masks, errors, and real nuScenes ego futures."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nsjax import model, vocab

T = 6


def clustered_futures(seed: int, per_cluster: int = 20, k: int = 3):
    """Per command, k well-separated straight-line groups (final positions 10 m apart) plus 0.1 m noise."""
    rng = np.random.default_rng(seed)
    steps = np.arange(1, T + 1)[:, None] / T
    xy, cmd, centres = [], [], {}
    for c in range(vocab.NUM_COMMANDS):
        ends = [np.array([10.0 + 10.0 * j, {0: 5.0, 1: -5.0, 2: 0.0}[c] + 3.0 * j]) for j in range(k)]
        centres[c] = np.stack([steps * e for e in ends])  # (k, T, 2)
        for e in ends:
            xy.append(steps * e + 0.1 * rng.normal(size=(per_cluster, T, 2)))
            cmd += [c] * per_cluster
    return np.concatenate(xy), np.array(cmd), centres


def test_recovers_known_clusters_ordered_by_final_lateral_offset():
    k = 3
    xy, cmd, centres = clustered_futures(0, k=k)
    valid = np.ones(xy.shape[:2], bool)
    # An outlier with one invalid step must not take part.
    xy = np.concatenate([xy, np.full((1, T, 2), 500.0)])
    valid = np.concatenate([valid, np.array([[True] * (T - 1) + [False]])])
    cmd = np.concatenate([cmd, [2]])
    anchors = model.fit_mode_anchors(xy, valid, cmd, modes_per_command=k, seed=0)
    assert anchors.shape == (3 * k, T, 2) and anchors.dtype == np.float32
    for c in range(vocab.NUM_COMMANDS):
        # The groups' lateral ends increase with j, so the sorted anchors line up with them.
        np.testing.assert_allclose(anchors[c * k : (c + 1) * k], centres[c], atol=0.06)
    again = model.fit_mode_anchors(xy, valid, cmd, modes_per_command=k, seed=0)
    np.testing.assert_array_equal(anchors, again)


def test_too_few_trajectories_raise_or_fall_back_to_pooled():
    xy, cmd, _ = clustered_futures(1, per_cluster=2, k=3)
    valid = np.ones(xy.shape[:2], bool)
    valid[cmd == 1] = False  # no fully valid "right" future left
    with pytest.raises(model.AnchorFitError, match="'right' has 0 fully valid"):
        model.fit_mode_anchors(xy, valid, cmd, modes_per_command=3, seed=0)
    anchors = model.fit_mode_anchors(xy, valid, cmd, modes_per_command=3, seed=0, allow_pooled=True)
    assert np.isfinite(anchors).all() and anchors.shape == (9, T, 2)
    # "right" takes the clustering of every fully valid future (left and straight), sorted the same way.
    pooled = model.kmeans(xy[valid.all(-1)].reshape(-1, T * 2), 3, seed=(0, vocab.NUM_COMMANDS)).reshape(3, T, 2)
    pooled = pooled[np.lexsort((pooled[:, -1, 0], pooled[:, -1, 1]))]
    np.testing.assert_allclose(anchors[3:6], pooled, rtol=1e-6)
    assert not np.allclose(anchors[3:6], anchors[0:3])


def test_bad_inputs_raise():
    xy = np.zeros((10, T, 2))
    with pytest.raises(model.AnchorFitError, match="future_valid shape"):
        model.fit_mode_anchors(xy, np.ones((10, T - 1), bool), np.zeros(10, int), modes_per_command=2, seed=0)
    with pytest.raises(model.AnchorFitError, match="command codes"):
        model.fit_mode_anchors(xy, np.ones((10, T), bool), np.full(10, 5), modes_per_command=2, seed=0)
    with pytest.raises(model.AnchorFitError, match=r"\(N, T, 2\)"):
        model.fit_mode_anchors(xy[..., :1], np.ones((10, T), bool), np.zeros(10, int), modes_per_command=2, seed=0)


def ego_futures_in_ego_frame(path, max_scenes: int | None = None):
    """GT futures (N, T, 2) of every keyframe with T future keyframes, in its own ego frame.

    Heading from motion (central difference), carried over while the car stands (< 0.5 m moved)."""
    data = json.loads(path.read_text())
    futures = []
    scenes = [s for group in data["scenes"].values() for s in group][:max_scenes]
    for scene in scenes:
        p = np.asarray(scene["trajectory"], np.float64)[:, :2]
        yaw = None
        for i in range(1, len(p) - T):
            d = p[i + 1] - p[i - 1]
            if np.hypot(*d) >= 0.5:
                yaw = np.arctan2(d[1], d[0])
            if yaw is None:
                continue
            c, s = np.cos(yaw), np.sin(yaw)
            rel = p[i + 1 : i + 1 + T] - p[i]
            futures.append(np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], -1))
    return np.stack(futures)


def test_anchors_of_real_nuscenes_train_futures(shared_data):
    from sklearn.cluster import KMeans

    xy = ego_futures_in_ego_frame(shared_data / "nuscenes-ego-trajectories" / "ego_trajectories_train.json")
    assert len(xy) > 20000
    cmd = vocab.command_from_lateral_offset(xy[:, -1, 1])
    k = 6
    anchors = model.fit_mode_anchors(xy, np.ones(xy.shape[:2], bool), cmd, modes_per_command=k, seed=0)
    left, right, straight = (anchors[vocab.code("command", c) * k :][:k] for c in ("left", "right", "straight"))
    # A centroid of futures ending >= 2 m left ends >= 2 m left (the set is convex), and so on.
    assert (
        np.all(left[:, -1, 1] >= 2.0) and np.all(right[:, -1, 1] <= -2.0) and np.all(np.abs(straight[:, -1, 1]) < 2.0)
    )
    assert np.all(np.diff(straight[:, -1, 1]) >= 0)  # ordered by final lateral offset
    # Straight modes span standing still to ~urban speed over 3 s.
    assert straight[:, -1, 0].min() < 8.0 and straight[:, -1, 0].max() > 20.0
    # Independent reference: scikit-learn's k-means on the straight futures; our inertia within 2 %.
    x = xy[cmd == vocab.code("command", "straight")].reshape(-1, T * 2)
    ref = KMeans(n_clusters=k, n_init=2, random_state=0).fit(x)
    ours = np.sum(np.min(((x[:, None, :] - straight.reshape(k, -1)[None]) ** 2).sum(-1), axis=1))
    assert ours <= 1.02 * ref.inertia_, (ours, ref.inertia_)
