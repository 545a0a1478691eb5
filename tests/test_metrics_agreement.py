"""The vectorised metrics against the slow shapely reference, on random and real inputs, and under jax.jit."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import metrics_reference as ref
from nsjax.metrics import boxes_intersect, ego_boxes, evaluate_planning, trajectory_collisions, trajectory_headings

METRIC_KEYS = [f"{m}_{h}" for m in ("l2", "col", "tpc") for h in ("1s", "2s", "3s", "avg")]


def _compare(inputs, protocol, tpc_mode):
    got = evaluate_planning(**inputs, protocol=protocol, tpc_mode=tpc_mode)
    want = ref.reference_evaluate(**inputs, protocol=protocol, tpc_mode=tpc_mode)
    for key in METRIC_KEYS:
        assert got[key] == pytest.approx(want[key], rel=1e-9, abs=1e-12, nan_ok=True), key
    assert got["provenance"]["samples_evaluated"] == want["samples_evaluated"]
    assert got["provenance"]["tpc_samples"] == want["tpc_samples"]
    return got


@pytest.mark.parametrize("protocol", ["stp3", "uniad"])
@pytest.mark.parametrize("tpc_mode", ["momad", "scene"])
@pytest.mark.parametrize("seed", [0, 1])
def test_agrees_with_shapely_reference_on_random_inputs(protocol, tpc_mode, seed):
    inputs = ref.random_inputs(np.random.default_rng(seed))
    got = _compare(inputs, protocol, tpc_mode)
    # The inputs do exercise the rules being compared.
    assert got["col_avg"] > 1.0 and got["provenance"]["gt_collision_steps"] > 0
    if protocol == "stp3":
        assert got["provenance"]["samples_skipped"] > 0


def test_agrees_with_reference_when_crowded():
    # Agents within 2.5 m of the GT: most pairs pass the circle bound, so the
    # numpy path tests every pair instead of gathering candidates.
    inputs = ref.random_inputs(np.random.default_rng(7), spread=2.5)
    got = _compare(inputs, "stp3", "momad")
    assert got["provenance"]["gt_collision_steps"] > 100


def test_boxes_intersect_matches_shapely_pairwise():
    rng = np.random.default_rng(3)
    n = 3000
    a = np.concatenate([rng.uniform(-3, 3, (n, 2)), rng.uniform(0.2, 5, (n, 2)), rng.uniform(-4, 4, (n, 1))], axis=1)
    b = np.concatenate([rng.uniform(-3, 3, (n, 2)), rng.uniform(0.2, 5, (n, 2)), rng.uniform(-4, 4, (n, 1))], axis=1)
    got = boxes_intersect(a, b)
    want = np.array([ref.box_polygon(*p).intersects(ref.box_polygon(*q)) for p, q in zip(a, b)])
    np.testing.assert_array_equal(got, want)
    assert 0.2 < want.mean() < 0.8  # both outcomes well represented


@pytest.fixture(scope="module")
def mini_scenes(shared_data):
    folder = shared_data / "nuscenes-mini-scenarionet"
    return [ref.load_mini_scene_samples(folder / f"sd_nuscenes_v1.0-mini_scene-{s}.pkl") for s in ("0061", "0553")]


def test_real_nuscenes_mini_scenes(mini_scenes):
    """Real agents: the logged ego never hits them; a plan swerving 2.5 m left does, and both codes agree."""
    a = max(s["agent_boxes"].shape[2] for s in mini_scenes)

    def pad(x, fill):
        width = [(0, 0)] * x.ndim
        width[2] = (0, a - x.shape[2])
        return np.pad(x, width, constant_values=fill)

    inputs = dict(
        gt=np.concatenate([s["gt"] for s in mini_scenes]),
        gt_valid=np.concatenate([s["gt_valid"] for s in mini_scenes]),
        agent_boxes=np.concatenate([pad(s["agent_boxes"], 1.0) for s in mini_scenes]),
        agent_valid=np.concatenate([pad(s["agent_valid"], False) for s in mini_scenes]),
        scene_index=np.concatenate([np.full(len(s["gt"]), i) for i, s in enumerate(mini_scenes)]),
        ego_pose=np.concatenate([s["ego_pose"] for s in mini_scenes]),
    )
    swerve = inputs["gt"] + np.array([0.0, 2.5]) * np.linspace(0.2, 1.0, 6)[None, :, None]
    on_gt = evaluate_planning(inputs["gt"], **inputs)
    assert on_gt["provenance"]["gt_collision_steps"] == 0
    assert on_gt["l2_avg"] == 0.0 and on_gt["col_avg"] == 0.0
    assert on_gt["provenance"]["samples_skipped"] == 2 * 6  # the last 6 keyframes of each scene
    for protocol, mode in (("stp3", "momad"), ("uniad", "scene")):
        got = _compare(dict(pred=swerve, **inputs), protocol, mode)
    assert got["col_avg"] > 0.0  # the swerving plan hits real parked cars / traffic


def test_real_scene_mode_tpc_of_logged_ego_is_small(shared_data):
    """Logged ego futures of consecutive val keyframes are the same points once compensated."""
    val = ref.load_val_ego_samples(shared_data)
    n = len(val["gt"])
    assert n == 6019
    no_agents = np.zeros((n, 6, 1, 5)), np.zeros((n, 6, 1), dtype=bool)
    scene = evaluate_planning(
        val["gt"],
        val["gt"],
        val["gt_valid"],
        *no_agents,
        val["scene_index"],
        tpc_mode="scene",
        ego_pose=val["ego_pose"],
    )
    momad = evaluate_planning(val["gt"], val["gt"], val["gt_valid"], *no_agents, val["scene_index"])
    assert scene["provenance"]["samples_evaluated"] == 6019 - 150 * 6
    # Moved into the next frame and shifted one step, the logged future of a
    # keyframe is exactly the next keyframe's logged future (any pose works);
    # MomAD's raw comparison sees every change of speed and heading instead.
    assert scene["tpc_avg"] < 1e-9
    assert scene["provenance"]["tpc_samples"] == 6019 - 150 * 7
    assert momad["tpc_avg"] > 0.2


# ----------------------------------------------------------------- under jit


def test_geometry_under_jit_matches_numpy_and_takes_batch_dims():
    inputs = ref.random_inputs(np.random.default_rng(5), n=40)
    traj, boxes, valid = inputs["pred"], inputs["agent_boxes"], inputs["agent_valid"]
    want = trajectory_collisions(traj, boxes, valid)
    f = jax.jit(trajectory_collisions)
    got = np.asarray(f(jnp.asarray(traj, jnp.float32), jnp.asarray(boxes, jnp.float32), jnp.asarray(valid)))
    # float32 may flip a pair that numpy (float64) finds within a millimetre of touching.
    ego = ego_boxes(traj)[..., None, :]
    near = np.zeros_like(want)
    for shift in (-1e-3, 1e-3):
        moved = boxes.copy()
        moved[..., 2:4] += 2 * shift
        near |= np.any(boxes_intersect(ego, moved) & valid, axis=-1) != want
    np.testing.assert_array_equal(got[~near], want[~near])
    assert near.mean() < 0.01
    np.testing.assert_allclose(
        np.asarray(jax.jit(trajectory_headings)(jnp.asarray(traj))), trajectory_headings(traj), atol=1e-4
    )
    # Batch dims () and (2, 1) give the same per-plan answers.
    single = np.asarray(f(jnp.asarray(traj[0]), jnp.asarray(boxes[0]), jnp.asarray(valid[0])))
    np.testing.assert_array_equal(single, got[0])
    pair = f(jnp.asarray(traj[:2])[:, None], jnp.asarray(boxes[:2])[:, None], jnp.asarray(valid[:2])[:, None])
    assert pair.shape == (2, 1, 6)
    np.testing.assert_array_equal(np.asarray(pair)[:, 0], got[:2])


def test_boxes_intersect_under_jit_touching():
    a = jnp.array([0.0, 0.0, 2.0, 2.0, 0.0])
    b = jnp.array([[2.0, 2.0, 2.0, 2.0, 0.0], [2.0, 0.0, 2.0, 2.0, math.pi / 2], [2.1, 2.0, 2.0, 2.0, 0.0]])
    np.testing.assert_array_equal(np.asarray(jax.jit(boxes_intersect)(a, b)), [True, True, False])
