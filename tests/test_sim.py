"""Closed-loop simulation (nsjax.sim, docs/closed_loop.md): real mini scenes and hand-built ones."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from nsjax import cli, vocab
from nsjax.data import convert, store
from nsjax.data.scene import MapChunks, SceneLog, Shapes, scene_records
from nsjax.metrics.geometry import EGO_FORWARD_OFFSET, EGO_LENGTH
from nsjax.sim import animate, dynamics, loop, metrics, policies, reactive, results, world
from nsjax.sim import perception as sim_perception_lib, sample as sample_lib


@pytest.fixture(scope="module")
def mini(shared_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "store"
    convert.convert_source("scenarionet", out, input_path=shared_data / "nuscenes-mini-scenarionet", progress=False)
    polygons = world.scenarionet_lane_polygons(shared_data / "nuscenes-mini-scenarionet")
    return out, world.load_scenes(store.open_store(out), lane_polygons=polygons)


@pytest.fixture(scope="module")
def mini_scores(mini):
    _, scenes = mini
    out = {}
    for name in ("log-replay", "stand-still"):
        rollouts = loop.simulate(scenes, policies.make_policy(name))
        out[name] = (rollouts, [metrics.score_scene(s, r) for s, r in zip(scenes, rollouts)])
    return out


def straight_scene(
    *, speed=10.0, keyframes=16, parked_at=None, with_map=True, yaw=0.0, follower_at=None
) -> world.LoggedScene:
    """A logged ego driving along +x at `speed` on a straight lane (centre line y = 0), optionally a
    parked car centred at (parked_at, 0) or a car following the ego at its speed from (follower_at, 0),
    through the real conversion path (scene_records)."""
    t = 0.5 * np.arange(keyframes)
    xy = np.stack([speed * t, np.zeros_like(t)], axis=-1)
    boxes = {}
    if parked_at is not None or follower_at is not None:
        moving = follower_at is not None
        x = follower_at + speed * t if moving else np.full(keyframes, parked_at)
        boxes = dict(
            box_frame=np.arange(keyframes),
            box_xy=np.stack([x, np.zeros(keyframes)], axis=-1),
            box_size=np.tile([4.5, 1.9], (keyframes, 1)),
            box_yaw=np.zeros(keyframes),
            box_velocity=np.tile([speed if moving else 0.0, 0.0], (keyframes, 1)),
            box_category=np.zeros(keyframes, np.int32),
            box_lidar_points=np.full(keyframes, 100, np.int32),
        )
    lane = MapChunks.from_polylines(
        [("lane_centerline", np.array([[-50.0, 0.0], [speed * t[-1] + 100.0, 0.0]]))],
        points_per_polyline=20,
        chunk_length=20.0,
    )
    log = SceneLog(
        scene_token="synthetic",
        scene_name="synthetic",
        source="test",
        sample_tokens=[f"s-{k}" for k in range(keyframes)],
        timestamps=t,
        ego_xy=xy,
        ego_yaw=np.full(keyframes, yaw),
        ego_status=np.tile([speed, 0.0, 0.0], (keyframes, 1)),
        map=lane if with_map else None,
        **boxes,
    )
    return world.logged_scene(scene_records(log, 0, Shapes()), where="test")


def test_log_replay_on_every_mini_scene(mini_scores):
    _, per = mini_scores["log-replay"]
    assert len(per) == 10
    for s in per:
        assert s["no_at_fault_collision"] == 1.0, s["scene_token"]
        assert s["ego_progress"] >= 0.99, s["scene_token"]
        assert s["time_to_collision"] == 1.0, s["scene_token"]
        # lane polygons + connector surfaces + centre lines buffered by 2 m: every box corner stays on it
        assert s["drivable_area_compliance"] == 1.0 and s["drivable_area_step_fraction"] >= 0.95, s["scene_token"]
    # a human log is comfortable by nuPlan's bounds; scene-1077's accelerates at 2.54 m/s^2 (bound 2.40)
    uncomfortable = [s for s in per if s["comfort"] < 1.0]
    assert len(uncomfortable) <= 1, [(s["scene_token"], s["comfort_extremes"]) for s in uncomfortable]
    for s in uncomfortable:
        ext = s["comfort_extremes"]
        assert metrics.failed_comfort_bounds(ext) == ["max_lon_accel"]
        assert ext["max_lon_accel"] < 2.6 and all(
            ext[k] <= metrics.COMFORT_BOUNDS[k]
            for k in metrics.COMFORT_BOUNDS
            if k not in ("min_lon_accel", "max_lon_accel")
        )


def test_scenarionet_track_end_is_not_simulated(mini):
    """The last keyframe of every mini log still moving at its end has speed 0 and a shortened step (ScenarioNet's
    track end): it is cut; logs that end stopped keep theirs."""
    path, scenes = mini
    raw = store.open_store(path)
    tokens = np.asarray(raw.scene_tokens)
    for scene in scenes:
        records = raw.records(np.flatnonzero(tokens == scene.scene_token))
        moving = float(np.linalg.norm(scene.ego_pose[-1, :2] - scene.ego_pose[-2, :2])) / world.DT > 1.0  # at its end
        assert len(records) - len(scene) == (1 if moving else 0), scene.scene_token
        # no future point of a kept keyframe lies on the cut one
        last = scene.records[-2]
        assert not np.asarray(last["future.valid"], bool)[1:].any()


def test_track_end_artifact_rule_on_hand_built_records():
    def rec(x, speed):
        return {
            "ego_pose": np.array([x, 0.0, 0.0]),
            "ego_state.valid": True,
            "ego_state.speed": speed,
            "future.valid": np.ones(6, bool),
        }

    moving = [rec(4.0 * k, 8.0) for k in range(5)] + [rec(18.0, 0.0)]  # 2 m in 0.5 s, logged speed 0
    assert world.track_end_artifacts(moving) == 1
    kept = world.without_trailing(moving, 1)
    assert (
        len(kept) == 5
        and kept[-1]["future.valid"].sum() == 0
        and kept[-2]["future.valid"].tolist() == [True] + [False] * 5
    )
    parked = [rec(0.0, 0.0) for _ in range(6)]  # a stopped log ends stopped: nothing to cut
    assert world.track_end_artifacts(parked) == 0
    stops = [rec(4.0 * k, 8.0) for k in range(5)] + [rec(16.0, 0.0)]  # a real stop: no displacement
    assert world.track_end_artifacts(stops) == 0


def test_connector_takes_the_width_of_its_lanes():
    """A 6 m wide outlined lane leads into a connector (centre line only): the connector is 6 m wide too."""
    lane = {
        "type": "LANE_SURFACE_STREET",
        "polyline": np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]),
        "polygon": np.array([[0.0, -3.0], [20.0, -3.0], [20.0, 3.0], [0.0, 3.0]]),
    }
    connector = {"type": "LANE_SURFACE_STREET", "polyline": np.array([[20.0, 0.0], [30.0, 0.0], [40.0, 0.0]])}
    far = {"type": "LANE_SURFACE_STREET", "polyline": np.array([[50.0, 0.0], [60.0, 0.0]])}
    out = world.connector_surfaces({"map_features": {"a": lane, "b": connector, "c": far}})
    assert len(out) == 1
    poly = world.shapely.Polygon(out[0])
    assert abs(poly.area - 20.0 * 6.0) < 1e-6 and poly.bounds == pytest.approx((20.0, -3.0, 40.0, 3.0))


def test_lane_polygons_only_add_drivable_area(mini):
    path, with_polygons = mini
    without = world.load_scenes(store.open_store(path), scenes=3)
    for a, b in zip(with_polygons, without):
        assert b.drivable.difference(a.drivable).area < 1e-6 and a.drivable.area > b.drivable.area


def test_log_replay_tracks_the_log(mini, mini_scores):
    _, scenes = mini
    rollouts, _ = mini_scores["log-replay"]
    for scene, r in zip(scenes, rollouts):
        err = np.linalg.norm(r.ego[:: dynamics.SUBSTEPS, :2] - scene.ego_pose[r.start : r.stop + 1, :2], axis=-1)
        assert err.mean() < 0.15 and err.max() < 0.5, (
            scene.scene_token,
            err.mean(),
            err.max(),
        )  # measured <= 0.12 / 0.26 m


def test_stand_still_makes_no_progress(mini_scores):
    rollouts, per = mini_scores["stand-still"]
    moving = [(r, s) for r, s in zip(rollouts, per) if s["logged_progress_m"] >= metrics.MIN_PROGRESS]
    assert len(moving) >= 6
    for r, s in moving:
        v0 = r.ego[0, 2]
        assert r.ego[-1, 2] < 0.05
        # braking at <= 6 m/s^2 after a jerk-limited ramp: the stopping distance bounds the progress
        ramp = 6.0 / dynamics.MAX_JERK  # s to reach full braking
        assert s["progress_m"] <= v0 * ramp + v0**2 / (2 * 3.0) + 0.5, (s["scene_token"], v0, s["progress_m"])
        assert s["ego_progress"] <= 0.3
        assert s["no_at_fault_collision"] == 1.0  # a stopped ego is never at fault


def test_driving_into_a_parked_car_collides():
    scene = straight_scene(speed=10.0, parked_at=60.0)
    r = loop.simulate([scene], policies.make_policy("constant-velocity"))[0]
    s = metrics.score_scene(scene, r)
    assert s["no_at_fault_collision"] == 0.0 and s["time_to_collision"] == 0.0 and s["score"] == 0.0
    # contact when the front of the ego box (offset + half length ahead of x) reaches the car's rear at 60 - 2.25 m
    x0 = r.ego[0, 0]
    expect = (60.0 - 2.25 - EGO_FORWARD_OFFSET - EGO_LENGTH / 2 - x0) / 10.0
    assert abs(s["first_at_fault_collision_s"] - expect) <= 0.1 + 1e-9
    # stopping behind it is fine: stand-still from the same start never touches it
    still = metrics.score_scene(scene, loop.simulate([scene], policies.make_policy("stand-still"))[0])
    assert still["no_at_fault_collision"] == 1.0 and still["time_to_collision"] == 1.0


def test_hit_from_behind_is_not_at_fault():
    ego = np.array([[0.0, 0.0, 5.0, 0.0]])
    behind = np.array(
        [[[-3.5, 0.0, 4.5, 1.9, 0.0]]]
    )  # its front (-1.25 m) overlaps the ego box rear edge (0.5 - 2.042 m)
    ahead = np.array([[[4.5, 0.0, 4.5, 1.9, 0.0]]])
    cat = np.zeros((1, 1), np.int32)
    for boxes, expect in ((behind, 1.0), (ahead, 0.0)):
        m, contact = metrics.collisions(ego, boxes, np.zeros((1, 1, 2)), np.ones((1, 1), bool), cat)
        assert contact.all() and m.min() == expect
    cone = np.full((1, 1), vocab.CATEGORIES.index("traffic_cone"), np.int32)
    m, _ = metrics.collisions(ego, ahead, np.zeros((1, 1, 2)), np.ones((1, 1), bool), cone)
    assert m.min() == metrics.STATIC_COLLISION_SCORE
    m, _ = metrics.collisions(ego * [1, 1, 0, 1], ahead, np.zeros((1, 1, 2)), np.ones((1, 1), bool), cat)
    assert m.min() == 1.0  # stationary ego


def test_leaving_the_road_is_flagged():
    on = straight_scene(speed=8.0)
    s_on = metrics.score_scene(on, loop.simulate([on], policies.make_policy("log-replay"))[0])
    assert s_on["drivable_area_compliance"] == 1.0
    # the same lane, the ego heading 0.25 rad off it: straight on at 8 m/s it is 2 m off after ~1 s
    off = straight_scene(speed=8.0, yaw=0.25)
    r = loop.simulate([off], policies.make_policy("constant-velocity"))[0]
    s_off = metrics.score_scene(off, r)
    assert s_off["drivable_area_compliance"] == 0.0 and s_off["score"] == 0.0
    assert r.ego[-1, 1] > 10.0  # it really drove off sideways
    # the first step with a corner off the area (what the report marks), and none for the run that stays on
    assert s_on["first_drivable_area_exit_s"] is None
    k = round(s_off["first_drivable_area_exit_s"] / dynamics.SIM_DT)
    inside = lambda m: metrics.drivable_compliance(r.ego[m : m + 1], off.drivable)[0]  # noqa: E731
    assert 0 < k < len(r.ego) and inside(k - 1) == 1.0 and inside(k) == 0.0


def test_same_run_same_result(mini):
    _, scenes = mini
    a = loop.simulate(scenes[:3], policies.make_policy("log-replay"))
    b = loop.simulate(scenes[:3], policies.make_policy("log-replay"))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.ego, y.ego)
        np.testing.assert_array_equal(x.controls, y.controls)


def test_store_without_map_reports_dac_unavailable():
    scene = straight_scene(with_map=False)
    assert scene.drivable is None
    s = metrics.score_scene(scene, loop.simulate([scene], policies.make_policy("log-replay"))[0])
    assert s["drivable_area_compliance"] is None
    agg = metrics.aggregate([s])
    assert agg["drivable_area_compliance"] is None and agg["score_excludes_drivable_area"] is True


def test_tracker_under_jit_reaches_a_straight_plan():
    plan = np.stack([10.0 * 0.5 * np.arange(1, 7), np.zeros(6)], axis=-1)[None]
    states, controls = dynamics.track_interval(np.array([10.0]), np.zeros((1, 2)), plan)
    states = np.asarray(states)
    np.testing.assert_allclose(states[0, :, 0], 10.0 * 0.1 * np.arange(1, 6), atol=1e-4)
    np.testing.assert_allclose(states[0, :, 1:], np.tile([0.0, 10.0, 0.0], (5, 1)), atol=1e-4)
    assert np.all(np.abs(np.asarray(controls)) <= [6.0, 0.6])


def test_tracker_matches_a_constant_acceleration_plan():
    """A plan accelerating at 2 m/s^2 from the ego's 5 m/s: the C1 reference is exact for it (quadratic), the
    first command needs no ramp, and the speed loop's feed-forward applies 2 m/s^2 (not more) throughout."""
    t = 0.5 * np.arange(1, 7)
    plan = np.stack([5.0 * t + t**2, np.zeros(6)], axis=-1)[None]
    states, controls = (np.asarray(x) for x in dynamics.track_interval(np.array([5.0]), np.full((1, 2), np.nan), plan))
    np.testing.assert_allclose(controls[0, :, 0], 2.0, atol=0.03)
    np.testing.assert_allclose(states[0, :, 2], 5.0 + 2.0 * 0.1 * np.arange(1, 6), atol=0.01)
    np.testing.assert_allclose(states[0, :, 0], 5.0 * 0.1 * np.arange(1, 6) + (0.1 * np.arange(1, 6)) ** 2, atol=0.005)


def test_cli_writes_metrics_and_refuses_bad_input(mini, tmp_path, capsys):
    path, _ = mini
    assert (
        cli.main(
            [
                "sim",
                "--store",
                str(path),
                "--policy",
                "constant-velocity",
                "--scenes",
                "2",
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 0
    )
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    for k in (
        "scenes",
        "score",
        "no_at_fault_collision",
        "drivable_area_compliance",
        "ego_progress",
        "time_to_collision",
        "comfort",
        "per_scene",
    ):
        assert k in m
    assert m["scenes"] == 2 and len(m["per_scene"]) == 2
    assert m["score"] == pytest.approx(np.mean([s["score"] for s in m["per_scene"]]))
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == [
        "index.html",
        "metrics.json",
        "stills",
    ]  # no temporary left
    capsys.readouterr()
    assert cli.main(["sim", "--store", str(path), "--policy", "nope", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown policy 'nope'" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.main(["sim", "--store", str(empty), "--policy", "log-replay", "--out", str(tmp_path / "x")]) == 2
    assert "manifest.json missing" in capsys.readouterr().err
    assert cli.main(["sim", "--store", str(path), "--policy", "planner", "--out", str(tmp_path / "x")]) == 2
    assert "needs --config" in capsys.readouterr().err
    assert (
        cli.main(["sim", "--store", str(path), "--policy", "log-replay", "--scenes", "0", "--out", str(tmp_path / "x")])
        == 2
    )
    assert "--scenes 0" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # refused before anything was written


def test_lane_polygons_of_some_scenes_are_reported_per_scene(mini, shared_data, tmp_path, capsys):
    path, scenes = mini
    one = sorted((shared_data / "nuscenes-mini-scenarionet").glob("*.pkl"))[0]  # a single scene's pickle
    rc = cli.main(
        [
            "sim",
            "--store",
            str(path),
            "--policy",
            "stand-still",
            "--scenes",
            "3",
            "--lane-polygons",
            str(one),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 0 and "outlines 1 of 3 scenes" in err
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["drivable_area"].startswith("lane polygons + centre lines buffered by 2 m on 1 of 3 scenes")
    assert sorted(e["drivable_area"] for e in m["per_scene"]) == [
        "centre lines",
        "centre lines",
        "lane polygons + centre lines",
    ]


def test_planner_in_the_loop(mini, tmp_path_factory):
    """The tiny trained run (tests/test_eval.py) drives two mini scenes, deciding every simulated frame."""
    from tests.test_eval import tiny_config, trained_run

    path, scenes = mini
    workdir = trained_run(tmp_path_factory)
    config = tiny_config(workdir)
    shapes = store.open_store(path).manifest["shapes"]
    policy = policies.make_policy("planner", config=config, workdir=workdir, store_shapes=shapes)
    rollouts = loop.simulate(scenes[:2], policy)
    for scene, r in zip(scenes[:2], rollouts):
        assert len(r.decisions) == r.stop - r.start and all(isinstance(d, str) and "/" in d for d in r.decisions)
        assert np.isfinite(r.ego).all() and np.isfinite(r.plans).all()
        s = metrics.score_scene(scene, r)
        assert 0.0 <= s["score"] <= 1.0
    with pytest.raises(policies.PolicyError, match="num_future"):
        policies.make_policy("planner", config=config, workdir=workdir, store_shapes={**shapes, "num_future": 12})


def test_gif_has_one_frame_per_replanning_step(tmp_path):
    from PIL import Image

    scene = straight_scene(keyframes=8, parked_at=50.0)
    r = loop.simulate([scene], policies.make_policy("constant-velocity"))[0]
    path = animate.save_gif(scene, r, tmp_path / "s.gif", dpi=30)
    with Image.open(path) as im:
        assert im.n_frames == len(r.plans) + 1


def test_reactive_follower_brakes_for_a_stopping_ego():
    """A car 15 m behind the ego at its speed: replayed from the log it runs into the stopped ego from behind
    (not the ego's fault); reactive, it keeps its logged path and stops behind it."""
    scene = straight_scene(speed=8.0, keyframes=20, follower_at=-15.0)
    ids = reactive.associate(scene)
    assert (ids[scene.agent_valid] == ids[scene.agent_valid][0]).all()  # one track across all keyframes
    contacts = {}
    for is_reactive in (False, True):
        r = loop.simulate([scene], policies.make_policy("stand-still"), reactive=is_reactive)[0]
        s = metrics.score_scene(scene, r)
        assert s["no_at_fault_collision"] == 1.0
        boxes, velocity, valid, category = metrics.agents_at_sim_steps(scene, r.start, len(r.ego))
        if is_reactive:
            boxes, velocity = r.agent_boxes, r.agent_velocity
            gap = r.ego[-1, 0] + EGO_FORWARD_OFFSET - EGO_LENGTH / 2 - (boxes[-1][valid[-1]][0, 0] + 4.5 / 2)
            assert 0.0 < gap < 10.0  # stopped close behind, as IDM does (standstill gap 2.5 m)
        contacts[is_reactive] = bool(metrics.collisions(r.ego, boxes, velocity, valid, category)[1].any())
    assert contacts == {False: True, True: False}
    # with the ego ahead farther than IDM's desired gap (log replay, 25 m ahead) the reactive car replays its log
    scene = straight_scene(speed=8.0, keyframes=20, follower_at=-25.0)
    r = loop.simulate([scene], policies.make_policy("log-replay"), reactive=True)[0]
    logged, _, valid, _ = metrics.agents_at_sim_steps(scene, r.start, len(r.ego))
    np.testing.assert_allclose(r.agent_boxes[valid][:, :2], logged[valid][:, :2], atol=0.3)


# --- perception errors in the closed loop (nsjax.sim.perception) ----------------------------------------------


class Recording:
    """Wraps a policy and keeps every sample it was given (one list of records per replanning step)."""

    def __init__(self, policy):
        self.policy, self.seen = policy, []

    def plan(self, records):
        self.seen.append([dict(r) for r in records])
        return self.policy.plan(records)


class Cautious:
    """Constant velocity, but plans a stop while it sees a vehicle or pedestrian in its lane ahead (|y| < 2 m,
    within 3 s at its speed + 10 m): a policy whose closed loop depends on the agents it sees."""

    def plan(self, records):
        t = 0.5 * np.arange(1, records[0]["future.xy"].shape[0] + 1)
        plans = []
        for r in records:
            v = float(r["ego_state.speed"])
            xy, ok = np.asarray(r["agents.boxes.center"]), np.array(r["agents.valid"], bool)
            ok &= np.isin(
                np.asarray(r["agents.category"]),
                [vocab.code("category", "vehicle"), vocab.code("category", "pedestrian")],
            )
            ahead = ok & (xy[:, 0] > 0) & (xy[:, 0] < 3 * v + 10) & (np.abs(xy[:, 1]) < 2.0)
            plans.append(np.zeros((len(t), 2)) if ahead.any() else np.stack([v * t, np.zeros_like(t)], axis=-1))
        return np.stack(plans), [None] * len(records)


def sim_perception(preset, overrides=(), seed=0, threshold=0.3):
    return sim_perception_lib.SimPerception(
        sim_perception_lib.noise_model(preset, overrides),
        seed=seed,
        score_threshold=threshold,
        agent_range=60.0,
        preset=preset,
    )


def assert_same_rollouts(a, b):
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.ego, y.ego)
        np.testing.assert_array_equal(x.controls, y.controls)
        np.testing.assert_array_equal(x.plans, y.plans)
        assert x.decisions == y.decisions


def test_gt_perception_reproduces_the_closed_loop_exactly(mini, tmp_path_factory):
    """Preset none: the samples the planner sees equal the true ones in every field, so the trained planner
    (deciding every frame with the engine) drives exactly as without perception, and every metric is equal."""
    from tests.test_eval import tiny_config, trained_run

    path, scenes = mini
    workdir = trained_run(tmp_path_factory)
    planner = policies.make_policy(
        "planner", config=tiny_config(workdir), workdir=workdir, store_shapes=store.open_store(path).manifest["shapes"]
    )
    true, seen = Recording(planner), Recording(planner)
    a = loop.simulate(scenes[:2], true)
    b = loop.simulate(scenes[:2], seen, perception=sim_perception("none"))
    assert_same_rollouts(a, b)
    assert [metrics.score_scene(s, r) for s, r in zip(scenes, a)] == [
        metrics.score_scene(s, r) for s, r in zip(scenes, b)
    ]
    for step_true, step_seen in zip(true.seen, seen.seen, strict=True):
        for r, p in zip(step_true, step_seen):
            for k, v in r.items():
                np.testing.assert_array_equal(p[k], v, err_msg=k)
    # and with the reference policy whose plan reads the agents
    assert_same_rollouts(
        loop.simulate(scenes[:3], Cautious()), loop.simulate(scenes[:3], Cautious(), perception=sim_perception("none"))
    )


def test_same_perception_seed_same_closed_loop(mini):
    _, scenes = mini
    runs = []
    for seed in (0, 0, 1):
        rec = Recording(Cautious())
        runs.append((loop.simulate(scenes[:3], rec, perception=sim_perception("heavy", seed=seed)), rec))
    assert_same_rollouts(runs[0][0], runs[1][0])
    agents = [
        [np.concatenate([r["agents.boxes.center"][r["agents.valid"]] for r in step]) for step in rec.seen]
        for _, rec in runs
    ]
    for x, y in zip(agents[0], agents[1], strict=True):
        np.testing.assert_array_equal(x, y)
    assert any(x.shape != z.shape or not np.array_equal(x, z) for x, z in zip(agents[0], agents[2]))
    # a scene's draws depend on the seed, the scene and the step, not on the scenes simulated beside it
    alone = Recording(Cautious())
    loop.simulate(scenes[1:2], alone, perception=sim_perception("heavy", seed=0))
    for step, (both, single) in enumerate(zip(runs[0][1].seen, alone.seen)):
        np.testing.assert_array_equal(both[1]["agents.valid"], single[0]["agents.valid"], err_msg=f"step {step}")
        np.testing.assert_allclose(
            both[1]["agents.boxes.center"], single[0]["agents.boxes.center"], atol=1e-4, err_msg=f"step {step}"
        )


def test_heavy_perception_changes_what_the_policy_sees_not_what_is_scored(mini):
    """Log replay ignores the agents: under heavy perception it drives the same path, so every metric (scored on
    the true agents) is unchanged, while the agents it was handed differ at every step; everything but the
    agents (the GT boxes of the collision metric included) is the true sample's, and the world is untouched."""
    _, scenes = mini
    before = [s.agent_boxes.copy() for s in scenes[:3]]
    true, seen = Recording(policies.make_policy("log-replay")), Recording(policies.make_policy("log-replay"))
    perception = sim_perception("heavy")
    a = loop.simulate(scenes[:3], true)
    b = loop.simulate(scenes[:3], seen, perception=perception)
    assert_same_rollouts(a, b)
    assert [metrics.score_scene(s, r) for s, r in zip(scenes, a)] == [
        metrics.score_scene(s, r) for s, r in zip(scenes, b)
    ]
    for s, boxes in zip(scenes, before):
        np.testing.assert_array_equal(s.agent_boxes, boxes)
    changed, perceived = 0, 0
    for n, (step_true, step_seen) in enumerate(zip(true.seen, seen.seen)):
        for r, p, rollout in zip(step_true, step_seen, a):
            for k, v in r.items():
                if not k.startswith("agents."):
                    np.testing.assert_array_equal(p[k], v, err_msg=k)
            if n >= rollout.stop - rollout.start:  # the scene has ended: its plan is discarded, its sample the true one
                continue
            perceived += 1
            changed += int(
                r["agents.valid"].sum() != p["agents.valid"].sum()
                or not np.array_equal(
                    r["agents.boxes.center"][r["agents.valid"]], p["agents.boxes.center"][p["agents.valid"]]
                )
            )
    assert changed == perceived > 90
    c = perception.counts
    assert c.missed > 0.3 * c.true_agents and c.false_positives > 0 and c.seen < c.true_agents


def test_a_missed_car_is_hit_and_scored_on_the_true_agents():
    """A parked car 60 m ahead: seen, the cautious policy stops short of it; with every vehicle missed it drives
    on, and the collision is scored against the car it never saw."""
    scene = straight_scene(speed=10.0, keyframes=16, parked_at=60.0)
    seen = loop.simulate([scene], Cautious(), perception=sim_perception("none"))[0]
    blind = loop.simulate([scene], Cautious(), perception=sim_perception("none", ["miss_vehicle=1"]))[0]
    assert metrics.score_scene(scene, seen)["no_at_fault_collision"] == 1.0
    s = metrics.score_scene(scene, blind)
    assert s["no_at_fault_collision"] == 0.0 and s["at_fault_collisions"] == 1


def test_perception_noise_grows_with_range_from_the_simulated_ego(mini):
    """Position noise only (0.02 m per m of range): seen - true offsets over the simulated samples, divided by
    the range from the simulated ego, have std 0.02 per axis."""
    _, scenes = mini
    true, seen = Recording(policies.make_policy("log-replay")), Recording(policies.make_policy("log-replay"))
    rollouts = loop.simulate(
        scenes[:3], true
    )  # log replay: the same path with and without perception, so the samples pair up
    loop.simulate(scenes[:3], seen, perception=sim_perception("none", ["pos_std_per_m=0.02"]))
    ratios = []
    for n, (step_true, step_seen) in enumerate(zip(true.seen, seen.seen)):
        for r, p, rollout in zip(step_true, step_seen, rollouts):
            if n >= rollout.stop - rollout.start:
                continue
            ok = r["agents.valid"]
            np.testing.assert_array_equal(ok, p["agents.valid"])  # no miss, no false positive: the same slots
            xy = r["agents.boxes.center"][ok].astype(np.float64)
            ratios.append((p["agents.boxes.center"][ok] - xy) / np.linalg.norm(xy, axis=-1, keepdims=True))
    ratios = np.concatenate(ratios)
    assert len(ratios) > 1000
    np.testing.assert_allclose(ratios.std(axis=0), 0.02, rtol=0.05)


def test_cli_perception_options(mini, tmp_path, capsys):
    path, _ = mini
    out = tmp_path / "heavy"
    assert (
        cli.main(
            [
                "sim",
                "--store",
                str(path),
                "--policy",
                "constant-velocity",
                "--scenes",
                "1",
                "--perception-preset",
                "heavy",
                "--perception-seed",
                "3",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    m = json.loads((out / "metrics.json").read_text())
    assert (
        m["perception"]["preset"] == "heavy"
        and m["perception"]["seed"] == 3
        and m["perception"]["score_threshold"] == 0.3
    )
    assert m["perception"]["missed"] > 0 and m["perception"]["true_agents"] > m["perception"]["missed"]
    assert "perceived through preset heavy" in capsys.readouterr().out
    bad = [
        (
            ["--perception-preset", "severe"],
            "unknown --perception-preset 'severe'; expected one of none, light, medium, heavy",
        ),
        (
            ["--perception-preset", "light", "--perception-set", "noise=1"],
            "--perception-set 'noise=1': expected KEY=VALUE",
        ),
        (["--perception-set", "pos_std=1"], "--perception-set needs --perception-preset"),
        (
            ["--perception-preset", "light", "--perception-score-threshold", "2"],
            "--perception-score-threshold 2.0: expected",
        ),
    ]
    for extra, message in bad:
        assert (
            cli.main(["sim", "--store", str(path), "--policy", "log-replay", *extra, "--out", str(tmp_path / "x")]) == 2
        )
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and message in err, err
    assert not (tmp_path / "x").exists()


def test_every_rule_based_policy_is_a_loop_policy_and_only_pdm_reads_the_maps():
    from nsjax.sim import loop as loop_lib, policies as policies_lib

    for name in ("log-replay", "constant-velocity", "stand-still", "pdm-closed"):
        policy = policies_lib.make_policy(name)
        assert isinstance(policy, loop_lib.Policy) and policy.name == name
        assert isinstance(policy, loop_lib.MapReadingPolicy) == (name == "pdm-closed")
    assert not isinstance(object(), loop_lib.Policy)


def test_scene_state_starts_on_the_log_and_advances_by_one_interval():
    scene = straight_scene(speed=10.0, keyframes=8)
    state = loop.initial_state(scene, num_history=4, reactive=False)
    assert (state.start, state.steps, state.frame(0), state.frame(99)) == (4, 3, 4, 7)  # 2 s of history: keyframe 4
    np.testing.assert_allclose(state.pose, [20.0, 0.0, 0.0], atol=1e-6)  # 10 m/s x 2 s
    assert [p.valid for p in state.history] == [True] * 4 and np.isnan(state.last_control).all()
    tracked = np.array([[1.0 * k, 0.0, 10.0, 0.0] for k in range(1, dynamics.SUBSTEPS + 1)])
    controls = np.tile([0.5, 0.0], (dynamics.SUBSTEPS, 1))
    loop.advance(state, 0, np.zeros((6, 2)), tracked, controls, "keep_lane/current")
    np.testing.assert_allclose(state.pose, [20.0 + dynamics.SUBSTEPS, 0.0, 0.0], atol=1e-6)
    assert (state.speed, state.acceleration, state.yaw_rate) == (10.0, 0.5, 0.0)
    assert len(state.ego) == 1 + dynamics.SUBSTEPS and len(state.history) == 5
    assert state.decisions == ["keep_lane/current"]
    assert not state.finished(2) and state.finished(3)


def test_sim_report_from_a_hand_built_run_without_files():
    """Three replanning steps (keyframes 4 to 7) of 0.5 s each: 1.5 scene-seconds, 2.5 x real time in 0.6 s."""
    scene = straight_scene(speed=10.0, keyframes=8)
    rollouts = loop.simulate([scene], policies.make_policy("constant-velocity"))
    report = results.sim_report(
        [scene],
        rollouts,
        policy="constant-velocity",
        store="s",
        reactive=False,
        polygons_given=False,
        perception=None,
        wall_seconds=0.6,
    )
    assert report.simulated_scene_seconds == 1.5 and report.realtime_factor == 2.5
    m = report.to_json()
    assert list(m)[:6] == ["policy", "store", "reactive", "drivable_area", "perception", "scenes"]
    assert list(m)[-2:] == ["per_scene", "speed"]
    assert m["speed"] == {"wall_seconds": 0.6, "simulated_scene_seconds": 1.5, "simulated_seconds_per_wall_second": 2.5}
    assert m["drivable_area"] == "centre lines buffered by 2 m" and m["scenes"] == 1
    (entry,) = m["per_scene"]
    assert (entry["start_frame"], entry["stop_frame"]) == (4, 7)
    assert (entry["drivable_area"], entry["decisions"]) == ("centre lines", None)
    assert m["score"] == entry["score"] == 1.0  # driving on along the log's lane at its speed
    assert dataclasses.replace(report, wall_seconds=0.0).realtime_factor is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        report.policy = "other"  # type: ignore[misc]
    assert results.drivable_area_note(1, 3, polygons_given=True) == (
        "lane polygons + centre lines buffered by 2 m on 1 of 3 scenes, centre lines buffered by 2 m on the others"
    )


def test_sim_report_of_hand_written_scores():
    """Two scenes: 10 s and 7.5 s simulated in 7 s of wall time; one at-fault collision in 0.5 km driven."""
    first = {"simulated_seconds": 10.0, "driven_m": 400.0, "at_fault_collisions": 1, **dict.fromkeys(metrics.KEYS, 1.0)}
    second = {
        "simulated_seconds": 7.5,
        "driven_m": 100.0,
        "at_fault_collisions": 0,
        **dict.fromkeys(metrics.KEYS, 0.5),
        "drivable_area_compliance": None,
    }
    report = results.SimReport(
        policy="p",
        store="s",
        reactive=True,
        drivable_area=results.CENTRE_LINES,
        perception=None,
        scores=metrics.aggregate([first, second]),
        wall_seconds=7.0,
    )
    m = report.to_json()
    assert m["speed"] == {
        "wall_seconds": 7.0,
        "simulated_scene_seconds": 17.5,
        "simulated_seconds_per_wall_second": 2.5,
    }
    assert (m["score"], m["drivable_area_compliance"], m["score_excludes_drivable_area"]) == (0.75, 1.0, True)
    assert (m["driven_km"], m["at_fault_collisions"], m["at_fault_collisions_per_km"]) == (0.5, 1, 2.0)
    assert (m["policy"], m["reactive"], m["scenes"]) == ("p", True, 2)


def _corner_route():
    """Keyframe poses of a log that drives east 5 m per keyframe (10 m/s) to x = 40 m, then turns north."""
    east = [(5.0 * k, 0.0, 0.0) for k in range(9)]
    north = [(40.0, 5.0 * k, np.pi / 2) for k in range(1, 7)]
    return np.array(east + north)


def test_route_command_comes_from_the_route_where_the_ego_is():
    route, cmd = _corner_route(), lambda xy, v: vocab.COMMANDS[sample_lib.route_command(_corner_route(), xy, v)]
    # on the log, at its speed: the store's rule (the lateral offset 3 s on): 30 m on from x = 0 is (30, 0)
    assert cmd((0.0, 0.0), 10.0) == "straight"
    # 30 m on from x = 15 is 45 m along the route, 5 m round the corner: 5 m to the left
    assert cmd((15.0, 0.0), 10.0) == "left"
    # 3 m right of the log's path the place is the same: the ego's own offset is no turn (from the ego's frame
    # the point 30 m on from x = 5, (35, 0), lies 3 m to its left)
    assert cmd((15.0, -3.0), 10.0) == "left"
    assert cmd((5.0, -3.0), 10.0) == "straight"
    # behind the log's first pose the route starts where the log did
    assert cmd((-10.0, 0.0), 10.0) == "straight"
    # a faster ego hears of the turn as many seconds ahead as the log did: at x = 10, 3 s of 20 m/s reach
    # (40, 30), the log's own 3 s (30 m) end at the corner
    assert cmd((10.0, 0.0), 10.0) == "straight"
    assert cmd((10.0, 0.0), 20.0) == "left"
    # a log standing 3 keyframes at the start, then east to x = 25 and north: the place's time is its last
    # standing keyframe (where it moves off), whose 3 s end 5 m round the corner (from the first one's, at
    # (20, 0), a standing ego would hear `straight` until the log's own turn)
    standing = np.array([(0.0, 0.0, 0.0)] * 3 + [(5.0 * k, 0.0, 0.0) for k in range(1, 6)])
    standing = np.concatenate([standing, [(25.0, 5.0 * k, np.pi / 2) for k in range(1, 7)]])
    assert vocab.COMMANDS[sample_lib.route_command(standing, (0.0, 0.0), 0.0)] == "left"
    assert vocab.COMMANDS[sample_lib.route_command(route, (0.0, 0.0), 0.0)] == "straight"


def test_route_command_at_the_logged_poses_is_the_stores(mini):
    _, scenes = mini
    same = [
        sample_lib.route_command(s.ego_pose, s.ego_pose[k, :2], float(r["ego_state.speed"])) == int(r["command"])
        for s in scenes
        for k, r in enumerate(s.records)
    ]
    # 393 of the 397 keyframes: the others differ where the logged speed is not the next 3 s' mean
    assert len(same) == 397 and sum(same) >= 390
