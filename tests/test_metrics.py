"""Hand-computed cases for every rule of the nuScenes planning metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nsjax.metrics import (
    MetricsInputError,
    boxes_intersect,
    evaluate_planning,
    get_section,
    trajectory_collisions,
    trajectory_headings,
)

T = 6


def _straight(n, step=2.0, y=0.0):
    """(n, T, 2) plans moving `step` m per step along +x at lateral offset y."""
    x = step * np.arange(1, T + 1, dtype=np.float64)
    return np.broadcast_to(np.stack([x, np.full(T, y)], axis=-1), (n, T, 2)).copy()


def _no_agents(n, a=1):
    return np.tile(np.array([0.0, 0.0, 1.0, 1.0, 0.0]), (n, T, a, 1)), np.zeros((n, T, a), dtype=bool)


def _run(pred, gt, gt_valid=None, boxes=None, valid=None, scene=None, **kw):
    n = len(pred)
    if boxes is None:
        boxes, valid = _no_agents(n)
    gt_valid = np.ones((n, T), dtype=bool) if gt_valid is None else gt_valid
    scene = np.zeros(n, dtype=np.int64) if scene is None else scene
    return evaluate_planning(pred, gt, gt_valid, boxes, valid, scene, **kw)


# --------------------------------------------------------------------------- L2


def _l2_case():
    gt = _straight(2)
    pred = gt.copy()
    pred[0, :, 1] += [1, 2, 3, 4, 5, 6]  # per-step errors of sample 0
    pred[1, :, 1] -= [3, 2, 1, 0, 1, 2]  # of sample 1 -> mean [2, 2, 2, 2, 3, 4]
    return pred, gt


def test_l2_running_mean_over_horizons():
    r = _run(*_l2_case())
    assert r["l2_1s"] == pytest.approx(2.0)
    assert r["l2_2s"] == pytest.approx(2.0)
    assert r["l2_3s"] == pytest.approx(15.0 / 6.0)
    assert r["l2_avg"] == pytest.approx((2.0 + 2.0 + 2.5) / 3.0)
    assert r["per_step"]["l2"] == pytest.approx([2, 2, 2, 2, 3, 4])


def test_uniad_single_step_values():
    r = _run(*_l2_case(), protocol="uniad")
    assert (r["l2_1s"], r["l2_2s"], r["l2_3s"]) == pytest.approx((2.0, 2.0, 4.0))
    assert r["l2_avg"] == pytest.approx(8.0 / 3.0)
    assert r["provenance"]["protocol"] == "uniad"


def test_partially_valid_samples_are_skipped_in_stp3_and_masked_in_uniad():
    pred, gt = _l2_case()
    pred = np.concatenate([pred, _straight(1, y=100.0)])  # a third sample, 100 m off
    gt = np.concatenate([gt, _straight(1)])
    gt_valid = np.ones((3, T), dtype=bool)
    gt_valid[2, 4:] = False  # its last two GT steps are missing
    r = _run(pred, gt, gt_valid)
    assert r["l2_3s"] == pytest.approx(2.5)  # unchanged: the sample is skipped
    assert r["provenance"]["samples_evaluated"] == 2
    assert r["provenance"]["samples_skipped"] == 1
    u = _run(pred, gt, gt_valid, protocol="uniad")
    # Steps 0..3 of sample 2 count with error 100; steps 4, 5 count as 0; N = 3.
    assert (u["l2_1s"], u["l2_2s"]) == pytest.approx(((2 + 2 + 100) / 3.0, (4 + 0 + 100) / 3.0))
    assert u["per_step"]["l2"] == pytest.approx(
        [(1 + 3 + 100) / 3, (2 + 2 + 100) / 3, (3 + 1 + 100) / 3, (4 + 0 + 100) / 3, (5 + 1) / 3, (6 + 2) / 3]
    )
    assert u["l2_3s"] == pytest.approx(8.0 / 3.0)
    assert u["provenance"]["samples_skipped"] == 0


# -------------------------------------------------------------------- collision


def test_collision_excludes_gt_collisions_and_divides_by_all_samples():
    """Four samples driving +x at 2 m/step; per-step box hits are placed by hand.

    A: plan == GT, an agent on both at step 3 (GT collides: not counted).
    B: plan on the agent at step 3, GT 10 m to the right (counted).
    C: no agents.  D: an agent only on the GT at step 4 (nothing counted).
    """
    pred = _straight(4)
    gt = pred.copy()
    gt[1, :, 1] = -10.0
    gt[3, :, 1] = 5.0
    boxes, valid = _no_agents(4)
    for i, k, y in ((0, 3, 0.0), (1, 3, 0.0), (3, 4, 5.0)):
        boxes[i, k, 0] = [2.0 * (k + 1) + 0.5, y, 1.0, 1.0, 0.0]
        valid[i, k, 0] = True
    r = _run(pred, gt, boxes=boxes, valid=valid)
    assert r["per_step"]["col"] == pytest.approx([0, 0, 0, 25.0, 0, 0])
    assert r["col_1s"] == pytest.approx(0.0)
    assert r["col_2s"] == pytest.approx(25.0 / 4)
    assert r["col_3s"] == pytest.approx(25.0 / 6)
    assert r["col_avg"] == pytest.approx((0 + 25.0 / 4 + 25.0 / 6) / 3)
    assert r["provenance"]["gt_collision_steps"] == 2
    u = _run(pred, gt, boxes=boxes, valid=valid, protocol="uniad")
    assert (u["col_1s"], u["col_2s"], u["col_3s"]) == pytest.approx((0.0, 25.0, 0.0))


def test_box_is_pushed_half_a_metre_forward():
    # Plan along +x; an agent box whose near edge is 2.542 m (+ a hair) ahead of
    # the point: hit only because the centre sits 0.5 m ahead (front at +2.542).
    traj = _straight(1)[0]
    boxes = np.zeros((T, 1, 5))
    boxes[:, 0] = [0.0, 0.0, 1.0, 1.0, 0.0]
    boxes[:, 0, 0] = traj[:, 0] + 2.540 + 0.5
    hit = trajectory_collisions(traj, boxes, np.ones((T, 1), dtype=bool))
    assert hit.all()
    behind = boxes.copy()
    behind[:, 0, 0] = traj[:, 0] - 1.544 - 0.5  # rear at -1.542: just clear
    assert not trajectory_collisions(traj, behind, np.ones((T, 1), dtype=bool)).any()


def test_headings_by_central_differences():
    traj = np.array([[1.0, 0.0], [1.0, 1.0], [1.0, 2.0]])
    # p0 - origin, p1 - origin... : k=0 uses p1 - origin, k=1 p2 - p0, last p2 - p1.
    np.testing.assert_allclose(trajectory_headings(traj), [math.atan2(1, 1), math.pi / 2, math.pi / 2])


def test_stationary_plan_points_straight_ahead():
    # Creeping sideways: first-to-last 0.45 m < 0.5 m, so heading is +x, not +y.
    traj = np.stack([np.zeros(T), np.linspace(0.05, 0.5, T)], axis=-1)
    np.testing.assert_array_equal(trajectory_headings(traj), np.zeros(T))
    # A box just ahead along +x is hit only by the straight-ahead footprint.
    boxes = np.zeros((T, 1, 5))
    boxes[:, 0] = [2.542 + 0.2, 0.0, 0.6, 0.6, 0.0]
    boxes[:, 0, 1] = traj[:, 1]
    assert trajectory_collisions(traj, boxes, np.ones((T, 1), dtype=bool)).all()
    # At exactly 0.5 m the plan is not stationary: the heading follows the motion.
    moving = np.stack([np.ones(T), np.linspace(0.0, 0.5, T)], axis=-1)
    assert trajectory_headings(moving)[-1] == pytest.approx(math.pi / 2)


def test_touching_boxes_intersect():
    a = np.array([0.0, 0.0, 2.0, 2.0, 0.0])
    assert boxes_intersect(a, np.array([2.0, 2.0, 2.0, 2.0, 0.0]))  # corner to corner
    assert boxes_intersect(a, np.array([2.0, 0.0, 2.0, 2.0, math.pi / 2]))  # edge to edge, rotated
    diamond = np.array([2.0, 0.0, math.sqrt(2), math.sqrt(2), math.pi / 4])  # corner on the edge x = 1
    assert boxes_intersect(a, diamond)
    assert not boxes_intersect(a, diamond + [1e-6, 0, 0, 0, 0])
    assert not boxes_intersect(a, np.array([2.0 + 1e-6, 2.0, 2.0, 2.0, 0.0]))
    # The ego footprint: stationary at the origin -> centre (0.5, 0), edge y = 0.925.
    still = np.zeros((T, 2))
    side = np.zeros((T, 1, 5))
    side[:, 0] = [0.5, 1.85, 1.0, 1.85, 0.0]  # lower edge at 1.85 - 0.925 = 0.925
    assert trajectory_collisions(still, side, np.ones((T, 1), dtype=bool)).all()
    side[:, 0, 1] += 1e-6
    assert not trajectory_collisions(still, side, np.ones((T, 1), dtype=bool)).any()


def test_invalid_agents_and_class_filter():
    pred = _straight(1)
    gt = _straight(1, y=-10.0)
    boxes, valid = _no_agents(1, a=2)
    boxes[0, 2, 0] = [6.5, 0.0, 1.0, 1.0, 0.0]  # on the plan at step 2
    boxes[0, 2, 1] = [6.5, 0.0, 1.0, 1.0, 0.0]
    valid[0, 2, 1] = True  # only the second (a pedestrian) is valid
    category = np.zeros((1, T, 2), dtype=np.int64)
    category[..., 1] = 1  # vocab: pedestrian
    r = _run(pred, gt, boxes=boxes, valid=valid, agent_category=category)
    assert r["per_step"]["col"][2] == pytest.approx(100.0)
    assert r["provenance"]["classes"] == "all"
    v = _run(pred, gt, boxes=boxes, valid=valid, agent_category=category, classes=("vehicle",))
    assert v["col_avg"] == 0.0
    assert v["provenance"]["classes"] == ["vehicle"]


# -------------------------------------------------------------------------- TPC


def test_tpc_momad_carries_over_scenes_and_skips_unevaluated():
    pred = np.zeros((4, T, 2))
    pred[0] = [1.0, 0.0]
    pred[1] = [1.0, 1.0]
    pred[2] = [50.0, 50.0]  # skipped (partial GT): never a "previous" plan
    pred[3] = [4.0, 5.0]  # new scene, compared with sample 1 anyway
    gt_valid = np.ones((4, T), dtype=bool)
    gt_valid[2, -1] = False
    r = _run(pred, pred.copy(), gt_valid, scene=np.array([0, 0, 0, 1]))
    # vs zeros: 1; vs sample 0: 1; vs sample 1: |(3, 4)| = 5 -> (1 + 1 + 5) / 3.
    for key in ("tpc_1s", "tpc_2s", "tpc_3s", "tpc_avg"):
        assert r[key] == pytest.approx(7.0 / 3.0)
    assert r["provenance"]["tpc_mode"] == "momad"
    assert r["provenance"]["tpc_samples"] == 3


def test_tpc_scene_resets_and_compensates_ego_motion():
    # Scene 0: the ego heads north (+y global) from (10, 5), then from (10, 7)
    # 0.5 s later; both plans drive straight ahead at 2 m/step, so the first
    # plan moved into the second frame and shifted one step matches exactly.
    pred = _straight(3)
    pose = np.array([[10.0, 5.0, math.pi / 2], [10.0, 7.0, math.pi / 2], [-3.0, 2.0, 1.0]])
    scene = np.array([0, 0, 1])  # sample 2 starts a new scene: no TPC for it
    r = _run(pred, pred.copy(), scene=scene, tpc_mode="scene", ego_pose=pose)
    assert r["provenance"]["tpc_samples"] == 1
    assert r["tpc_avg"] == pytest.approx(0.0, abs=1e-12)
    # Offsetting the second plan 1 m to its left costs 1 m at each of the T-1
    # overlapping steps; momad mode instead compares raw plans across scenes.
    pred[1, :, 1] += 1.0
    r = _run(pred, pred.copy(), scene=scene, tpc_mode="scene", ego_pose=pose)
    assert (r["tpc_1s"], r["tpc_3s"]) == pytest.approx((1.0, 1.0))
    assert len(r["per_step"]["tpc"]) == T - 1
    u = _run(pred, pred.copy(), scene=scene, tpc_mode="scene", ego_pose=pose, protocol="uniad")
    assert u["tpc_2s"] == pytest.approx(1.0) and math.isnan(u["tpc_3s"])  # step 5 has no overlap
    m = _run(pred, pred.copy(), scene=scene, ego_pose=pose)
    steps = 2.0 * np.arange(1, T + 1)
    expected = (steps + 1.0 + 1.0) / 3.0  # vs zeros, vs sample 0 (1 m), vs sample 1 (1 m)
    assert m["per_step"]["tpc"] == pytest.approx(expected.tolist())


# -------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "change, field",
    [
        (dict(pred=np.zeros((3, T, 3))), "pred"),
        (dict(gt=np.zeros((3, T + 1, 2))), "gt"),
        (dict(gt_valid=np.ones((3, T - 1), dtype=bool)), "gt_valid"),
        (dict(agent_boxes=np.zeros((3, T, 2, 4))), "agent_boxes"),
        (dict(agent_valid=np.ones((3, T, 3), dtype=bool)), "agent_valid"),
        (dict(scene_index=np.array([0, 1, 0])), "scene_index"),
        (dict(scene_index=np.array([0.0, 0.0, 1.0])), "scene_index"),
        (dict(tpc_mode="scene"), "ego_pose"),
        (dict(tpc_mode="scene", ego_pose=np.zeros((3, 2))), "ego_pose"),
        (dict(protocol="vad"), "protocol"),
        (dict(tpc_mode="next"), "tpc_mode"),
        (dict(classes=("truck",)), "classes"),
        (dict(classes=("vehicle",)), "agent_category"),
        (dict(gt_valid=np.zeros((3, T), dtype=bool)), "gt_valid"),
        (dict(pred=np.full((3, T, 2), np.nan)), "pred"),
    ],
)
def test_bad_input_raises_value_error_naming_it(change, field):
    boxes, valid = _no_agents(3, a=2)
    valid[0, 0, 0] = True
    args = dict(
        pred=_straight(3),
        gt=_straight(3),
        gt_valid=np.ones((3, T), dtype=bool),
        agent_boxes=boxes,
        agent_valid=valid,
        scene_index=np.array([0, 0, 1]),
    )
    kwargs = {k: change.pop(k) for k in list(change) if k not in args}
    args.update(change)
    with pytest.raises(ValueError, match=field) as info:
        evaluate_planning(*args.values(), **kwargs)
    assert isinstance(info.value, MetricsInputError)


def test_degenerate_valid_agent_box_is_rejected():
    boxes, valid = _no_agents(1)
    boxes[0, 0, 0, 3] = 0.0
    valid[0, 0, 0] = True
    with pytest.raises(ValueError, match="agent_boxes"):
        _run(_straight(1), _straight(1), boxes=boxes, valid=valid)


def test_config_section_feeds_evaluate_planning():
    section = get_section()
    assert section.planning.ego_length == 4.084 and section.planning.ego_width == 1.85
    r = _run(*_l2_case(), **section.planning)
    assert r["l2_3s"] == pytest.approx(2.5)
    assert r["provenance"]["ego_box"]["forward_offset_m"] == 0.5
