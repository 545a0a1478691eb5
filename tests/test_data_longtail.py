"""The long-tail suite (nsjax.data.longtail): each family stages its pre-crash event, the expert survives it,
and the suite converts into a store whose scenes name their family."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from nsjax.data import longtail, synthetic
from nsjax.data import store as store_lib
from nsjax.data.synthetic_sim import INNER, LANE_WIDTH, OUTER, ROAD_HALF
from nsjax.sim import loop, metrics, policies, world
from tests.conftest import REPO_ROOT

SEED = 100  # the tuning seed range of experiments/long_tail.py


@pytest.fixture(scope="module")
def scenes():
    """One simulated variant of every family: {family: Scene}."""
    out = {}
    for j in range(len(longtail.FAMILIES)):
        family = longtail.FAMILIES[(j + SEED) % len(longtail.FAMILIES)]
        out[family], _ = synthetic._simulate(family, SEED, j, longtail.SECONDS)
    return out


def _track(actor) -> np.ndarray:
    """(steps, 6) history with NaN rows where the actor is absent."""
    return np.array([h if h is not None else [np.nan] * 6 for h in actor.history])


def _adversary(scene, **match):
    found = [a for a in scene.actors if not a.clutter and all(getattr(a, k) == v for k, v in match.items())]
    assert found, f"{scene.family}: no actor with {match}"
    return found[0]


def test_every_family_draws_from_its_ranges(scenes):
    assert len(longtail.FAMILIES) == 8 and set(scenes) == set(longtail.FAMILIES)
    for family, scene in scenes.items():
        for key, (lo, hi) in longtail.RANGES[family].items():
            assert lo <= scene.params[key] <= hi, (family, key)


def test_unknown_family_is_refused():
    with pytest.raises(ValueError, match="unknown long-tail family 'nope'"):
        longtail.draw(np.random.default_rng(0), "nope")


def test_lead_braking_brakes_hard_to_a_stop(scenes):
    s = scenes["lead_braking"]
    lead = _adversary(s, ignores_ego=True)
    v = _track(lead)[:, 3]
    assert np.nanmin(np.diff(v) / 0.1) == pytest.approx(-s.params["decel"], abs=1e-6)
    assert np.nanmin(v) == 0.0


def test_cut_in_ends_in_the_ego_lane_ahead(scenes):
    s = scenes["cut_in_close"]
    car = _adversary(s, ignores_ego=True)
    t, ego = _track(car), _track(s.ego)
    start, end = int(s.params["cut_at"] / 0.1), int(round((s.params["cut_at"] + s.params["duration"]) / 0.1)) + 2
    y_ego_lane, y_other = (INNER, OUTER) if s.lane == "inner" else (OUTER, INNER)
    assert t[start, 1] == pytest.approx(y_other, abs=1e-6) and t[end, 1] == pytest.approx(y_ego_lane, abs=1e-6)
    gap = t[start, 0] - ego[start, 0] - (car.size[0] + s.ego.size[0]) / 2
    assert 0.0 < gap < s.params["ahead"] + 1.5  # it starts over close in front: inside the ego's headway


def test_pedestrian_is_hidden_until_out_from_behind_the_van(scenes):
    s = scenes["ped_behind_parked"]
    ped = _adversary(s, kind="pedestrian")
    van = _adversary(s, category="vehicle.truck", kind="static")
    t = _track(ped)
    first = int(np.flatnonzero(~np.isnan(t[:, 0]))[0])
    assert first > 0 and all(h is None for h in ped.history[:first])
    # first seen with its body just clear of the van's road-side flank, and walking into the road
    assert t[first, 1] - 0.35 == pytest.approx(van.xy[1] + van.size[1] / 2, abs=0.2)
    assert t[first, 3] == pytest.approx(s.params["walk_speed"])


def test_cyclist_swerves_into_the_lane(scenes):
    s = scenes["cyclist_swerve"]
    bike = _adversary(s, category="vehicle.bicycle", ignores_ego=True)
    y = _track(bike)[:, 1]
    y_lane = OUTER
    assert np.nanmin(np.abs(y - y_lane)) == pytest.approx(LANE_WIDTH / 2 + 0.05 - s.params["swerve"], abs=1e-6)


def test_oncoming_vehicle_crosses_the_centre_line_and_returns(scenes):
    s = scenes["oncoming_drift"]
    car = _adversary(s, ignores_ego=True)
    y = _track(car)[:, 1]
    assert np.nanmin(y) == pytest.approx(-INNER - s.params["drift"], abs=1e-6)  # its lane is at y = +1.75
    assert np.nanmin(y) < 0.0 and y[~np.isnan(y)][-1] == pytest.approx(-INNER, abs=1e-6)


def test_red_runner_reaches_the_ego_lane_when_the_ego_would(scenes):
    s = scenes["junction_red_runner"]
    runner = _adversary(s, ignores_ego=True)
    t = _track(runner)
    y_ego = INNER if s.lane == "inner" else OUTER
    k = int(np.nanargmin(np.abs(t[:, 1] - y_ego)))
    assert np.nanmin(t[:, 3]) == pytest.approx(s.params["runner_speed"])  # it never slows
    ego0 = s.ego.history[0]
    t_ego = (t[k, 0] - ego0[0]) / ego0[3]  # the ego at its start speed
    assert k * 0.1 == pytest.approx(t_ego + s.params["offset"], abs=0.1 + 0.2 * abs(t_ego))  # the ego speeds up a bit


def test_lane_closed_blocks_the_whole_lane_and_the_expert_changes_lane(scenes):
    s = scenes["lane_closed"]
    y_lane = INNER if s.lane == "inner" else OUTER
    taper = np.array([b.xy for b in s.blockers[:6]])
    assert taper[:, 1].max() - taper[:, 1].min() == pytest.approx(LANE_WIDTH - 0.6)
    assert abs(taper[:, 1].mean() - y_lane) < 1e-9
    assert s.ego_offset is not None and abs(s.ego_offset[2]) == pytest.approx(INNER - OUTER)


def test_lead_stopped_stands_in_the_ego_lane(scenes):
    s = scenes["lead_stopped"]
    car = s.blockers[0]
    assert car.category == "vehicle.car" and abs(car.xy[1] - (INNER if s.lane == "inner" else OUTER)) < 1e-9
    assert abs(car.xy[1]) < ROAD_HALF


def test_expert_log_has_no_at_fault_collision_in_any_family(tmp_path):
    """The suite through the store and the closed loop: log replay of one variant per family is collision-free
    and every scene's family is recoverable from the store's manifest."""
    out = tmp_path / "lt"
    cmd = [
        sys.executable,
        "-m",
        "nsjax.cli",
        "data",
        "convert",
        "--source",
        "synthetic",
        "--suite",
        "longtail",
        "--num-scenes",
        "8",
        "--seed",
        str(SEED),
        "--out",
        str(out),
        "--no-progress",
    ]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    store = store_lib.open_store(out)
    generator = store.manifest["source"]["generator"]
    assert generator["families"] == list(longtail.FAMILIES) and generator["seconds"] == longtail.SECONDS
    families = synthetic.scene_families(generator)
    scene_table = json.loads((tmp_path / "lt-nuscenes" / synthetic.VERSION / "scene.json").read_text())
    for row in scene_table:
        assert row["description"].startswith(f"synthetic family={families[row['token']]} params=")
    scenes = world.load_scenes(store)
    rollouts = loop.simulate(scenes, policies.make_policy("log-replay"))
    per_scene = [metrics.score_scene(s, r) for s, r in zip(scenes, rollouts)]
    assert sorted(families[s.scene_token] for s in scenes) == sorted(longtail.FAMILIES)
    for s, m in zip(scenes, per_scene):
        assert m["no_at_fault_collision"] == 1.0, families[s.scene_token]
        assert m["drivable_area_compliance"] == 1.0, families[s.scene_token]


def test_scene_families_refuses_a_record_that_is_not_a_generator():
    with pytest.raises(ValueError, match="not a synthetic generator record"):
        synthetic.scene_families({"name": "scenarionet"})
    fam = synthetic.scene_families({"seed": 3, "families": ["a", "b"], "num_scenes": 3})
    assert list(fam.values()) == ["b", "a", "b"]  # scene j of seed 3: families[(j + 3) % 2]


def test_score_losses_rescore_each_subscore_by_hand():
    """experiments/long_tail.py's score decomposition: the score's formula with one sub-score set to 1."""
    sys.path.insert(0, str(REPO_ROOT / "experiments"))
    import long_tail

    e = {"no_at_fault_collision": 1.0, "drivable_area_compliance": None, "time_to_collision": 0.0, "ego_progress": 0.5,
         "comfort": 0.0, "score": 2.5 / 12, "scene_token": "a", "comfort_failed": ["min_lon_accel"]}  # fmt: skip
    hit = {
        **e,
        "no_at_fault_collision": 0.0,
        "time_to_collision": 1.0,
        "comfort": 1.0,
        "score": 0.0,
        "scene_token": "b",
    }
    assert long_tail.rescored(e) == pytest.approx(2.5 / 12)  # 5 * 0 + 5 * 0.5 + 2 * 0
    assert long_tail.rescored(e, time_to_collision=True) == pytest.approx(7.5 / 12)
    assert long_tail.rescored(e, comfort=True) == pytest.approx(4.5 / 12)
    assert long_tail.rescored(hit) == 0.0 and long_tail.rescored(hit, no_at_fault_collision=True) == pytest.approx(
        9.5 / 12
    )
    lines = long_tail.score_losses({"p": [{"per_scene": [e, hit]}]}, {"a": "lead_braking", "b": "lane_closed"}, ("p",))
    # mean over the two scenes: score (2.5 + 0) / 24; NC = 1 (2.5 + 9.5) / 24; TTC = 1 (7.5 + 0) / 24; EP = 1
    # (5 + 0) / 24; C = 1 (4.5 + 0) / 24; TTC = C = 1 (9.5 + 0) / 24
    assert lines[2] == "| p | 0.104 | 0.500 | 0.312 | 0.208 | 0.188 | 0.396 |"
    assert lines[-1] == "- p: lead_braking 1 (min_lon_accel 1)."


def test_failed_comfort_bounds_names_each_broken_bound():
    inside = {k: (b + 0.5 if k.startswith("min") else b - 0.5) for k, b in metrics.COMFORT_BOUNDS.items()}
    assert metrics.failed_comfort_bounds(inside) == [] and metrics.within_comfort(inside)
    broken = {**inside, "min_lon_accel": -4.06, "max_abs_lon_jerk": 4.2}
    assert metrics.failed_comfort_bounds(broken) == ["min_lon_accel", "max_abs_lon_jerk"]
    assert not metrics.within_comfort(broken)
