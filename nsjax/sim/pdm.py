"""A PDM-Closed-style rule-based planner: lane centre line, IDM proposals, each checked by the simulator itself.

After PDM-Closed (Dauner et al., "Parting with Misconceptions about
Learning-based Vehicle Motion Planning", CoRL 2023), on this simulator's own
parts (docs/closed_loop.md, "The pdm-closed reference"):

1. **Route**: the lane centre line the reasoning engine follows for the
   command (`nsjax.reasoning.scene.lane_centerline`); off every lane,
   straight ahead.
2. **Proposals**: `len(SPEED_FRACTIONS) x len(OFFSETS)` = 18: the centre line
   shifted by each lateral offset, the ego's own offset fading out over
   `blend_length` m, driven by the intelligent driver model at each fraction
   of `TARGET_SPEED` behind the nearest agent whose constant-velocity
   forecast lies in that lane ahead (IDM minimum gap 1 m, headway 1.5 s,
   a = 1.5, b = 3.0 m/s^2), `HORIZON` s long; PDM-Closed's 15 and 3 that
   brake to a stop (`SPEED_FRACTIONS`).
3. **Check**: each proposal is rolled out by the simulator's own tracker and
   bicycle model (`nsjax.sim.dynamics.track_horizon`, as if never replanned)
   against the constant-velocity forecasts of the agents, and scored with the
   PDM sub-scores of `nsjax.sim.metrics` on that forecast: at-fault contact
   (NC: 0 for a vehicle or vulnerable road user, 0.5 for a static object), the
   drivable area (DAC: every box corner within the map's lane centre lines
   grown by 2 m), progress along the route over the best proposal's (EP),
   time to collision within 1 s (TTC) and the comfort bounds on the tracked
   controls (C); score = NC * DAC * (5 TTC + 5 EP + 2 C) / 12.
4. The best proposal is driven (the first in `Proposals` order on a tie:
   the centre line, then the faster speed).

`score_proposals` is the check alone, so any proposals (a learned plan's)
can be scored beside the rule-based ones (`nsjax.sim.policies.CheckedPlanner`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import shapely

from nsjax import kbm, vocab
from nsjax.metrics.geometry import EGO_FORWARD_OFFSET, EGO_LENGTH, EGO_WIDTH, boxes_intersect
from nsjax.reasoning import facts as facts_lib
from nsjax.reasoning.scene import lane_centerline
from nsjax.sim import dynamics, frames, metrics, world

HORIZON = 4.0  # s, PDM-Closed's
STEPS = int(round(HORIZON / dynamics.SIM_DT))  # 10 Hz steps of a proposal
PLAN_POINTS = int(round(HORIZON / dynamics.PLAN_DT))  # 0.5 s points of a proposal
# nuScenes has no speed limits: 50 km/h, the urban limit of Singapore and of thickly settled Boston streets
TARGET_SPEED = 13.9  # m/s
# of TARGET_SPEED; 0: a stopping proposal (brakes at IDM_DECEL to a standstill: a stopped ego is never at
# fault, so crossing traffic the IDM does not follow can be let pass; PDM-Closed has no such row)
SPEED_FRACTIONS = (1.0, 0.8, 0.6, 0.4, 0.2, 0.0)
OFFSETS = (0.0, -1.0, 1.0)  # m, left +
# the ego's own offset from the lane centre fades into a proposal's over the distance it drives in this time
# (at least BLEND_MIN m): by distance, not time, so that a slow proposal never asks to move sideways on the spot
OFFSET_BLEND = 2.0  # s
# where proposals do not follow oncoming agents (`idm_proposals`' follow_oncoming, an evasion's), an agent coming
# towards the ego along the route faster than this leads none: braking keeps no gap to an oncoming car, and an
# evasion braking behind the car it swerves from does not swerve (elsewhere the IDM brakes for one in its lane
# as for a standing car: without it a car of the cross road coming round met a KBM plan in mini 6f83169d)
ONCOMING_SPEED = 0.5  # m/s
BLEND_MIN = 2.0  # m
IDM_MIN_GAP = 1.0  # m
IDM_HEADWAY = 1.5  # s
IDM_ACCEL = 1.5  # m/s^2
IDM_DECEL = 3.0  # m/s^2 (comfortable; the braking itself is bounded by the bicycle model's 6 m/s^2)
# A decided slower speed is carried out by a rollout that ends within DECIDED_SPEED_TOL of it, or, where it lies
# further below, that slows by at least SLOWING_DECEL on average over the horizon (IDM's a: half its b).
DECIDED_SPEED_TOL = 0.5  # m/s
SLOWING_DECEL = 1.5  # m/s^2
# m/s^3: a ramped proposal's free-road acceleration changes at most this fast (`idm_proposals`; a step from
# cruising to IDM_DECEL reads as 6 m/s^3 of jerk after the metric's filter, past nuPlan's 4.13)
IDM_JERK = 2.0
LANE_MARGIN = 0.3  # m beside the ego's width within which an agent is in a proposal's lane
ROUTE_LENGTH = TARGET_SPEED * HORIZON + 40.0  # m of route a proposal may need, agents ahead included
PROGRESS_TIE = 0.5  # m: proposals that all fail and stop within this of each other are equally cautious
TTC_TIMES = (0.3, 0.6, 1.0)  # s of constant-velocity projection (metrics.TTC_HORIZON = 1 s)
TTC_EVERY = 5  # check TTC at every 5th step (0.5 s)
STATIC = np.array([c in metrics.STATIC_CATEGORIES for c in vocab.CATEGORIES])


@dataclasses.dataclass
class Forecast:
    """The agents of one sample moved on at constant velocity, in the sample's ego frame.

    Attributes:
      boxes: (STEPS + 1, A, 5) (x, y, length, width, yaw) at 0, 0.1, ..., HORIZON s.
      velocity: (A, 2) m/s.
      static: (A,) bool, a barrier / cone / other (contact with it scores 0.5).
    """

    boxes: np.ndarray
    velocity: np.ndarray
    static: np.ndarray


def forecast(record: dict) -> Forecast:
    """Constant-velocity forecast of a sample record's valid agents."""
    valid = np.asarray(record["agents.valid"], bool)
    centre = np.asarray(record["agents.boxes.center"], np.float64)[valid]
    size = np.maximum(np.asarray(record["agents.boxes.size"], np.float64)[valid][:, :2], 0.1)
    yaw = np.asarray(record["agents.boxes.yaw"], np.float64)[valid]
    vel = np.asarray(record["agents.velocity"], np.float64)[valid]
    cat = np.clip(np.asarray(record["agents.category"], np.int64)[valid], 0, len(vocab.CATEGORIES) - 1)
    ok = np.isfinite(centre).all(-1) & np.isfinite(vel).all(-1) & np.isfinite(yaw) & np.isfinite(size).all(-1)
    centre, size, yaw, vel, cat = centre[ok], size[ok], yaw[ok], vel[ok], cat[ok]
    t = dynamics.SIM_DT * np.arange(STEPS + 1)[:, None, None]
    xy = centre[None] + vel[None] * t
    boxes = np.concatenate(
        [xy, np.broadcast_to(size, xy.shape), np.broadcast_to(yaw[None, :, None], xy.shape[:2] + (1,))], -1
    )
    return Forecast(boxes=boxes, velocity=vel, static=STATIC[cat])


def route(record: dict, previous: np.ndarray | None = None) -> np.ndarray:
    """(M, 2) the route's centre line in the record's ego frame, at least ROUTE_LENGTH m long: the lane centre
    line for the command; where the ego is on no lane of the sample's map (a junction without connectors), the
    `previous` step's route (global (M, 2)) from the ego's projection on; else straight ahead."""
    command = vocab.COMMANDS[int(np.asarray(record["command"]))]
    line = lane_centerline(
        np.asarray(record["map.points"]), np.asarray(record["map.valid"], bool), np.asarray(record["map.kind"]), command
    )
    if (line is None or len(line) < 2) and previous is not None:
        line = _ahead_of_ego(frames.to_local(previous, np.asarray(record["ego_pose"], np.float64)))
    if line is None or len(line) < 2:
        return np.array([[0.0, 0.0], [ROUTE_LENGTH, 0.0]])
    return facts_lib.extend_line(line, ROUTE_LENGTH)


def _ahead_of_ego(line: np.ndarray) -> np.ndarray | None:
    """The part of a centre line (M, 2) in the ego frame from the ego's projection on, every 2 m, if it passes
    within ROUTE_KEEP_DISTANCE m and heads within 60 deg of the ego there (else None: the ego left that route)."""
    s, d, theta = facts_lib.to_path_frame(_prepared(line), np.zeros((1, 2)))
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    end = float(seg.sum())
    if abs(d[0]) > ROUTE_KEEP_DISTANCE or abs(theta[0]) > np.pi / 3 or end - s[0] < 2.0:
        return None
    ahead = np.arange(max(s[0], 0.0), end, 2.0)
    return along(line, ahead, np.zeros_like(ahead))


# m in x and y of the ego frame where the map is known: the stores' crop (`data.map_range`, 40 m) less 2 m
MAP_KNOWN = 38.0
ROUTE_KEEP_DISTANCE = 4.0  # m: a kept route must pass this close to the ego (else it is not the ego's)
REAR_REACH = 20.0  # m: behind the ego the route runs straight back this far (agents behind get s < 0)


def _prepared(line: np.ndarray) -> tuple:
    return facts_lib.prepare_line(line, REAR_REACH)


def along(line: np.ndarray, s: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(..., 2) the points at arc length s and left offset d of the centre line (M, 2); past its end straight on."""
    seg = np.diff(line, axis=0)
    length = np.maximum(np.hypot(seg[:, 0], seg[:, 1]), 1e-9)
    cum = np.r_[0.0, np.cumsum(length)]
    j = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    u = seg[j] / length[j][..., None]
    base = line[j] + u * (s - cum[j])[..., None]
    normal = np.stack([-u[..., 1], u[..., 0]], axis=-1)
    return base + normal * d[..., None]


def idm_free(v, v0):
    """The free-road part (m/s^2) of the intelligent driver model's acceleration at speed v towards v0; the
    model's acceleration is `idm_free(v, v0) + idm_behind(v, gap, v_lead)` (`idm_proposals` ramps the first
    part alone)."""
    return IDM_ACCEL * (1.0 - (v / np.maximum(v0, 0.1)) ** 4)


def idm_behind(v, gap, v_lead):
    """The leader part (m/s^2, <= 0) of the intelligent driver model's acceleration at speed v behind a leader
    `gap` m ahead at v_lead (gap inf: a free road, 0)."""
    s_star = IDM_MIN_GAP + np.maximum(v * IDM_HEADWAY + v * (v - v_lead) / (2.0 * np.sqrt(IDM_ACCEL * IDM_DECEL)), 0.0)
    return -IDM_ACCEL * (s_star / np.maximum(gap, 0.1)) ** 2


def _agents_on_route(line: np.ndarray, fc: Forecast):
    """Path coordinates of the forecast agents: s, d (STEPS + 1, A) of their centres, their half extents along
    and across the route, and their speed along it (A,)."""
    n, a = fc.boxes.shape[:2]
    if a == 0:
        z = np.zeros((n, 0))
        return z, z, z, z, np.zeros(0)
    s, d, theta = facts_lib.to_path_frame(_prepared(line), fc.boxes[..., :2].reshape(-1, 2))
    s, d, theta = s.reshape(n, a), d.reshape(n, a), theta.reshape(n, a)
    rel = fc.boxes[..., 4] - theta
    c, sn = np.abs(np.cos(rel)), np.abs(np.sin(rel))
    half_s = 0.5 * (c * fc.boxes[..., 2] + sn * fc.boxes[..., 3])
    half_d = 0.5 * (sn * fc.boxes[..., 2] + c * fc.boxes[..., 3])
    v_along = fc.velocity[:, 0] * np.cos(theta[0]) + fc.velocity[:, 1] * np.sin(theta[0])
    return s, d, half_s, half_d, v_along


def idm_proposals(
    line: np.ndarray,
    fc: Forecast,
    speed: float,
    ego_offset: float,
    *,
    offsets=OFFSETS,
    targets=None,
    ramped_offsets=(),
    accel: float = 0.0,
    blend: float = OFFSET_BLEND,
    follow_oncoming: bool = True,
) -> np.ndarray:
    """(P, PLAN_POINTS, 2) proposals along `line`: every target speed (m/s; default SPEED_FRACTIONS x
    TARGET_SPEED) crossed with every lateral offset, in that order (offset-major), each IDM-driven behind
    the nearest forecast agent in its lane ahead; then every target at each of `ramped_offsets`, whose
    IDM's free-road part (speeding up or slowing to the target) starts from the ego's acceleration `accel`
    (m/s^2), changes at most at IDM_JERK and slows at IDM_DECEL at most (the leader's part brakes at once):
    a slow-down for a turn within nuPlan's comfort bounds (IDM's own (v / v0)^4 brakes from 9 to 4 m/s at
    37 m/s^2, cut only by the bicycle model's 6, from the first step). The ego's offset fades into each
    proposal's over `blend` s of driving (`blend_length`). Without `follow_oncoming` an agent coming towards
    the ego leads none (ONCOMING_SPEED)."""
    targets = np.asarray([f * TARGET_SPEED for f in SPEED_FRACTIONS] if targets is None else targets, np.float64)
    every = (*offsets, *ramped_offsets)
    v0 = np.tile(targets, len(every))  # (P,)
    off = np.repeat(np.asarray(every, np.float64), len(targets))
    ramp = np.arange(len(v0)) >= len(offsets) * len(targets)
    s_a, d_a, half_s, half_d, v_lead_all = _agents_on_route(line, fc)
    front = EGO_FORWARD_OFFSET + 0.5 * EGO_LENGTH
    # (STEPS + 1, A) an agent's lane band, rear and front along the route; only those that some proposal's
    # lane (between its offsets and the ego's own) meets ahead of the ego's front can lead one (the rest
    # never would: same proposals, fewer pairs)
    band, rear, head = half_d + 0.5 * EGO_WIDTH + LANE_MARGIN, s_a - half_s, s_a + half_s
    widest = max(np.abs(off).max(initial=0.0), abs(float(ego_offset)))
    lead = ((np.abs(d_a) - band < widest) & (head > front)).any(axis=0)
    if not follow_oncoming:
        lead &= v_lead_all >= -ONCOMING_SPEED
    band, rear, head, d_a, v_lead_all = band[:, lead], rear[:, lead], head[:, lead], d_a[:, lead], v_lead_all[lead]
    rows = np.arange(len(v0))
    s = np.zeros(len(v0))
    v = np.full(len(v0), max(float(speed), 0.0))
    dt = dynamics.SIM_DT
    a_prev = np.full(len(v0), np.clip(float(accel), -IDM_DECEL, IDM_ACCEL) if np.isfinite(accel) else 0.0)
    s_hist = [s.copy()]
    for k in range(STEPS):
        if lead.any():
            d_k = lateral(off, ego_offset, s, speed, blend)
            ahead = s[:, None] + front
            in_lane = np.abs(d_a[k][None] - d_k[:, None]) < band[k][None]  # (P, A)
            gap = np.where(in_lane & (head[k][None] > ahead), rear[k][None] - ahead, np.inf)
            j = np.argmin(gap, axis=1)
            g, vl = gap[rows, j], v_lead_all[j]
        else:
            g, vl = np.full(len(v0), np.inf), np.zeros(len(v0))
        free = idm_free(v, v0)
        free = np.where(
            ramp, np.clip(np.maximum(free, -IDM_DECEL), a_prev - IDM_JERK * dt, a_prev + IDM_JERK * dt), free
        )
        a_prev = free
        a = np.clip(free + idm_behind(v, g, np.maximum(vl, 0.0)), -kbm.MAX_ACCELERATION, IDM_ACCEL)
        a = np.where(v0 > 0.0, a, np.minimum(a, -IDM_DECEL))  # the stopping proposals
        v_new = np.maximum(v + a * dt, 0.0)
        s = s + 0.5 * (v + v_new) * dt
        v = v_new
        s_hist.append(s.copy())
    s_hist = np.stack(s_hist, axis=1)  # (P, STEPS + 1)
    idx = np.arange(1, PLAN_POINTS + 1) * dynamics.SUBSTEPS
    return along(line, s_hist[:, idx], lateral(off[:, None], ego_offset, s_hist[:, idx], speed, blend))


def blend_length(speed: float, blend: float = OFFSET_BLEND) -> float:
    """m over which a proposal leaves the ego's offset from the route for its own: `blend` s of driving."""
    return max(blend * float(speed), BLEND_MIN)


def lateral(offset, ego_offset: float, s, speed: float, blend: float = OFFSET_BLEND):
    """The left offset from the route at arc length s (m from the ego's projection) of a proposal at `offset`:
    the ego's own `ego_offset` fading linearly into it over `blend_length(speed, blend)`."""
    return offset + (ego_offset - offset) * np.maximum(0.0, 1.0 - np.asarray(s) / blend_length(speed, blend))


def ego_offset(line: np.ndarray) -> float:
    """The ego origin's signed offset from the centre line (m, left +)."""
    return float(facts_lib.to_path_frame(_prepared(line), np.zeros((1, 2)))[1][0])


def prepared_area(area):
    """The shapely geometry prepared for many point queries (None stays None)."""
    if area is not None:
        shapely.prepare(area)
    return area


def rollouts(speeds: np.ndarray, plans: np.ndarray, control: np.ndarray | None = None):
    """Every plan (N, PLAN_POINTS, 2) driven by the simulator's tracker for HORIZON s from its ego's speed and
    last control (N, 2) (a, delta), where its rate limits start (None or NaN: none applied yet):
    states (N, STEPS, 4), controls (N, STEPS, 2)."""
    control = np.full((len(plans), 2), np.nan) if control is None else control
    states, controls = dynamics.track_horizon(speeds, control, plans, substeps=STEPS)
    return np.asarray(states, np.float64), np.asarray(controls, np.float64)


def _contacts(ego_boxes: np.ndarray, moving: np.ndarray, fc: Forecast):
    """(P, STEPS, A) at-fault contacts of the ego boxes (P, STEPS, 5) with the forecast agents at 0.1 ... HORIZON s,
    judged as the metric does at each agent's first contact only: while the ego moves (`moving` (P, STEPS)),
    not with agents touching it already, not with those that reach it from behind (centre behind its rear)."""
    agents = fc.boxes[1:]  # (STEPS, A, 5)
    touch = boxes_intersect(ego_boxes[:, :, None], agents[None])
    start = boxes_intersect(np.array([EGO_FORWARD_OFFSET, 0.0, EGO_LENGTH, EGO_WIDTH, 0.0]), fc.boxes[0])  # (A,)
    yaw = ego_boxes[..., 4]
    rel = agents[None, :, :, :2] - ego_boxes[:, :, None, :2]
    lon = rel[..., 0] * np.cos(yaw)[..., None] + rel[..., 1] * np.sin(yaw)[..., None]
    touch &= ~start[None, None]
    first = touch & (np.cumsum(touch, axis=1) == 1)
    return first & (lon > -0.5 * EGO_LENGTH) & moving[..., None]


def comfortable(states: np.ndarray, controls: np.ndarray, speeds: np.ndarray) -> np.ndarray:
    """(N,) float: the metric's comfort (`nsjax.sim.metrics.comfort_extremes`) of rollouts (N, STEPS, 4) /
    (N, STEPS, 2) started at speeds (N,) from the origin (one filter call for all: its cost is per call)."""
    start = np.zeros((len(states), 1, 4))
    start[:, 0, 2] = speeds
    return metrics.within_comfort(metrics.comfort_extremes(np.concatenate([start, states], axis=1), controls)).astype(
        np.float64
    )


def score_proposals(states: np.ndarray, controls: np.ndarray, ctx: Context, comfort: np.ndarray | None = None) -> dict:
    """PDM sub-scores (P,) of the rollouts (P, STEPS, 4) / (P, STEPS, 2) in the sample's ego frame: NC, DAC,
    EP, TTC, C and the score (module docstring), the progress (m) and the time (s) of the first at-fault
    contact with a vehicle or vulnerable road user (inf: none); `comfort` (P,): C computed already
    (`comfortable`)."""
    P, line, area = len(states), ctx.line, ctx.area
    fc = within_reach(ctx.forecast, states)
    boxes = metrics.ego_boxes(states.reshape(-1, 4)).reshape(P, STEPS, 5)
    nc, first = np.ones(P), np.full(P, np.inf)
    if fc.boxes.shape[1]:
        contact = _contacts(boxes, states[..., 2] > metrics.STOPPED_SPEED, fc)  # (P, STEPS, A)
        hit = contact.any(axis=1)  # (P, A)
        nc = np.where((hit & ~fc.static[None]).any(1), 0.0, np.where((hit & fc.static[None]).any(1), 0.5, 1.0))
        at_fault = (contact & ~fc.static[None, None]).any(axis=2)  # (P, STEPS)
        first = np.where(at_fault.any(axis=1), (at_fault.argmax(axis=1) + 1) * dynamics.SIM_DT, np.inf)
    dac = np.ones(P)
    if area is not None:
        local = metrics.box_corners(boxes).reshape(-1, 2)
        corners = frames.to_global(local, ctx.pose)
        inside = shapely.contains_xy(area, corners[:, 0], corners[:, 1])
        # the map is known within a crop's reach of the ego: a corner beyond it is not judged (the scene's
        # area ends where the log's maps end, and a proposal faster than the log reaches past them)
        known = np.abs(local).max(axis=1) <= MAP_KNOWN
        dac = (inside | ~known).reshape(P, -1).all(axis=1).astype(np.float64)
    s_end = facts_lib.to_path_frame(_prepared(line), states[:, -1, :2])[0]
    best = float(np.max(np.where(nc * dac > 0, s_end, -np.inf))) if (nc * dac > 0).any() else float(s_end.max())
    ep = np.ones(P) if best < metrics.MIN_PROGRESS else np.clip(s_end / best, 0.0, 1.0)
    ttc = np.ones(P)
    if fc.boxes.shape[1]:
        ttc = _ttc_ok(states, boxes, fc).astype(np.float64)
    c = comfortable(states, controls, np.full(P, ctx.speed)) if comfort is None else comfort
    return {
        "progress_m": s_end,
        "first_contact_s": first,
        "no_at_fault_collision": nc,
        "drivable_area_compliance": dac,
        "ego_progress": ep,
        "time_to_collision": ttc,
        "comfort": c,
        "score": metrics.combined_score(nc, dac, ttc, ep, c),
    }


def within_reach(fc: Forecast, states: np.ndarray) -> Forecast:
    """The forecast without the agents that no rollout (P, STEPS, 4) can touch, nor its TTC projections: at
    every step the agent's centre lies farther from the ego's start than any rollout's box reaches, plus the
    agent's half diagonal and both projected TTC_TIMES moves (the sub-scores are the same; the box tests,
    the check's largest cost, run on fewer pairs)."""
    if not fc.boxes.shape[1]:
        return fc
    project = max(TTC_TIMES)
    ego_half = math.hypot(EGO_FORWARD_OFFSET + 0.5 * EGO_LENGTH, 0.5 * EGO_WIDTH)
    reach = float(np.hypot(states[..., 0], states[..., 1]).max()) + ego_half + float(states[..., 2].max()) * project
    half = 0.5 * np.hypot(fc.boxes[0, :, 2], fc.boxes[0, :, 3])  # (A,)
    moved = np.hypot(fc.velocity[:, 0], fc.velocity[:, 1]) * project
    near = (np.hypot(fc.boxes[..., 0], fc.boxes[..., 1]) - half - moved <= reach + 1.0).any(axis=0)  # 1 m spare
    if near.all():
        return fc
    return Forecast(boxes=fc.boxes[:, near], velocity=fc.velocity[near], static=fc.static[near])


def _ttc_ok(states: np.ndarray, boxes: np.ndarray, fc: Forecast) -> np.ndarray:
    """(P,) bool: at every TTC_EVERY-th step where the ego moves, its box and the agents moved on at constant
    velocity for TTC_TIMES s do not meet an agent ahead that it does not already touch."""
    k = np.arange(TTC_EVERY - 1, STEPS, TTC_EVERY)  # (K,) the checked steps, all at once
    now = fc.boxes[k + 1]  # (K, A, 5)
    ego = boxes[:, k]  # (P, K, 5)
    moving = states[:, k, 2] > metrics.STOPPED_SPEED  # (P, K)
    touching = boxes_intersect(ego[:, :, None], now[None])  # (P, K, A)
    heading = np.stack([np.cos(ego[..., 4]), np.sin(ego[..., 4])], -1)  # (P, K, 2)
    ahead = ((now[None, :, :, :2] - ego[:, :, None, :2]) * heading[:, :, None]).sum(-1) > 0
    tau = np.asarray(TTC_TIMES)[:, None, None, None]  # (T, 1, 1, 1)
    e = np.broadcast_to(ego, (len(TTC_TIMES),) + ego.shape).copy()  # (T, P, K, 5)
    e[..., :2] += heading * (states[:, k, 2:3] * tau)
    o = np.broadcast_to(now, (len(TTC_TIMES),) + now.shape).copy()  # (T, K, A, 5)
    o[..., :2] += fc.velocity * tau
    meet = boxes_intersect(e[:, :, :, None], o[:, None]) & ahead & ~touching  # (T, P, K, A)
    return ~(meet.any(axis=(0, 3)) & moving).any(axis=1)


def choose(scores: dict, *, stopping: bool = False, allowed: np.ndarray | None = None) -> int:
    """The best proposal: the highest score, the first one on a tie; where every score is 0, of those whose
    first at-fault contact comes latest (`first_contact_s`, none: the latest; absent: all alike), the first of
    those that make the least progress within PROGRESS_TIE (the most cautious: it meets what it cannot avoid
    latest and slowest, or not at fault; the first: a stop on the centre line before one shifted towards the
    kerb by a few cm less; latest: under a swerve from an oncoming car that the forecast drives on sideways
    across every proposal, the slowest is not the one that passes it, the widest is).
    `stopping` (a decision to stop): a tie goes to the least progress as well (below MIN_PROGRESS every
    proposal has EP 1, and a plan that creeps on would win it by coming first). `allowed` (P,) bool: the
    proposals to choose from (None or none allowed: all)."""
    allowed = np.ones(len(scores["score"]), bool) if allowed is None or not np.any(allowed) else allowed
    score = np.where(allowed, scores["score"], -1.0)
    best = score.max()
    if best > 0.0:
        if not stopping:
            return int(np.argmax(score))
        tied = np.flatnonzero(score >= best - 1e-9)
        return int(tied[np.argmin(scores["progress_m"][tied])])
    contact = np.asarray(scores.get("first_contact_s", np.full(len(allowed), np.inf)), np.float64)
    contact = np.where(allowed, contact, -np.inf)
    latest = allowed & (contact >= contact.max())
    progress = np.where(latest, scores["progress_m"], np.inf)
    return int(np.flatnonzero(progress <= progress.min() + PROGRESS_TIE)[0])


def not_speeding_up(states: np.ndarray, speed: float) -> np.ndarray:
    """(P,) bool: the rollouts (P, STEPS, 4) that stay no faster than the ego's speed now (or than standing,
    metrics.STOPPED_SPEED): the plans that can carry out a decided stop."""
    return states[:, :, 2].max(axis=1) <= max(speed, metrics.STOPPED_SPEED) + 1e-6


def slows_to(states: np.ndarray, speed: float, target: float) -> np.ndarray:
    """(P,) bool: the rollouts (P, STEPS, 4) that carry out a decided speed `target` below the ego's `speed` now:
    at the horizon's end no faster than it, or than SLOWING_DECEL of slowing allows, within DECIDED_SPEED_TOL."""
    cap = max(target, speed - SLOWING_DECEL * HORIZON)
    return states[:, -1, 2] <= cap + DECIDED_SPEED_TOL


def scene_key(record: dict) -> str:
    """The key of a sample's scene in a policy's per-scene memory (`CheckMemory`, the planner's decisions)."""
    return str(record.get("scene_token", ""))


class CheckMemory:
    """What a checking policy keeps per scene: the drivable area (`start`, called by the loop with its scenes:
    the map's lane polygons and centre lines, as the metric's; else the sample's own lane centre lines grown
    by 2 m) and the last route (global), kept through stretches where the ego is on no lane of the map."""

    def __init__(self):
        self.areas: dict = {}
        self.routes: dict = {}

    def start(self, scenes) -> None:
        self.areas = {s.scene_token: prepared_area(s.drivable) for s in scenes}
        self.routes = {}

    def area(self, record: dict):
        token = scene_key(record)
        if token in self.areas:
            return self.areas[token]
        return prepared_area(world.drivable_area([record]))

    def contexts(self, records) -> list:
        """The check's `Context` of every record, remembering each scene's route."""
        out = []
        for r in records:
            token = scene_key(r)
            c = context(r, self.area(r), self.routes.get(token), first=token not in self.routes)
            self.routes[token] = frames.to_global(c.line, c.pose)
            out.append(c)
        return out


class PDMClosed(CheckMemory):
    """The rule-based reference policy (`--policy pdm-closed`): module docstring."""

    name = "pdm-closed"

    def plan(self, records):
        contexts = self.contexts(records)
        props = [idm_proposals(c.line, c.forecast, c.speed, c.offset) for c in contexts]
        picks, _ = check(contexts, props)
        return plans_for(records, [p[i] for p, i in zip(props, picks)]), [None] * len(records)


@dataclasses.dataclass
class Context:
    """What the check needs of one sample: its route (M, 2), agent forecast, global drivable area (prepared
    shapely geometry or None), the ego's global pose (3,), speed, offset from the route and last control (2,)."""

    line: np.ndarray
    forecast: Forecast
    area: object
    pose: np.ndarray
    speed: float
    offset: float
    control: np.ndarray


def last_control(record: dict) -> np.ndarray:
    """(2,) the (a, delta) the simulated ego applied last, from the sample's ego status (the simulator writes its
    last control's acceleration and the yaw rate v tan(delta) / L it implies)."""
    v = float(record["ego_state.speed"])
    yaw_rate = float(record["ego_state.yaw_rate"])
    delta = math.atan(yaw_rate * kbm.WHEELBASE / v) if v > 0.1 else 0.0
    return np.array([float(record["ego_state.acceleration"]), delta])


def context(record: dict, area, previous_route: np.ndarray | None = None, *, first: bool = True) -> Context:
    """The check's view of one sample (`previous_route`: the scene's last route, global, see `route`; `first`:
    the scene's first replanning step, where the simulator has applied no control yet and its ego status is
    the log's)."""
    line = route(record, previous_route)
    return Context(
        line=line,
        forecast=forecast(record),
        area=area,
        pose=np.asarray(record["ego_pose"], np.float64),
        speed=max(float(record["ego_state.speed"]), 0.0),
        offset=ego_offset(line),
        control=np.full(2, np.nan) if first else last_control(record),
    )


def check(contexts: list, proposals: list, decided: list | None = None) -> tuple[list, list]:
    """(index of the chosen proposal, sub-scores) per sample: `proposals[i]` (P_i, PLAN_POINTS, 2) rolled out
    in one batched tracker call and scored against sample i's forecast; `decided[i]`: the speed (m/s) sample
    i's decision asks for, or None. A decided stop (0) chooses among the proposals that do not speed up
    (`choose` with `stopping`), a decided speed below the ego's among those that slow to it (`slows_to`)."""
    decided = [None] * len(contexts) if decided is None else decided
    sizes = [len(p) for p in proposals]
    speeds = np.concatenate([np.full(n, c.speed) for n, c in zip(sizes, contexts)])
    control = np.concatenate([np.broadcast_to(c.control, (n, 2)) for n, c in zip(sizes, contexts)])
    states, controls = rollouts(speeds, np.concatenate(proposals, axis=0), control)
    comfort = comfortable(states, controls, speeds)
    picks, scores, at = [], [], 0
    for n, c, target in zip(sizes, contexts, decided):
        sc = score_proposals(states[at : at + n], controls[at : at + n], c, comfort[at : at + n])
        # The decided speed conditions the choice: under a stop a plan that speeds up is left out (it would win on
        # comfort over the braking ones: a learned plan creeping on at +0.5 m/s^2 under emergency_stop, into
        # crossing traffic), under a slower speed one that keeps its speed (a learned plan at -0.2 m/s^2 under a
        # decided `slow` for a car pulling in, judged safe against the constant-velocity forecast, until the
        # emergency brake three steps later).
        stop, allowed = target == 0.0, None
        if stop:
            allowed = not_speeding_up(states[at : at + n], c.speed)
        elif target is not None and target < c.speed - DECIDED_SPEED_TOL:
            allowed = slows_to(states[at : at + n], c.speed, target)
        picks.append(choose(sc, stopping=stop, allowed=allowed))
        scores.append(sc)
        at += n
    return picks, scores


def extend_to(plan: np.ndarray, n: int) -> np.ndarray:
    """(n, 2) the plan (T, 2) cut to n points, or continued at its last step's velocity to n points."""
    if len(plan) >= n:
        return plan[:n]
    prev = plan[-2] if len(plan) >= 2 else np.zeros(2)
    return np.concatenate([plan, plan[-1] + (plan[-1] - prev) * np.arange(1, n - len(plan) + 1)[:, None]], axis=0)


def plans_for(records, chosen: list) -> np.ndarray:
    """(S, T, 2) the chosen proposals cut or continued to the records' plan length T (their future)."""
    T = records[0]["future.xy"].shape[0]
    return np.stack([extend_to(p, T) for p in chosen])
