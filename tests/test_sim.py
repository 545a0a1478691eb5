"""Closed-loop simulation (nsjax.sim, docs/closed_loop.md): real mini scenes and hand-built ones."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nsjax import cli, vocab
from nsjax.data import convert, store
from nsjax.data.scene import MapChunks, SceneLog, Shapes, scene_records
from nsjax.metrics.geometry import EGO_FORWARD_OFFSET, EGO_LENGTH
from nsjax.sim import animate, dynamics, loop, metrics, policies, reactive, world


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


def straight_scene(*, speed=10.0, keyframes=16, parked_at=None, with_map=True, yaw=0.0, follower_at=None) -> world.LoggedScene:
    """A logged ego driving along +x at `speed` on a straight lane (centre line y = 0), optionally a
    parked car centred at (parked_at, 0) or a car following the ego at its speed from (follower_at, 0),
    through the real conversion path (scene_records)."""
    t = 0.5 * np.arange(keyframes)
    xy = np.stack([speed * t, np.zeros_like(t)], axis=-1)
    boxes = {}
    if parked_at is not None or follower_at is not None:
        moving = follower_at is not None
        x = follower_at + speed * t if moving else np.full(keyframes, parked_at)
        boxes = dict(box_frame=np.arange(keyframes), box_xy=np.stack([x, np.zeros(keyframes)], axis=-1),
                     box_size=np.tile([4.5, 1.9], (keyframes, 1)), box_yaw=np.zeros(keyframes),
                     box_velocity=np.tile([speed if moving else 0.0, 0.0], (keyframes, 1)),
                     box_category=np.zeros(keyframes, np.int32), box_lidar_points=np.full(keyframes, 100, np.int32))
    lane = MapChunks.from_polylines([("lane_centerline", np.array([[-50.0, 0.0], [speed * t[-1] + 100.0, 0.0]]))],
                                    points_per_polyline=20, chunk_length=20.0)
    log = SceneLog(scene_token="synthetic", scene_name="synthetic", source="test", sample_tokens=[f"s-{k}" for k in range(keyframes)],
                   timestamps=t, ego_xy=xy, ego_yaw=np.full(keyframes, yaw), ego_status=np.tile([speed, 0.0, 0.0], (keyframes, 1)),
                   map=lane if with_map else None, **boxes)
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
        assert ext["max_lon_accel"] < 2.6 and all(
            ext[k] <= metrics.COMFORT_BOUNDS[k] for k in metrics.COMFORT_BOUNDS if k not in ("min_lon_accel", "max_lon_accel"))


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
        return {"ego_pose": np.array([x, 0.0, 0.0]), "ego_state.valid": True, "ego_state.speed": speed,
                "future.valid": np.ones(6, bool)}
    moving = [rec(4.0 * k, 8.0) for k in range(5)] + [rec(18.0, 0.0)]  # 2 m in 0.5 s, logged speed 0
    assert world.track_end_artifacts(moving) == 1
    kept = world.without_trailing(moving, 1)
    assert len(kept) == 5 and kept[-1]["future.valid"].sum() == 0 and kept[-2]["future.valid"].tolist() == [True] + [False] * 5
    parked = [rec(0.0, 0.0) for _ in range(6)]  # a stopped log ends stopped: nothing to cut
    assert world.track_end_artifacts(parked) == 0
    stops = [rec(4.0 * k, 8.0) for k in range(5)] + [rec(16.0, 0.0)]  # a real stop: no displacement
    assert world.track_end_artifacts(stops) == 0


def test_connector_takes_the_width_of_its_lanes():
    """A 6 m wide outlined lane leads into a connector (centre line only): the connector is 6 m wide too."""
    lane = {"type": "LANE_SURFACE_STREET", "polyline": np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]),
            "polygon": np.array([[0.0, -3.0], [20.0, -3.0], [20.0, 3.0], [0.0, 3.0]])}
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
        err = np.linalg.norm(r.ego[::dynamics.SUBSTEPS, :2] - scene.ego_pose[r.start : r.stop + 1, :2], axis=-1)
        assert err.mean() < 0.15 and err.max() < 0.5, (scene.scene_token, err.mean(), err.max())  # measured <= 0.12 / 0.26 m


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
    behind = np.array([[[-3.5, 0.0, 4.5, 1.9, 0.0]]])  # its front (-1.25 m) overlaps the ego box rear edge (0.5 - 2.042 m)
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
    assert cli.main(["sim", "--store", str(path), "--policy", "constant-velocity", "--scenes", "2", "--out", str(tmp_path / "o")]) == 0
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    for k in ("scenes", "score", "no_at_fault_collision", "drivable_area_compliance", "ego_progress", "time_to_collision",
              "comfort", "per_scene"):
        assert k in m
    assert m["scenes"] == 2 and len(m["per_scene"]) == 2
    assert m["score"] == pytest.approx(np.mean([s["score"] for s in m["per_scene"]]))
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
    assert cli.main(["sim", "--store", str(path), "--policy", "log-replay", "--scenes", "0", "--out", str(tmp_path / "x")]) == 2
    assert "--scenes 0" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # refused before anything was written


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
