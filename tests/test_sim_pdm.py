"""The pdm-closed reference and the check the planner shares with it (nsjax.sim.pdm, docs/closed_loop.md)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import jax
import numpy as np
import pytest
import shapely

from nsjax.data import store
from nsjax.reasoning.api import Decision
from nsjax.reasoning.config import get_section
from nsjax.sim import dynamics, loop, metrics, pdm, policies
from tests.test_eval import tiny_config, trained_run
from tests.test_sim import mini, straight_scene  # noqa: F401  (the real mini scenes' fixture)


def test_idm_acceleration_by_hand():
    # free road, 10 m/s towards 13.9 m/s: 1.5 * (1 - (10 / 13.9)^4)
    free = pdm.idm_free(np.array(10.0), 13.9) + pdm.idm_behind(np.array(10.0), np.inf, 0.0)
    assert float(free) == pytest.approx(1.5 * (1 - (10 / 13.9) ** 4))
    # a standing car 20 m ahead: s* = 1 + 10 * 1.5 + 10 * 10 / (2 sqrt(1.5 * 3)) = 39.57 m
    s_star = 1 + 15 + 100 / (2 * math.sqrt(4.5))
    behind = pdm.idm_free(np.array(10.0), 13.9) + pdm.idm_behind(np.array(10.0), 20.0, 0.0)
    assert float(behind) == pytest.approx(1.5 * (1 - (10 / 13.9) ** 4 - (s_star / 20.0) ** 2))
    # at the leader's speed and exactly the desired gap, without the free term: zero
    assert float(pdm.idm_free(np.array(5.0), 1e9) + pdm.idm_behind(np.array(5.0), 1 + 7.5, 5.0)) == pytest.approx(
        0.0, abs=1e-9
    )


def test_horizon_rollout_continues_the_interval_rollout_under_jit():
    speed, control = np.array([6.0, 0.0]), np.full((2, 2), np.nan)
    t = 0.5 * np.arange(1, pdm.PLAN_POINTS + 1)
    plans = np.stack([np.stack([6.0 * t, 0.02 * t**2], -1), np.stack([0.5 * t**2, np.zeros_like(t)], -1)])
    short, _ = dynamics.track_interval(speed, control, plans[:, :6])
    long, controls = dynamics.track_horizon(speed, control, plans, substeps=pdm.STEPS)
    assert long.shape == (2, pdm.STEPS, 4) and controls.shape == (2, pdm.STEPS, 2)
    np.testing.assert_allclose(np.asarray(long[:, : dynamics.SUBSTEPS]), np.asarray(short), atol=1e-5)
    # the accelerating plan, x = t^2 / 2: 1 m/s^2 from rest, 4 m/s after 4 s (the speed loop lags it by its
    # 0.5 s response time at most: 0.5 m/s)
    assert 3.5 < float(long[1, -1, 2]) <= 4.0
    assert isinstance(
        jax.jit(lambda p: dynamics.track_horizon(speed, control, p, substeps=pdm.STEPS)[0])(plans), jax.Array
    )


def _context(agents=(), *, speed=10.0, area=True):
    """A straight route along +x, the ego at the origin; agents: (x, y, vx, length, width)."""
    boxes = np.array([[x, y, length, width, 0.0] for x, y, _, length, width in agents]).reshape(-1, 5)
    vel = np.array([[vx, 0.0] for _, _, vx, _, _ in agents]).reshape(-1, 2)
    t = dynamics.SIM_DT * np.arange(pdm.STEPS + 1)[:, None, None]
    moved = np.broadcast_to(boxes, (len(t),) + boxes.shape).copy()
    moved[..., :2] += vel[None] * t
    fc = pdm.Forecast(boxes=moved, velocity=vel, static=np.zeros(len(boxes), bool))
    line = np.array([[0.0, 0.0], [pdm.ROUTE_LENGTH, 0.0]])
    drivable = pdm.prepared_area(shapely.LineString([(-50, 0), (200, 0)]).buffer(2.0)) if area else None
    return pdm.Context(
        line=line, forecast=fc, area=drivable, pose=np.zeros(3), speed=speed, offset=0.0, control=np.full(2, np.nan)
    )


def test_idm_proposals_stop_behind_a_standing_car():
    ctx = _context([(30.0, 0.0, 0.0, 4.5, 1.9)])
    props = pdm.idm_proposals(ctx.line, ctx.forecast, ctx.speed, ctx.offset)
    assert props.shape == (len(pdm.OFFSETS) * len(pdm.SPEED_FRACTIONS), pdm.PLAN_POINTS, 2)
    front = props[..., -1, 0] + metrics.EGO_FORWARD_OFFSET + metrics.EGO_LENGTH / 2
    assert (front <= 30.0 - 2.25).all()  # no proposal's front passes the car's rear
    # a car beside the lane (3.5 m to the left) does not hold up the centre proposals
    free = _context([(30.0, 3.5, 0.0, 4.5, 1.9)])
    centre = pdm.idm_proposals(free.line, free.forecast, free.speed, free.offset)[0]
    assert centre[-1, 0] > 40.0  # 4 s from 10 m/s, accelerating
    # the lateral offsets fade in over the distance of OFFSET_BLEND s at the ego's speed (20 m at 10 m/s)
    left = props[len(pdm.SPEED_FRACTIONS) * pdm.OFFSETS.index(1.0)]
    np.testing.assert_allclose(left[:, 1], np.minimum(left[:, 0] / 20.0, 1.0), atol=1e-9)
    assert pdm.blend_length(0.0) == pdm.BLEND_MIN  # standing: never sideways on the spot


def test_an_evasion_follows_no_oncoming_car_other_proposals_do():
    # a car in the ego's lane 40 m ahead coming at 10 m/s: without follow_oncoming (an evasion's) every proposal
    # is the free road's (the stopping ones brake as they do anyway); one creeping towards the ego at 0.3 m/s
    # (under ONCOMING_SPEED) is followed, and by default the oncoming one is too (braked for as if standing)
    free = _context()
    expect = pdm.idm_proposals(free.line, free.forecast, 10.0, 0.0)
    oncoming = _context([(40.0, 0.0, -10.0, 4.5, 1.9)])
    evading = pdm.idm_proposals(oncoming.line, oncoming.forecast, 10.0, 0.0, follow_oncoming=False)
    np.testing.assert_array_equal(evading, expect)
    creeping = _context([(40.0, 0.0, -0.3, 4.5, 1.9)])
    slowed = pdm.idm_proposals(creeping.line, creeping.forecast, 10.0, 0.0, follow_oncoming=False)
    assert slowed[0, -1, 0] < expect[0, -1, 0] - 5.0
    assert pdm.idm_proposals(oncoming.line, oncoming.forecast, 10.0, 0.0)[0, -1, 0] < expect[0, -1, 0] - 5.0


def test_the_blend_sets_how_soon_a_proposal_reaches_its_offset():
    # at 10 m/s over 1 s of driving (10 m) instead of OFFSET_BLEND's 2 s (20 m): y = min(x / 10, 1)
    free = _context()
    left = pdm.idm_proposals(free.line, free.forecast, 10.0, 0.0, offsets=(1.0,), targets=[10.0], blend=1.0)[0]
    np.testing.assert_allclose(left[:, 1], np.minimum(left[:, 0] / 10.0, 1.0), atol=1e-9)
    assert pdm.blend_length(10.0, 1.0) == 10.0 and pdm.blend_length(1.0, 1.0) == pdm.BLEND_MIN


def test_check_scores_by_hand():
    # constant 10 m/s straight on into a car standing 30 m ahead, against braking to a stop at 3 m/s^2
    ctx = _context([(30.0, 0.0, 0.0, 4.5, 1.9)])
    t = 0.5 * np.arange(1, pdm.PLAN_POINTS + 1)
    cruise = np.stack([10.0 * t, np.zeros_like(t)], -1)
    stop_t = np.minimum(t, 10.0 / 3.0)
    brake = np.stack([10.0 * stop_t - 1.5 * stop_t**2, np.zeros_like(t)], -1)
    off_road = np.stack([10.0 * t, 0.8 * t**2], -1)  # drifts 12.8 m to the left
    states, controls = pdm.rollouts(np.full(3, 10.0), np.stack([cruise, brake, off_road]))
    sc = pdm.score_proposals(states, controls, ctx)
    assert sc["no_at_fault_collision"].tolist() == [0.0, 1.0, 1.0]
    assert sc["drivable_area_compliance"].tolist() == [1.0, 1.0, 0.0]
    assert sc["score"][0] == 0.0 and sc["score"][2] == 0.0
    # the brake alone is safe: its progress is the best of the safe ones, EP 1; its comfort within bounds
    assert sc["ego_progress"][1] == 1.0 and sc["comfort"][1] == 1.0 and sc["time_to_collision"][1] == 1.0
    assert pdm.choose(sc) == 1
    # a car reaching the ego from behind is not its fault; every score 0: the least progress is driven
    behind = _context([(-8.0, 0.0, 15.0, 4.5, 1.9)])
    st2, ct2 = pdm.rollouts(np.full(1, 10.0), cruise[None])
    assert pdm.score_proposals(st2, ct2, behind)["no_at_fault_collision"][0] == 1.0
    assert pdm.choose({"score": np.zeros(3), "progress_m": np.array([5.0, 1.0, 3.0])}) == 1
    # stops 7.31 m and 7.28 m long are equally cautious: the first (the centre line's) is driven, not the one
    # 3 cm shorter shifted towards the kerb
    assert pdm.choose({"score": np.zeros(4), "progress_m": np.array([26.4, 7.31, 7.28, 7.80])}) == 1
    assert pdm.choose({"score": np.array([0.5, 0.9, 0.9]), "progress_m": np.zeros(3)}) == 1
    # under a decided stop a tie goes to the least progress (a learned plan creeping on comes first)
    creeping = {"score": np.array([1.0, 1.0, 1.0, 0.8]), "progress_m": np.array([1.2, 0.9, 0.0, -1.0])}
    assert pdm.choose(creeping) == 0 and pdm.choose(creeping, stopping=True) == 2
    # only the allowed ones compete (the best allowed, by score; all zero: the least progress allowed); none
    # allowed: all do
    assert pdm.choose(creeping, stopping=True, allowed=np.array([True, True, False, True])) == 1
    zeros = {"score": np.zeros(3), "progress_m": np.array([5.0, 1.0, 3.0])}
    assert pdm.choose(zeros, allowed=np.array([True, False, True])) == 2
    assert pdm.choose(zeros, allowed=np.zeros(3, bool)) == 1
    # every score 0: the latest first contact first (none: latest), then the least progress among those
    assert pdm.choose({**zeros, "first_contact_s": np.array([2.0, 1.5, 2.0])}) == 2
    assert pdm.choose({**zeros, "first_contact_s": np.array([np.inf, 1.5, 2.0])}) == 0
    assert pdm.choose({**zeros, "first_contact_s": np.array([2.0, 1.5, 2.0])}, allowed=np.array([0, 1, 0], bool)) == 1
    # the cruise meets the car's rear (27.75 m) with its front (EGO_FORWARD_OFFSET + EGO_LENGTH / 2 ahead of the
    # origin) at 10 m/s, within the 0.1 s step; the brake and the one off the road meet nothing
    front = metrics.EGO_FORWARD_OFFSET + metrics.EGO_LENGTH / 2
    assert abs(sc["first_contact_s"][0] - (27.75 - front) / 10.0) <= dynamics.SIM_DT + 1e-9
    assert np.isinf(sc["first_contact_s"][1:]).all()


def test_a_decided_stop_leaves_out_the_plans_that_speed_up():
    """Rolled out by the tracker from 0.4 m/s: a plan that creeps on at +0.5 m/s^2 exceeds 0.4 m/s and cannot
    carry out a stop; one that brakes to a standstill, or one that stands from standing, can."""
    t = dynamics.PLAN_DT * np.arange(1, pdm.PLAN_POINTS + 1)
    creep = np.stack([0.4 * t + 0.25 * t**2, np.zeros_like(t)], -1)  # x = v0 t + a t^2 / 2, a = 0.5
    stop = np.stack([np.minimum(0.4 * t - 0.5 * t**2, 0.08), np.zeros_like(t)], -1)  # a = -1 to 0 at 0.4 s
    states, _ = pdm.rollouts(np.full(2, 0.4), np.stack([creep, stop]))
    assert states[0, :, 2].max() > 0.5 and states[1, -1, 2] < metrics.STOPPED_SPEED
    assert pdm.not_speeding_up(states, 0.4).tolist() == [False, True]
    standing, _ = pdm.rollouts(np.zeros(1), np.zeros((1, pdm.PLAN_POINTS, 2)))
    assert pdm.not_speeding_up(standing, 0.0).tolist() == [True]


def test_a_decided_slower_speed_leaves_out_the_plans_that_keep_theirs():
    """By hand, from 8.1 m/s under a decided 2.8 m/s: the cap is max(2.8, 8.1 - 1.5 x 4 = 2.1) = 2.8 m/s, met within
    0.5 m/s; a rollout ending at 7.3 m/s (-0.2 m/s^2) or 3.4 m/s does not slow to it, one ending at 3.2 m/s does.
    From 14 m/s under a decided 2.8 m/s the cap is 14 - 6 = 8 m/s (the least slowing asked for: 1.5 m/s^2)."""
    states = np.zeros((3, pdm.STEPS, 4))
    states[:, -1, 2] = [7.3, 3.4, 3.2]
    assert pdm.slows_to(states, 8.1, 2.8).tolist() == [False, False, True]
    states[:, -1, 2] = [8.6, 8.4, 2.0]
    assert pdm.slows_to(states, 14.0, 2.8).tolist() == [False, True, True]


def test_route_keeps_the_last_lane_where_the_ego_is_on_none():
    scene = straight_scene(speed=8.0, with_map=False)
    record = dict(scene.records[4])
    pose = np.asarray(record["ego_pose"], np.float64)
    assert pdm.route(record)[-1, 1] == 0.0  # no lane, no memory: straight ahead
    arc = pose[:2] + np.stack(
        [30.0 * np.sin(np.linspace(-0.2, 1.2, 40)), 30.0 * (1 - np.cos(np.linspace(-0.2, 1.2, 40)))], -1
    )
    kept = pdm.route(record, previous=arc)
    assert np.hypot(*kept[0]) < 1.0 and kept[10, 1] > 1.0  # from the ego on, bending left as the kept lane does
    far = arc + np.array([0.0, 10.0])  # a route 10 m away is not the ego's
    assert pdm.route(record, previous=far)[-1, 1] == 0.0


def test_pdm_closed_stops_behind_a_parked_car_where_constant_velocity_hits_it():
    # 8 s simulated from 20 m at 10 m/s (longer, the logged ego would drive 60 m past the car and leave it out of
    # the samples' agent range)
    scene = straight_scene(speed=10.0, parked_at=60.0, keyframes=21)
    r = loop.simulate([scene], policies.make_policy("pdm-closed"))[0]
    s = metrics.score_scene(scene, r)
    assert s["no_at_fault_collision"] == 1.0 and s["drivable_area_compliance"] == 1.0
    front = r.ego[-1, 0] + metrics.EGO_FORWARD_OFFSET + metrics.EGO_LENGTH / 2
    assert 60.0 - 2.25 - 6.0 < front < 60.0 - 2.25  # stopped behind it, within a few metres
    assert r.ego[-1, 2] < 1.0  # creeping up to the IDM gap (1 m), never into it


def test_pdm_closed_on_the_real_mini_scenes(mini):  # noqa: F811
    _, scenes = mini
    per = [metrics.score_scene(s, r) for s, r in zip(scenes, loop.simulate(scenes, policies.make_policy("pdm-closed")))]
    still = [
        metrics.score_scene(s, r) for s, r in zip(scenes, loop.simulate(scenes, policies.make_policy("stand-still")))
    ]
    assert all(p["drivable_area_compliance"] == 1.0 for p in per)  # the route and the check keep it on the road
    assert np.mean([p["ego_progress"] for p in per]) > 0.9 > np.mean([p["ego_progress"] for p in still])
    assert np.mean([p["score"] for p in per]) > np.mean([p["score"] for p in still])


def test_checked_planner_labels_its_source_and_unchecked_is_the_raw_plan(mini, tmp_path_factory):  # noqa: F811
    path, scenes = mini
    workdir = trained_run(tmp_path_factory)
    config = tiny_config(workdir)
    shapes = store.open_store(path).manifest["shapes"]
    checked = policies.make_policy("planner", config=config, workdir=workdir, store_shapes=shapes)
    raw = policies.make_policy("planner-unchecked", config=config, workdir=workdir, store_shapes=shapes)
    assert (checked.name, raw.name) == ("planner", "planner-unchecked")
    r = loop.simulate(scenes[:2], checked)
    # "learned", "learned path" or "pdm k", each with ", moving off" where the ego moves off
    sources = {d.rsplit("[", 1)[1].rstrip("]").split(",")[0].split()[0] for x in r for d in x.decisions}
    assert sources and sources <= {"learned", "pdm"}
    records = [s.records[loop.start_frame(s)] for s in scenes[:2]]
    plans, labels = raw.plan(records)
    assert plans.shape == (2, records[0]["future.xy"].shape[0], 2) and all("[" not in lab for lab in labels)


def test_a_crawling_ego_moves_off_where_nothing_hazardous_is_decided_and_after_a_released_stop_only():
    planner = object.__new__(policies.Planner)  # moves_off and proposal_speeds read only the reasoning config
    planner.reasoner = SimpleNamespace(config=get_section())
    keep = lambda speed, tier: Decision(action="keep_lane", speed=speed, tier=tier, trace={})  # noqa: E731
    cruise, default = keep("current", "efficiency"), keep("current", "comfort")
    kept, stop, alarm = ("current", "efficiency"), ("zero", "safety"), ("zero", "emergency")
    # rolling at creep (0.75-2.75 m/s): moves off under cruise and the default; not under a hazard's decision
    # (safety, emergency) or a decided speed, nor at `slow` and above, nor in the step right after a stop
    assert planner.moves_off(cruise, 1.5, (kept,))
    assert planner.moves_off(default, 1.5)
    assert not planner.moves_off(keep("current", "safety"), 1.5)
    assert not planner.moves_off(keep("current", "emergency"), 1.5)
    assert not planner.moves_off(keep("creep", "efficiency"), 1.5)
    assert not planner.moves_off(cruise, 3.0)
    assert not planner.moves_off(cruise, 1.5, (kept, stop))
    # standing (< 0.75 m/s): only where the engine stopped it earlier and released it a step ago or more
    assert not planner.moves_off(cruise, 0.0)
    assert not planner.moves_off(cruise, 0.0, (kept, kept))
    assert not planner.moves_off(cruise, 0.0, (stop,))
    assert planner.moves_off(cruise, 0.0, (stop, kept))
    assert planner.moves_off(default, 0.0, (stop, kept))
    # an emergency decision holds it for EMERGENCY_WAIT = 3 s (6 replanning steps of 0.5 s), then it moves off
    assert policies.EMERGENCY_WAIT == 3.0
    assert not planner.moves_off(default, 0.0, (alarm,) + (kept,) * 5)
    assert planner.moves_off(default, 0.0, (alarm,) + (kept,) * 6)
    assert not planner.moves_off(cruise, 1.5, (kept, ("current", "emergency"), kept))
    assert planner.proposal_speeds(cruise, 1.5, moving_off=True) == pytest.approx([4.0, 3.2, 2.4, 1.6, 0.8, 0.0])
    assert planner.proposal_speeds(cruise, 1.5) == pytest.approx([1.5, 1.2, 0.9, 0.6, 0.3, 0.0])
    assert planner.proposal_speeds(keep("zero", "safety"), 1.5, moving_off=False) == [0.0] * 6


def test_a_nudge_proposes_the_widest_shift_first_and_an_evasion_reaches_it_in_half_the_time():
    planner = object.__new__(policies.Planner)  # side_offsets reads only the reasoning config (evade_max 1.75 m)
    planner.reasoner = SimpleNamespace(config=get_section())
    assert planner.side_offsets("nudge_right") == pytest.approx((-1.75, -1.3125, -0.875, -0.4375))
    assert planner.side_offsets("nudge_left") == pytest.approx((1.75, 1.3125, 0.875, 0.4375))
    assert planner.side_offsets("keep_lane") == policies.SIDE_FREE_OFFSETS
    nudge = lambda tier: Decision(action="nudge_right", speed="current", tier=tier, trace={})  # noqa: E731
    assert policies.Planner.side_blend(nudge("emergency")) == policies.EVADE_BLEND == 1.0
    assert policies.Planner.side_blend(nudge("safety")) == pdm.OFFSET_BLEND == 2.0
    assert policies.Planner.evades(nudge("emergency")) and not policies.Planner.evades(nudge("safety"))
    keep = Decision(action="keep_lane", speed="current", tier="emergency", trace={})
    assert policies.Planner.side_blend(keep) == pdm.OFFSET_BLEND
    # a lane change: to the next lane's centre (3.5 m), three quarters, half, and its own lane, over 2 s
    assert planner.side_offsets("change_lane_right") == pytest.approx((-3.5, -2.625, -1.75, 0.0))
    assert planner.side_offsets("change_lane_left") == pytest.approx((3.5, 2.625, 1.75, 0.0))
    change = Decision(action="change_lane_left", speed="current", tier="safety", trace={})
    assert policies.Planner.side_blend(change) == policies.LANE_CHANGE_BLEND == 2.0


def test_after_braking_for_a_hazard_the_ego_resumes_the_speed_it_drove_at():
    planner = object.__new__(policies.Planner)
    planner.reasoner, planner.resume = SimpleNamespace(config=get_section()), {}
    d = lambda speed, tier: Decision(action="keep_lane", speed=speed, tier=tier, trace={})  # noqa: E731
    cruise, queue = d("current", "efficiency"), d("creep", "safety")
    # cruising at 9 m/s: nothing to resume
    assert planner.resumes("s", cruise, 9.0, ()) == 0.0
    # a hazard run begins at 9 m/s (remembered), goes on at 5 (not: the run began earlier); no target under it
    assert planner.resumes("s", queue, 9.0, (("current", "efficiency"),)) == 0.0
    assert planner.resumes("s", queue, 5.0, (("creep", "safety"),)) == 0.0 and planner.resume["s"] == 9.0
    # cruising again at 3.5 m/s: the proposals aim at 9 m/s, not at 3.5
    assert planner.resumes("s", cruise, 3.5, (("creep", "safety"),)) == 9.0
    assert planner.proposal_speeds(cruise, 3.5, resume=9.0) == pytest.approx([9.0, 7.2, 5.4, 3.6, 1.8, 0.0])
    # a decided class other than `current` is not raised; back within 0.5 m/s of it, it is forgotten
    assert planner.proposal_speeds(d("slow", "efficiency"), 3.5, resume=9.0)[0] == pytest.approx(4.0)
    assert planner.resumes("s", cruise, 8.7, (("current", "efficiency"),)) == 0.0 and "s" not in planner.resume
    assert planner.resumes("s", cruise, 5.0, (("current", "efficiency"),)) == 0.0
    # not within EMERGENCY_WAIT (3 s, 6 steps) of an emergency decision; a crawling ego only where it moves off
    planner.resume["s"] = 9.0
    alarm, kept = ("zero", "emergency"), ("current", "efficiency")
    assert planner.resumes("s", cruise, 5.0, (alarm,) + (kept,) * 5) == 0.0
    assert planner.resumes("s", cruise, 5.0, (alarm,) + (kept,) * 6) == 9.0
    assert planner.resumes("s", cruise, 0.0, (kept,) * 7) == 0.0
    assert planner.resumes("s", cruise, 0.0, (kept,) * 7, moving_off=True) == 9.0
    # a run of slower decided speeds (the template's `slow` for a stalled car ahead, efficiency) is remembered from
    # its start as a hazard run is; a lane change round the car (A6c, safety, at `current`) resumes it
    planner.resume = {}
    slow, change = (
        d("slow", "efficiency"),
        Decision(action="change_lane_right", speed="current", tier="safety", trace={}),
    )
    assert planner.resumes("s", slow, 8.0, (kept,)) == 0.0 and planner.resume["s"] == 8.0
    assert planner.resumes("s", change, 3.8, (("slow", "efficiency"),)) == 8.0


def test_after_the_checks_own_braking_a_proposal_aims_back_at_the_speed_cruised():
    planner = object.__new__(policies.Planner)
    planner.reasoner, planner.cruise = SimpleNamespace(config=get_section()), {}
    d = lambda speed, tier: Decision(action="keep_lane", speed=speed, tier=tier, trace={})  # noqa: E731
    cruise, kept = d("current", "efficiency"), ("current", "efficiency")
    # cruising at 8.3 m/s: remembered, nothing further to offer
    assert planner.cruises("s", cruise, 8.3, (kept,)) == 0.0 and planner.cruise["s"] == 8.3
    # the check braked to 3.2 m/s for crossing traffic the engine saw clear (every decision plain): 8.3 again
    assert planner.cruises("s", cruise, 3.2, (kept,) * 8) == 8.3
    # within DECIDED_SPEED_TOL (0.5 m/s) of it, none; a hazard decision (`slow`, safety) neither offers nor raises
    # it; nor within EMERGENCY_WAIT (3 s) of an emergency, nor for a crawling ego that does not move off
    assert planner.cruises("s", cruise, 7.9, (kept,)) == 0.0
    assert planner.cruises("s", d("slow", "safety"), 9.5, (kept,)) == 0.0 and planner.cruise["s"] == 8.3
    assert planner.cruises("s", cruise, 3.2, (("zero", "emergency"),) + (kept,) * 5) == 0.0
    assert planner.cruises("s", cruise, 0.5, (kept,) * 8) == 0.0
    assert planner.cruises("s", cruise, 0.5, (kept,) * 8, moving_off=True) == 8.3


def test_a_lane_change_under_way_keeps_its_side_and_a_nudge_to_it_goes_on_as_the_change():
    free = {
        "ego": {"speed": 4.0, "command": "straight"},
        "objects": [],
        "map": {"left_lane_free": True, "right_lane_free": True},
    }
    # begun to the right: the left lane is not offered to the engine; to the left, the right one; none: as it is
    held = policies.holding_lane_change(free, "change_lane_right")
    assert held["map"] == {"left_lane_free": False, "right_lane_free": True} and free["map"]["left_lane_free"]
    assert policies.holding_lane_change(free, "change_lane_left")["map"]["right_lane_free"] is False
    assert policies.holding_lane_change(free, None) is free
    # halfway over, the car it passes is a nudge away: a nudge to the change's side is carried out as the change
    # (its offsets, blend and speed), one to the other side, an emergency evasion or no change under way as decided
    nudge = lambda action, tier="safety": Decision(action=action, speed="slow", tier=tier, trace={})  # noqa: E731
    carried = policies.carried_out_as(nudge("nudge_right"), "change_lane_right")
    assert (carried.action, carried.speed, carried.tier) == ("change_lane_right", "current", "safety")
    assert policies.carried_out_as(nudge("nudge_left"), "change_lane_right").action == "nudge_left"
    assert policies.carried_out_as(nudge("nudge_right", "emergency"), "change_lane_right").action == "nudge_right"
    assert policies.carried_out_as(nudge("nudge_right"), None).action == "nudge_right"
    # a lane change moves a crawling ego off (it leaves the blockage it crawled behind), as cruise does
    planner = object.__new__(policies.Planner)
    planner.reasoner = SimpleNamespace(config=get_section())
    assert planner.moves_off(carried, 1.5, (("creep", "safety"),))
    assert not planner.moves_off(nudge("nudge_right"), 1.5, (("creep", "safety"),))


def _ramped_reference(speed, target, accel, steps=pdm.STEPS, dt=dynamics.SIM_DT):
    """Distance (m) at every 0.5 s of a free-road IDM ramped at IDM_JERK from `accel`, written out step by step."""
    s, v, prev, out = 0.0, speed, accel, []
    for k in range(steps):
        free = 1.5 * max(1.0 - (v / target) ** 4, -2.0)
        free = min(max(free, prev - 2.0 * dt), prev + 2.0 * dt)
        prev = free
        a = min(max(free, -6.0), 1.5)
        v_new = max(v + a * dt, 0.0)
        s += 0.5 * (v + v_new) * dt
        v = v_new
        if (k + 1) % dynamics.SUBSTEPS == 0:
            out.append(s)
    return np.array(out)


def test_ramped_idm_proposals_change_their_acceleration_at_the_jerk_bound():
    free = _context(speed=9.0)
    both = pdm.idm_proposals(free.line, free.forecast, 9.0, 0.0, offsets=(0.0,), targets=[4.0], ramped_offsets=(0.0,))
    plain, ramped = both
    np.testing.assert_allclose(ramped[:, 0], _ramped_reference(9.0, 4.0, 0.0), atol=1e-9)
    np.testing.assert_allclose(ramped[:, 1], 0.0, atol=1e-9)
    # unramped, IDM's own (v / v0)^4 brakes at the bicycle model's 6 m/s^2 from the first step: 0.5 s on it is
    # at 4.5 - 6 * 0.5^2 / 2 = 3.75 m
    assert float(pdm.idm_free(np.array(9.0), 4.0)) == pytest.approx(1.5 * (1 - 2.25**4))
    assert plain[0, 0] == pytest.approx(4.5 - 0.5 * 6.0 * 0.25, abs=1e-9)
    assert ramped[0, 0] > plain[0, 0] + 0.5
    # the leader's part is not ramped: behind a standing car 30 m ahead the ramped proposals stop short of it
    car = _context([(30.0, 0.0, 0.0, 4.5, 1.9)], speed=10.0)
    stops = pdm.idm_proposals(car.line, car.forecast, 10.0, 0.0, offsets=(), targets=[10.0, 5.0], ramped_offsets=(0.0,))
    assert stops.shape == (2, pdm.PLAN_POINTS, 2)
    front = stops[:, -1, 0] + metrics.EGO_FORWARD_OFFSET + metrics.EGO_LENGTH / 2
    assert (front <= 30.0 - 2.25).all()


def test_the_planner_reads_its_own_braking_only_after_a_stop_of_the_engine(monkeypatch):
    planner = object.__new__(policies.Planner)
    planner.reasoner, planner.decides = policies.Reasoner(get_section(), "template"), True
    planner.past, planner.resume, planner.changing, planner.cruise, planner.stopped = {}, {}, {}, {}, {}
    # 6 m/s braking at 3 m/s^2 stands within 2 s < trend_stop_time (2.5 s): A11's ego_stopping caps at zero
    braking = {"ego": {"speed": 6.0, "command": "straight", "acceleration": -3.0}, "objects": []}
    monkeypatch.setattr(policies, "scene_from_sample", lambda record: braking)
    record = {"scene_token": "s", "ego_state.speed": np.float32(6.0)}
    speed = lambda: planner.decide([record])[1][0].split(" ")[0]  # noqa: E731
    assert speed() == "keep_lane/zero"  # the scene's first step: the logged ego's braking is the driver's
    planner.past["s"] = [("current", "efficiency")]
    assert speed() == "keep_lane/current"  # after cruising: the check's own braking, left out
    planner.past["s"] = [("current", "efficiency")]
    assert speed() == "keep_lane/current"  # after cruising: the check's own braking, left out
    assert planner.stopped["s"] is False  # what the rule decided, not A11's cap
    planner.past["s"], planner.stopped["s"] = [("zero", "safety")], True
    assert speed() == "keep_lane/zero"  # after a hazard rule's stop: the engine's own, it holds
    # after a hazard rule's `slow` (a nudge past cones) the braking is the approach to it: read back as the
    # driver's, A11 capped every later nudge at zero and the ego crawled behind the cones; left out
    planner.past["s"], planner.stopped["s"] = [("zero", "safety")], False
    assert speed() == "keep_lane/current"
    planner.past["s"], planner.changing["s"] = [("current", "safety")], "change_lane_right"
    assert speed() == "keep_lane/current"  # during a lane change: braking for what it leaves, left out
    assert planner.changing["s"] is None  # the change is over (nothing to change lane round)
    assert policies.without_own_braking(braking)["ego"]["acceleration"] == 0.0
    assert braking["ego"]["acceleration"] == -3.0  # not modified in place
    speeding_up = {"ego": {"speed": 2.0, "command": "straight", "acceleration": 1.0}, "objects": []}
    assert policies.without_own_braking(speeding_up) is speeding_up


def test_agents_out_of_every_rollouts_reach_are_left_out_of_the_check_and_change_nothing():
    near, far = (30.0, 0.0, 0.0, 4.5, 1.9), (150.0, 40.0, -5.0, 4.5, 1.9)  # the far one closes at 5 m/s
    ctx, ctx_far = _context([near]), _context([near, far])
    props = pdm.idm_proposals(ctx.line, ctx.forecast, ctx.speed, ctx.offset)
    np.testing.assert_allclose(props, pdm.idm_proposals(ctx_far.line, ctx_far.forecast, ctx.speed, ctx.offset))
    states, controls = pdm.rollouts(
        np.full(len(props), ctx.speed), props, np.broadcast_to(ctx.control, (len(props), 2))
    )
    states, controls = np.asarray(states), np.asarray(controls)
    # 4 s from 10 m/s reach ~55 m of the origin; the far car's nearest is 150 - 20 m along and 40 m beside
    kept = pdm.within_reach(ctx_far.forecast, states)
    assert kept.boxes.shape[1] == 1 and kept.boxes[0, 0, 0] == 30.0
    with_far, without = pdm.score_proposals(states, controls, ctx_far), pdm.score_proposals(states, controls, ctx)
    for key in with_far:
        np.testing.assert_array_equal(with_far[key], without[key])
    # a car that does come within reach stays in
    close = _context([near, (60.0, 3.5, -10.0, 4.5, 1.9)])
    assert pdm.within_reach(close.forecast, states).boxes.shape[1] == 2
