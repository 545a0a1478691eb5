"""A 6 s horizon (data.num_future = 12 keyframes at 0.5 s) end to end: the store, the planner, the metrics
at 1-6 s on both protocols, and the simulator tracking 12-point plans."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from nsjax import configs, losses, metrics, model as model_lib, types, vocab
from nsjax.data import convert, store as store_lib
from nsjax.data.scene import SceneLog, Shapes, scene_records
from nsjax.evaluate import predict, run
from nsjax.metrics import geometry
from nsjax.sim import dynamics, loop, metrics as sim_metrics, policies, world

T = 12  # future keyframes: 6 s at 0.5 s
SECONDS = 10.0  # s of the synthetic scene: 20 keyframes, the last 12 with fewer than 12 future ones


def tiny_config():
    c = configs.default()
    c.data.num_future = T
    c.model.d_model, c.model.num_heads, c.model.decoder_layers = 32, 2, 1
    c.train.allow_pooled_anchors = True  # one scene need not contain every command
    return c


@pytest.fixture(scope="module")
def store12(tmp_path_factory):
    c = tiny_config()
    out = convert.synthetic_store(
        tmp_path_factory.mktemp("h6"), num_scenes=1, seed=0, seconds=SECONDS, config=c.data, progress=False
    )
    return store_lib.open_store(out)


@pytest.fixture(scope="module")
def planner(store12):
    c = tiny_config()
    anchors = model_lib.fit_anchors(c, store12.path)
    return c, model_lib.build_model(c, anchors)


def no_decision(n: int) -> types.Decision:
    zeros = np.zeros(n, np.int32)
    return types.Decision(action=zeros, speed=zeros, tier=zeros, valid=np.zeros(n, bool))


def test_a_12_point_store_masks_the_steps_past_the_log(store12):
    s = store12.samples(np.arange(len(store12)))
    n = len(store12)
    assert store12.manifest["shapes"]["num_future"] == T
    assert np.asarray(s.future.xy).shape == (n, T, 2) and np.asarray(s.future_boxes.valid).shape[:2] == (n, T)
    valid = np.asarray(s.future.valid)
    # frame i of a K-keyframe log has min(T, K - 1 - i) future keyframes, the valid ones first
    np.testing.assert_array_equal(valid.sum(axis=1), np.minimum(T, n - 1 - np.arange(n)))
    np.testing.assert_array_equal(valid, np.arange(T)[None] < valid.sum(axis=1)[:, None])
    assert not np.asarray(s.future.xy)[~valid].any()
    assert int(valid.all(axis=1).sum()) == n - T


def test_a_12_point_store_is_the_6_point_one_with_a_longer_future(store12, tmp_path):
    """The same log converted at T = 6: every field but the future's equal, the future's first 6 steps too."""
    six = configs.default().data
    convert.convert_source(
        "synthetic", tmp_path / "store6", config=six, input_path=store12.path.parent / "nuscenes", progress=False
    )
    store6 = store_lib.open_store(tmp_path / "store6")
    a, b = (jax.tree_util.tree_leaves_with_path(s.samples(np.arange(len(s)))) for s in (store6, store12))
    assert len(store6) == len(store12) and len(a) == len(b)
    for (path, x), (_, y) in zip(a, b):
        x, y = np.asarray(x), np.asarray(y)
        name = jax.tree_util.keystr(path)
        if name.startswith((".future.", ".future_boxes.")):
            np.testing.assert_array_equal(y[:, :6], x, err_msg=name)
        else:
            np.testing.assert_array_equal(y, x, err_msg=name)  # the command too: read at 3 s either way


def test_the_command_reads_the_gt_at_3_s_however_long_the_future():
    """A log driving straight for 3 s, then 1 m left per keyframe: the frame at its start goes straight at T = 6
    and at T = 12 (its 6 s pose, 6 m left, would say "left")."""
    k = 16
    y = np.where(np.arange(k) > 6, np.arange(k) - 6.0, 0.0)
    log = SceneLog(
        scene_token="s",
        scene_name="s",
        source="test",
        sample_tokens=[f"s-{i}" for i in range(k)],
        timestamps=0.5 * np.arange(k),
        ego_xy=np.stack([5.0 * np.arange(k), y], axis=-1),
        ego_yaw=np.zeros(k),
        map=None,
    )
    for steps in (6, 12):
        first = scene_records(log, 0, Shapes(num_future=steps))[0]
        assert int(first["command"]) == vocab.COMMANDS.index("straight"), steps
        assert float(first["future.xy"][-1, 1]) == pytest.approx(0.0 if steps == 6 else 6.0)


def test_the_planner_plans_12_points_under_jit(store12, planner):
    config, model = planner
    assert config.model.horizon == T  # the decoder and the KBM rollout follow data.num_future
    s = store12.samples(np.arange(8))
    plan = predict.make_forward(model)(s, no_decision(8))
    chosen, modes = np.asarray(plan.chosen), np.asarray(plan.modes)
    assert chosen.shape == (8, T, 2) and modes.shape == (8, 3 * config.model.modes_per_command, T, 2)
    assert np.isfinite(modes).all()
    # an untrained planner rolls out the CTRA prior: forward, not standing still, past 3 s
    assert (chosen[:, -1, 0] > chosen[:, 5, 0] - 1e-3).all()
    total, parts = jax.jit(lambda p, x: losses.total_loss(p, x, no_decision(8), config.loss))(plan, s)
    assert np.isfinite(float(total)) and set(parts) >= {"trajectory", "total"}


def constructed_case():
    """Two frames of one scene planning straight ahead at 5 m/s for 6 s; the GT drifts left 0.5 m per step
    (L2 at step k: 0.5 (k + 1) m). Frame 0 has a full 6 s future and an agent on its plan at step 9 (5 s),
    away from its GT; frame 1's log ends after 4 s (8 valid steps), no agents."""
    t = 0.5 * np.arange(1, T + 1)
    plan = np.stack([5.0 * t, np.zeros(T)], axis=-1)
    gt = plan + np.stack([np.zeros(T), 0.5 * np.arange(1, T + 1)], axis=-1)
    pred = np.stack([plan, plan])
    gt_xy = np.stack([gt, np.where(np.arange(T)[:, None] < 8, gt, 0.0)])
    gt_valid = np.stack([np.ones(T, bool), np.arange(T) < 8])
    boxes = np.zeros((2, T, 1, 5))
    boxes[..., 2:4] = (4.0, 1.85)
    boxes[0, 9, 0] = (plan[9, 0] + geometry.EGO_FORWARD_OFFSET, 0.0, 4.0, 1.85, 0.0)
    agent_valid = np.zeros((2, T, 1), bool)
    agent_valid[0, 9, 0] = True
    return dict(
        pred=pred,
        gt=gt_xy,
        gt_valid=gt_valid,
        agent_boxes=boxes,
        agent_valid=agent_valid,
        scene_index=np.zeros(2, np.int64),
    )


def test_metrics_at_1_to_6_s_equal_the_hand_derived_values():
    case = constructed_case()
    hits = jax.jit(geometry.trajectory_collisions)(case["pred"][0], case["agent_boxes"][0], case["agent_valid"][0])
    np.testing.assert_array_equal(np.asarray(hits), np.arange(T) == 9)  # the box kernel under jit: step 9 only
    stp3 = metrics.evaluate_planning(**case, protocol="stp3")
    uniad = metrics.evaluate_planning(**case, protocol="uniad")
    assert stp3["provenance"]["horizons_s"] == [1, 2, 3, 4, 5, 6] and stp3["provenance"]["samples_evaluated"] == 1
    for h in range(1, 7):
        # stp3: frame 1 skipped; the running mean of 0.5 (k + 1) over the first 2h steps is (2h + 1) / 4
        assert stp3[f"l2_{h}s"] == pytest.approx((2 * h + 1) / 4)
        # the collision at step 9 (5 s) is one of the 2h steps from 5 s on, in percent of the one frame
        assert stp3[f"col_{h}s"] == pytest.approx(100.0 / (2 * h) if h >= 5 else 0.0)
        # uniad: both frames, the value at step 2h - 1; frame 1 adds 0 past its 8th step but still counts
        k = 2 * h - 1
        assert uniad[f"l2_{h}s"] == pytest.approx(0.5 * (k + 1) * (1 + (k < 8)) / 2)
        assert uniad[f"col_{h}s"] == pytest.approx(50.0 if k == 9 else 0.0)
    assert stp3["l2_avg"] == pytest.approx((0.75 + 1.25 + 1.75) / 3)  # "Avg" stays the mean of 1, 2, 3 s
    table = run.table1(stp3)
    assert table.splitlines()[0].split() == ["1s", "2s", "3s", "4s", "5s", "6s", "Avg."]
    assert run.horizons(stp3) == (1, 2, 3, 4, 5, 6)
    # the same frames planned 3 s: the 1-3 s columns of before, both frames evaluated
    short = metrics.evaluate_planning(
        **{k: v[:, :6] if k != "scene_index" else v for k, v in case.items()}, protocol="stp3"
    )
    assert run.horizons(short) == (1, 2, 3) and "l2_4s" not in short
    assert [short[f"l2_{h}s"] for h in (1, 2, 3)] == pytest.approx([0.75, 1.25, 1.75])


def test_the_tracker_follows_a_12_point_plan():
    t = 0.5 * np.arange(1, T + 1)
    plan = np.stack([8.0 * t, np.zeros(T)], axis=-1)[None]
    states, _ = dynamics.track_interval(np.array([8.0]), np.full((1, 2), np.nan), plan)
    np.testing.assert_allclose(np.asarray(states)[0, :, 0], 8.0 * 0.1 * np.arange(1, 6), atol=1e-3)
    whole, _ = dynamics.track_horizon(np.array([8.0]), np.full((1, 2), np.nan), plan, substeps=60)  # 6 s
    np.testing.assert_allclose(np.asarray(whole)[0, -1, :3], [48.0, 0.0, 8.0], atol=0.05)


def test_the_checked_planner_drives_12_point_plans_in_the_loop(store12, planner):
    config, model = planner
    scenes = world.load_scenes(store12)
    rollout = loop.simulate(scenes, policies.Planner(model, config, checked=True))[0]
    assert rollout.plans.shape == (rollout.stop - rollout.start, T, 2) and np.isfinite(rollout.plans).all()
    assert np.isfinite(rollout.ego).all() and all(isinstance(d, str) and "/" in d for d in rollout.decisions)
    assert 0.0 <= sim_metrics.score_scene(scenes[0], rollout)["score"] <= 1.0
    assert vocab.KEYFRAME_DT * T == pytest.approx(6.0)
