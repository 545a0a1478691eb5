"""Synthetic driving scenes written as a nuScenes-format dataset.

The project's embedded default data: `generate(out_dir, num_scenes=, seed=)`
writes `out_dir/<version>/*.json` (the 13 tables `NuScenes` loads, plus
`splits.json`), `out_dir/maps/expansion/<location>.json` (a map-expansion
file `NuScenesMap` loads: nodes, lines, polygons, lanes, lane connectors
with arcline paths, dividers, drivable area, pedestrian crossings) and
`out_dir/can_bus/scene-XXXX_pose.json` (CAN bus `pose` messages), so the
devkit converter reads it exactly as it reads nuScenes. No sensor files are
written (the converter reads none).

World: each scene owns a four-way intersection of two 4-lane roads
(2 lanes per direction, 3.5 m wide, right-hand traffic, 50 km/h limit),
placed 1 km apart from the other scenes on one map. Scenario families
(`FAMILIES`, drawn in turn from the seed): free cruising, car following
with a braking lead, a stopped vehicle to pass by a lane change, a
half-parked vehicle to nudge around, a pedestrian crossing at a crosswalk,
a cut-in from the next lane, left and right turns at the intersection
(yielding to oncoming traffic), and a sudden obstacle that needs an
emergency stop. Vehicles (ego included) drive along lane paths with the
Intelligent Driver Model against whatever occupies their corridor; the
ego expert also slows for curvature (lateral acceleration <= 2.5 m/s^2),
keeps the speed limit, yields to pedestrians on crosswalks and to oncoming
traffic when turning left, changes lane or nudges only with a clear gap,
and never exceeds |a| <= 8 m/s^2. Simulation at 10 Hz, keyframes every
5th step (2 Hz), like nuScenes. Everything is deterministic from `seed`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pathlib

import numpy as np

from nsjax import io
from nsjax.data import geometry

FAMILIES = ("cruise", "follow_brake", "stopped_lane_change", "stopped_nudge", "pedestrian_crossing", "cut_in",
            "turn_left", "turn_right", "emergency_obstacle")  # fmt: skip
LOCATION = "singapore-onenorth"  # the devkit accepts only the four nuScenes map names
VERSION = "v1.0-synthetic"
GENERATOR_FILE = "generator.json"  # completion marker with the generate() parameters

SIM_DT = 0.1  # s per simulation step (10 Hz)
KEYFRAME_EVERY = 5  # steps between keyframes (2 Hz)
LANE_WIDTH = 3.5  # m
ARM = 250.0  # m, length of each road arm from the intersection centre
BOX = 12.0  # m, half-size of the intersection box (stop lines at +-BOX)
ROAD_HALF = 2 * LANE_WIDTH  # m, half-width of a road (2 lanes per direction)
SIDEWALK = ROAD_HALF + 2.5  # m from the road centre to the sidewalk's first walking strip
SCENE_SPACING = 1000.0  # m between scene origins on the shared map
SPEED_LIMIT = 13.9  # m/s (50 km/h)
A_MAX = 2.0  # m/s^2, IDM acceleration
B_COMFORT = 3.0  # m/s^2, IDM comfortable deceleration
A_EMERGENCY = 8.0  # m/s^2, hardest braking allowed (tyre limit)
A_LAT_MAX = 2.5  # m/s^2, ego lateral acceleration budget in curves
HEADWAY = 1.5  # s, IDM time headway
GAP_ACCEPT = 4.5  # s, smallest time gap to oncoming traffic the ego accepts for a left turn
MIN_GAP = 2.5  # m, IDM standstill gap
LIDAR_RANGE = 70.0  # m, boxes farther than this get no lidar points
LIDAR_TRANSLATION = [0.943713, 0.0, 1.84023]  # m, LIDAR_TOP in the ego frame (as nuScenes)
LIDAR_YAW = -math.pi / 2  # LIDAR_TOP x points right, y forward

EGO_SIZE = (4.084, 1.85)  # m (length, width)
CAR_SIZES = ((4.6, 1.9, 1.6), (4.2, 1.8, 1.5), (5.2, 2.0, 1.9), (9.0, 2.5, 3.2))  # (l, w, h) m
PED_SIZE = (0.6, 0.7, 1.75)
CATEGORY_NAMES = ("vehicle.car", "vehicle.truck", "human.pedestrian.adult", "movable_object.trafficcone",
                  "movable_object.barrier", "movable_object.debris", "vehicle.bicycle")  # fmt: skip


def _token(*parts) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


# ----------------------------------------------------------------------------- paths


@dataclasses.dataclass
class Path:
    """A dense polyline with arc length, heading and curvature (local scene frame)."""

    xy: np.ndarray  # (M, 2) m
    s: np.ndarray  # (M,) m
    yaw: np.ndarray  # (M,) rad
    kappa: np.ndarray  # (M,) 1/m

    @classmethod
    def from_points(cls, xy) -> "Path":
        xy = np.asarray(xy, np.float64)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
        xy = xy[keep]
        s = geometry.polyline_lengths(xy)
        d = np.gradient(xy, axis=0)
        yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        kappa = np.gradient(yaw) / np.maximum(np.gradient(s), 1e-6)
        return cls(xy, s, yaw, kappa)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose(self, s, d=0.0):
        """(x, y, yaw) at arc length s with lateral offset d (+left)."""
        s = float(np.clip(s, 0.0, self.length))
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        yaw = float(np.interp(s, self.s, self.yaw))
        return x - math.sin(yaw) * d, y + math.cos(yaw) * d, yaw

    def project(self, points, s_lo: float = -np.inf, s_hi: float = np.inf):
        """(s, d) of (n, 2) points (nearest vertex within [s_lo, s_hi]; d +left)."""
        points = np.asarray(points, np.float64).reshape(-1, 2)
        lo, hi = np.searchsorted(self.s, [s_lo, s_hi])
        lo, hi = min(lo, len(self.s) - 1), max(hi, min(lo, len(self.s) - 1) + 1)
        j = lo + np.argmin(((points[:, None] - self.xy[None, lo:hi]) ** 2).sum(-1), axis=1)
        rel = points - self.xy[j]
        c, sn = np.cos(self.yaw[j]), np.sin(self.yaw[j])
        return self.s[j] + rel[:, 0] * c + rel[:, 1] * sn, -rel[:, 0] * sn + rel[:, 1] * c


def _line(a, b, step=1.0):
    n = max(2, int(np.ceil(np.hypot(b[0] - a[0], b[1] - a[1]) / step)) + 1)
    return np.stack([np.linspace(a[0], b[0], n), np.linspace(a[1], b[1], n)], -1)


def _arc(center, r, a0, a1, step=0.5):
    n = max(3, int(np.ceil(abs(a1 - a0) * r / step)) + 1)
    a = np.linspace(a0, a1, n)
    return np.stack([center[0] + r * np.cos(a), center[1] + r * np.sin(a)], -1)


def _rot(points, k):
    """Rotate (n, 2) points by k quarter turns counter-clockwise about the intersection centre."""
    c, s = round(math.cos(k * math.pi / 2)), round(math.sin(k * math.pi / 2))
    p = np.asarray(points, np.float64)
    return np.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]], -1)


# Lane offsets of the eastbound approach (heading +x): inner and outer lane centres.
INNER = -0.5 * LANE_WIDTH
OUTER = -1.5 * LANE_WIDTH
R_LEFT = BOX - INNER  # m, left-turn radius from the inner lane to the inner exit lane
R_RIGHT = BOX + OUTER  # m, right-turn radius from the outer lane to the outer exit lane


def approach_geometry():
    """Eastbound (rotation 0) lane pieces; other approaches are quarter-turn rotations of these."""
    pieces = {}
    for name, y in (("inner", INNER), ("outer", OUTER)):
        pieces[f"in_{name}"] = _line((-ARM, y), (-BOX, y))
        pieces[f"out_{name}"] = _line((BOX, y), (ARM, y))
        pieces[f"straight_{name}"] = _line((-BOX, y), (BOX, y))
    pieces["left"] = _arc((-BOX, INNER + R_LEFT), R_LEFT, -math.pi / 2, 0.0)
    pieces["right"] = _arc((-BOX, OUTER - R_RIGHT), R_RIGHT, math.pi / 2, 0.0)
    return pieces


def route(kind: str, lane: str) -> Path:
    """Ego-like route entering from the west: straight (lane inner/outer), left or right."""
    g = approach_geometry()
    if kind == "straight":
        pts = [g[f"in_{lane}"], g[f"straight_{lane}"], g[f"out_{lane}"]]
    elif kind == "left":  # exit northbound inner lane = rotation 1 of the eastbound exit
        pts = [g["in_inner"], g["left"], _rot(g["out_inner"], 1)]
    elif kind == "right":  # exit southbound outer lane = rotation 3
        pts = [g["in_outer"], g["right"], _rot(g["out_outer"], 3)]
    else:
        raise ValueError(f"unknown route kind {kind!r}")
    return Path.from_points(np.concatenate(pts))


def lane_path(rotation: int, lane: str, through: bool = True) -> Path:
    """Straight path of one approach (rotation k quarter turns from eastbound)."""
    g = approach_geometry()
    pts = [g[f"in_{lane}"], g[f"straight_{lane}"], g[f"out_{lane}"]] if through else [g[f"in_{lane}"]]
    return Path.from_points(_rot(np.concatenate(pts), rotation))


# ----------------------------------------------------------------------------- actors


@dataclasses.dataclass
class Actor:
    """One simulated object. Vehicles move along `path` (s, v, lateral offset d)."""

    kind: str  # "ego" | "vehicle" | "pedestrian" | "static"
    category: str
    size: tuple  # (length, width, height) m
    path: Path | None = None
    s: float = 0.0
    v: float = 0.0
    v0: float = SPEED_LIMIT
    d: float = 0.0
    xy: np.ndarray | None = None  # pedestrians / statics: current position
    yaw: float = 0.0
    vel: np.ndarray | None = None  # pedestrians: walking velocity (m/s)
    appear: float = 0.0  # s, first time the object exists
    walk_from: float = 0.0  # s, pedestrians start walking then
    walk_until: float = 1e9  # s
    brake: tuple | None = None  # (t_start, decel m/s^2, duration s)
    lane_shift: tuple | None = None  # (t_start, duration s, delta m): cut-in
    dyaw: float = 0.0  # rad, heading relative to the path from lateral motion
    history: list = dataclasses.field(default_factory=list)  # per step: (x, y, yaw, v, a, yaw_rate) or None

    def position(self):
        if self.path is not None:
            x, y, yaw = self.path.pose(self.s, self.d)
            return np.array([x, y]), float(geometry.wrap_angle(yaw + self.dyaw))
        return self.xy, self.yaw


def _spaced(values, gap: float) -> list:
    """Sorted values with those closer than `gap` to the previous kept one dropped."""
    out = []
    for v in values:
        if not out or v - out[-1] >= gap:
            out.append(float(v))
    return out


def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def idm_accel(v, v0, gap, dv):
    """IDM acceleration (m/s^2) for speed v, desired v0, gap (m, inf if free) and closing speed dv."""
    s_star = MIN_GAP + max(0.0, v * HEADWAY + v * dv / (2 * math.sqrt(A_MAX * B_COMFORT)))
    free = 1.0 - (max(v, 0.0) / max(v0, 0.1)) ** 4
    inter = (s_star / max(gap, 0.1)) ** 2 if np.isfinite(gap) else 0.0
    return float(np.clip(A_MAX * (free - inter), -A_EMERGENCY, A_MAX))


# ----------------------------------------------------------------------------- scene simulation


class Scene:
    """One scenario: actors, crosswalks, and the ego expert's logic."""

    def __init__(self, family: str, rng: np.random.Generator, seconds: float):
        self.family, self.rng, self.seconds = family, rng, seconds
        self.t = 0.0
        self.actors: list[Actor] = []
        self.crosswalks = [(_rot(np.array([[-BOX - 4.5, -ROAD_HALF], [-BOX - 0.5, ROAD_HALF]]), k)) for k in range(4)]
        self.ego_offset = None  # (s_start, ramp m, delta m, s_end or None): lane change / nudge profile
        self._setup()

    # --- set-up of each family -------------------------------------------------
    def _car(self, path, s, v, **kw):
        l, w, h = CAR_SIZES[int(self.rng.integers(len(CAR_SIZES)))]
        cat = "vehicle.truck" if l > 8 else "vehicle.car"
        a = Actor("vehicle", cat, (l, w, h), path=path, s=s, v=v, v0=kw.pop("v0", SPEED_LIMIT * self.rng.uniform(0.8, 1.0)), **kw)
        self.actors.append(a)
        return a

    def _static(self, category, size, xy, yaw=0.0, appear=0.0):
        a = Actor("static", category, size, xy=np.asarray(xy, np.float64), yaw=yaw, appear=appear)
        self.actors.append(a)
        return a

    def _setup(self):
        r, fam = self.rng, self.family
        kind = {"turn_left": "left", "turn_right": "right"}.get(fam, "straight")
        if fam in ("stopped_lane_change", "cut_in", "turn_right", "stopped_nudge"):
            lane = "outer"  # the event needs the outer lane (a free lane to the left, the shoulder, the right turn)
        elif kind == "left":
            lane = "inner"
        else:
            lane = str(r.choice(["inner", "outer"]))
        self.route = route(kind, lane)
        v_init = r.uniform(7.0, 12.0)
        t_event = r.uniform(0.3, 0.5) * self.seconds  # s, when the family's event should meet the ego
        if kind == "straight":
            s0 = r.uniform(10.0, 40.0)
        else:  # reach the intersection around t_event
            s0 = max(5.0, ARM - BOX - v_init * t_event)
        self.ego = Actor("ego", "ego", (*EGO_SIZE, 1.6), path=self.route, s=s0, v=v_init, v0=SPEED_LIMIT)
        self.actors.append(self.ego)
        s_event = s0 + v_init * t_event
        other_lane = "inner" if lane == "outer" else "outer"
        ego_lane_path = lane_path(0, lane)
        # Background: oncoming traffic, queues on the cross road, sidewalk pedestrians, parked cars.
        bike_s = r.uniform(0, ARM) if r.random() < 0.5 else None  # an oncoming cyclist near the kerb
        for ln in ("inner", "outer"):
            p = lane_path(2, ln)
            n_oncoming = 0 if fam == "turn_left" else int(r.integers(1, 4))  # turn_left places its own
            for s in _spaced(np.sort(r.uniform(0, ARM * 2 - 20, size=n_oncoming)), 15.0):
                if ln == "outer" and bike_s is not None and abs(s - bike_s) < 15.0:
                    continue
                self._car(p, s, r.uniform(6, 12))
        if bike_s is not None:
            self.actors.append(Actor("vehicle", "vehicle.bicycle", (1.8, 0.6, 1.7), path=lane_path(2, "outer"), s=bike_s, v=4.0,
                                     v0=r.uniform(3.5, 5.5), d=-1.0))  # fmt: skip
        for rot in (1, 3):
            for ln in ("inner", "outer"):
                p = lane_path(rot, ln, through=False)
                back = 2.0  # m behind the stop line: waiting at a red light, queued
                for _ in range(int(r.integers(0, 3))):
                    car = self._car(p, 0.0, 0.0, v0=0.0)
                    car.s = p.length - back - car.size[0] / 2
                    back += car.size[0] + 2.0
        for q in range(int(r.integers(2, 5))):  # each walker keeps its own strip of the sidewalk
            side = r.choice([-1.0, 1.0])
            x0 = r.uniform(-ARM, ARM * 0.3)
            v = r.uniform(0.8, 1.5) * r.choice([-1.0, 1.0])
            self.actors.append(Actor("pedestrian", "human.pedestrian.adult", PED_SIZE, xy=np.array([x0, side * (SIDEWALK + 0.8 * q)]),
                                     yaw=0.0 if v > 0 else math.pi, vel=np.array([v, 0.0])))  # fmt: skip
        for x0 in _spaced(np.sort(r.uniform(-ARM + 10, -BOX - 30, size=int(r.integers(0, 3)))), 8.0):
            self._static("vehicle.car", CAR_SIZES[0], (x0, ROAD_HALF + 1.1))  # parked at the far kerb
        if fam in ("cruise", "turn_left", "turn_right"):
            if r.random() < 0.6 and kind == "straight":
                self._car(ego_lane_path, s0 + r.uniform(40, 80), v_init, v0=SPEED_LIMIT * 0.95)
            if fam == "turn_left":  # oncoming traffic the ego must yield to
                v = r.uniform(8, 12)  # reaches the intersection 1-3 s before the ego: the ego may have to wait
                self._car(lane_path(2, "inner"), ARM - BOX - v * max(0.5, t_event - r.uniform(1.0, 3.0)), v, v0=v)
        elif fam == "follow_brake":
            lead = self._car(ego_lane_path, s0 + r.uniform(18, 30), v_init, v0=v_init)
            lead.brake = (max(1.0, t_event + r.uniform(-2.0, 1.0)), r.uniform(3.0, 6.0), r.uniform(1.5, 3.5))  # (start s, m/s^2, s)
        elif fam in ("stopped_lane_change", "stopped_nudge"):
            l, w, h = CAR_SIZES[0]
            if fam == "stopped_lane_change":
                y = OUTER
            else:  # half on the shoulder, protruding ~1 m into the ego lane
                y = -ROAD_HALF - w / 2 + 1.0
            x = -ARM + s_event
            self._static("vehicle.car", (l, w, h), (x, y))
            self._static("movable_object.trafficcone", (0.4, 0.4, 0.8), (x - l / 2 - 6.0, y))
            if r.random() < 0.5:  # traffic in the target lane, passing before the ego arrives
                self._car(lane_path(0, other_lane), s0 + r.uniform(15, 35), v_init + 1.5)
        elif fam == "pedestrian_crossing":
            xc = -ARM + s_event + 15.0  # mid-block crosswalk
            self.crosswalks.append(np.array([[xc - 2.0, -ROAD_HALF], [xc + 2.0, ROAD_HALF]]))
            v = r.uniform(1.0, 1.6)
            t_walk = max(0.0, t_event - 4.0)
            # Kerb to kerb, 1 m beyond each road edge and clear of the sidewalk strips.
            self.actors.append(Actor("pedestrian", "human.pedestrian.adult", PED_SIZE, xy=np.array([xc, -ROAD_HALF - 1.0]),
                                     yaw=math.pi / 2, vel=np.array([0.0, v]), walk_from=t_walk,
                                     walk_until=t_walk + (2 * ROAD_HALF + 2.0) / v))  # fmt: skip
        elif fam == "cut_in":
            c = self._car(lane_path(0, other_lane), s0 + r.uniform(6, 14), v_init + r.uniform(1, 3), v0=SPEED_LIMIT)
            c.lane_shift = (r.uniform(2.0, 6.0), r.uniform(2.0, 3.5), OUTER - INNER)
        elif fam == "emergency_obstacle":
            self.obstacle_time = t_event
        self.emergency_pending = fam == "emergency_obstacle"

    # --- ego expert -----------------------------------------------------------
    def _ego_offset(self, s):
        if self.ego_offset is None:
            return 0.0
        s1, ramp, delta, s_end = self.ego_offset
        up = _smooth((s - s1) / ramp)
        down = 0.0 if s_end is None else _smooth((s - s_end) / ramp)
        return delta * (up - down)

    def _present(self):
        """Current (objects, xy (n, 2), yaw (n,), v (n,)) of every object that exists now."""
        objs = [o for o in self.actors if o.history and o.history[-1] is not None]
        h = np.array([o.history[-1][:4] for o in objs]).reshape(-1, 4)
        return objs, h[:, :2], h[:, 2], h[:, 3]

    def _corridor_gap(self, me: Actor, path: Path, offset_fn, present):
        """Gap (m) and speed of the nearest object ahead in me's corridor along `path`."""
        objs, xy, yaw, v = present
        if not objs:
            return math.inf, 0.0
        s_o, d_o = path.project(xy, me.s - 5.0, me.s + 125.0)
        best, best_v = math.inf, 0.0
        for q, o in enumerate(objs):
            ahead = s_o[q] - me.s
            if o is me or ahead <= 0 or ahead > 120:
                continue
            if abs(d_o[q] - offset_fn(s_o[q])) > me.size[1] / 2 + o.size[1] / 2 + 0.4:
                continue
            gap = ahead - me.size[0] / 2 - o.size[0] / 2
            if gap < best:
                best, best_v = gap, v[q] * math.cos(yaw[q] - float(np.interp(s_o[q], path.s, path.yaw)))
        return best, best_v

    def _ego_v0(self):
        """Desired speed: the limit, and no faster than can brake comfortably to each curve's speed ahead."""
        p, s = self.route, self.ego.s
        ahead = (p.s >= s) & (p.s <= s + 80.0)
        # Aim 10 % under the curve speed and plan with 60 % of the comfortable deceleration: IDM lags its v0.
        v_curve = 0.9 * np.sqrt(A_LAT_MAX / np.maximum(np.abs(p.kappa[ahead]), 1e-4))
        v_ok = np.sqrt(v_curve**2 + 2.0 * 0.6 * B_COMFORT * np.maximum(p.s[ahead] - s - self.ego.size[0] / 2, 0.0))
        return float(min(SPEED_LIMIT, v_ok.min() if ahead.any() else SPEED_LIMIT))

    def _occupied_crosswalks(self):
        """(bounds, pedestrians on it) for each crosswalk with someone on it now (computed once per step)."""
        peds = [o for o in self.actors if o.kind == "pedestrian" and o.history and o.history[-1] is not None]
        out = []
        for cw in self.crosswalks:
            (x0, y0), (x1, y1) = cw.min(0), cw.max(0)
            on = [o for o in peds if x0 - 1 <= o.history[-1][0] <= x1 + 1 and y0 - 1.5 <= o.history[-1][1] <= y1 + 1.5]
            if on:
                out.append(((x0, y0, x1, y1), on))
        return out

    def _crosswalk_stops(self, me: Actor, path: Path) -> list[float]:
        """Arc lengths (along `path`) where `me` must stop for a pedestrian on a crosswalk ahead."""
        stops = []
        for (x0, y0, x1, y1), peds in self._occupied:
            corners = np.array([[x0, y0], [x1, y1], [x0, y1], [x1, y0]])
            sc, dc = path.project(corners, me.s - 10.0, me.s + 150.0)
            if (np.abs(dc) > 12).all():
                continue  # a crosswalk of another road
            s_near = float(sc.min())
            if s_near - me.s < me.size[0] / 2:
                continue  # already on or past it
            for o in peds:
                so, do = path.project([o.history[-1][:2]], me.s - 10.0, me.s + 150.0)
                heading = float(np.interp(so[0], path.s, path.yaw))
                walking_left = o.vel is not None and (o.vel @ np.array([-math.sin(heading), math.cos(heading)])) > 0
                # Yield until the pedestrian is 3 m past our lane, in its walking direction.
                past = (do[0] - me.d > 3.0) if walking_left else (do[0] - me.d < -3.0)
                if not past:
                    stops.append(s_near - 1.0)
        return stops

    def _stop_points(self):
        """Arc lengths where the ego must stop: crosswalks with a pedestrian, left-turn yield line."""
        ego = self.ego
        stops = self._crosswalk_stops(ego, self.route)
        if self.family == "turn_left":
            s_line = ARM - BOX
            if ego.s < s_line - 0.5:
                for o in self.actors:
                    if o.kind == "vehicle" and o.path is not None and o.v > 0.5 and abs(o.path.xy[0, 0] - ARM) < 1:
                        if not o.history or o.history[-1] is None:
                            continue
                        x = o.history[-1][0]
                        in_box = -BOX - 2.0 < x <= BOX
                        t_arrive = (x - BOX) / max(o.v, 0.1)
                        if in_box or (x > BOX and t_arrive < GAP_ACCEPT):  # gap too short to turn across
                            stops.append(s_line)
        return stops

    def _plan_passing(self):
        """Start a lane change / nudge around a stopped vehicle in the ego lane when the gap is clear."""
        if self.ego_offset is not None or self.family not in ("stopped_lane_change", "stopped_nudge"):
            return
        ego = self.ego
        for o in self.actors:
            if o.kind != "static" or o.category != "vehicle.car":
                continue
            s_o, d_o = self.route.project(o.xy[None])
            ahead = float(s_o[0]) - ego.s
            if not (0 < ahead < max(60.0, 4.0 * ego.v + 15)):
                continue
            if abs(float(d_o[0])) > ego.size[1] / 2 + o.size[1] / 2:
                continue
            nudge = self.family == "stopped_nudge"
            delta = 1.6 if nudge else (INNER - OUTER)
            # Gap check in the target corridor.
            for a in self.actors:
                if a.kind == "vehicle" and a.history and a.history[-1] is not None:
                    sa, da = self.route.project([a.history[-1][:2]])
                    ds = float(sa[0]) - ego.s
                    # Blocked by a vehicle beside us, or one ahead in the target lane that is slower than us.
                    if abs(float(da[0]) - delta) < 2.5 and (-20.0 < ds < 10.0 or (10.0 <= ds < 35.0 and a.v < ego.v)):
                        return
            # Ramp length for the speed limit, so the lateral acceleration stays < A_LAT_MAX even if the ego speeds up.
            ramp = 2.2 * SPEED_LIMIT if nudge else 3.0 * SPEED_LIMIT
            s1 = ego.s + max(0.0, ahead - ramp - 8.0)
            s_end = float(s_o[0]) + o.size[0] / 2 + 4.0 if nudge else None
            self.ego_offset = (s1, ramp, delta, s_end)
            return

    # --- stepping -------------------------------------------------------------
    def _record(self):
        for a in self.actors:
            if self.t + 1e-9 < a.appear or (a.path is not None and a.s >= a.path.length - 0.5 and a.kind != "ego"):
                a.history.append(None)  # not yet there, or driven off the end of its road
                continue
            xy, yaw = a.position()
            prev = next((h for h in reversed(a.history) if h is not None), None)
            v = a.v if a.path is not None else (float(np.linalg.norm(a.vel)) if a.vel is not None and a.walk_from <= self.t < a.walk_until else 0.0)
            acc = 0.0 if prev is None else (v - prev[3]) / SIM_DT
            yr = 0.0 if prev is None else float(geometry.wrap_angle(yaw - prev[2])) / SIM_DT
            a.history.append((float(xy[0]), float(xy[1]), float(yaw), float(v), float(acc), yr))

    def _spawn_obstacle(self):
        ego = self.ego
        dist = ego.v * self.rng.uniform(1.1, 1.6) + 6.0 + ego.size[0] / 2
        x, y, yaw = self.route.pose(ego.s + dist, 0.0)
        choice = self.rng.integers(3)
        cat, size = [("movable_object.debris", (1.2, 1.0, 0.5)), ("movable_object.barrier", (0.6, 2.0, 1.0)),
                     ("human.pedestrian.adult", PED_SIZE)][int(choice)]  # fmt: skip
        a = Actor("static", cat, size, xy=np.array([x, y]), yaw=yaw, appear=self.t)
        self.actors.append(a)
        a.history = [None] * len(self.ego.history)

    def step(self):
        dt, t = SIM_DT, self.t
        ego = self.ego
        if self.emergency_pending and t >= self.obstacle_time:
            self._spawn_obstacle()
            self.emergency_pending = False
        self._plan_passing()
        # Ego longitudinal: IDM against the corridor leader and virtual stop points.
        present = self._present()
        self._occupied = self._occupied_crosswalks()
        gap, v_lead = self._corridor_gap(ego, self.route, self._ego_offset, present)
        for s_stop in self._stop_points():
            g = s_stop - ego.s - ego.size[0] / 2
            if g < gap:
                gap, v_lead = g, 0.0
        acc = {}
        acc[id(ego)] = idm_accel(ego.v, self._ego_v0(), gap, ego.v - v_lead)
        for a in self.actors:
            if a.kind != "vehicle" or t < a.appear:
                continue
            if a.v0 <= 0.0:  # parked / waiting at a red light
                continue
            if a.brake is not None and a.brake[0] <= t < a.brake[0] + a.brake[2]:
                acc[id(a)] = -a.brake[1]
                continue
            off = (lambda s, a=a: a.d)
            g, vl = self._corridor_gap(a, a.path, off, present)
            for s_stop in self._crosswalk_stops(a, a.path):  # every driver yields at crosswalks
                if s_stop - a.s - a.size[0] / 2 < g:
                    g, vl = s_stop - a.s - a.size[0] / 2, 0.0
            acc[id(a)] = idm_accel(a.v, a.v0, g, a.v - vl)
        for a in self.actors:
            s_old, d_old = a.s, a.d
            if id(a) in acc:
                a.v = max(0.0, a.v + acc[id(a)] * dt)
                a.s += a.v * dt
            if a.lane_shift is not None:
                t0, dur, delta = a.lane_shift
                a.d = delta * float(_smooth((t - t0) / dur))
            if a is ego:
                a.d = self._ego_offset(a.s)
            if a.path is not None and a.s - s_old > 1e-3:  # heading follows lateral motion too
                a.dyaw = math.atan2(a.d - d_old, a.s - s_old)
            if a.kind == "pedestrian" and a.walk_from <= t < a.walk_until:
                a.xy = a.xy + a.vel * dt
        self.t = round(t + dt, 6)
        self._record()

    def run(self) -> int:
        n = int(round(self.seconds / SIM_DT)) + 1
        self._record()
        for _ in range(n - 1):
            self.step()
        return n


# ----------------------------------------------------------------------------- nuScenes writer


class _MapWriter:
    """Accumulates map-expansion records (nodes, lines, polygons and layers)."""

    def __init__(self):
        self.layers = {k: [] for k in ("polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane",
                                        "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider",
                                        "lane_divider", "traffic_light", "lane_connector")}  # fmt: skip
        self.arcline = {}
        self.connectivity = {}

    def _nodes(self, pts, key):
        toks = []
        for i, (x, y) in enumerate(np.asarray(pts, np.float64)):
            tok = _token(key, "node", i)
            self.layers["node"].append({"token": tok, "x": float(x), "y": float(y)})
            toks.append(tok)
        return toks

    def polygon(self, pts, key) -> str:
        tok = _token(key, "polygon")
        self.layers["polygon"].append({"token": tok, "exterior_node_tokens": self._nodes(pts, key), "holes": []})
        return tok

    def line(self, pts, key) -> str:
        tok = _token(key, "line")
        self.layers["line"].append({"token": tok, "node_tokens": self._nodes(pts, key)})
        return tok

    def to_json(self, canvas) -> dict:
        out = {"version": "1.3", "canvas_edge": list(canvas), "arcline_path_3": self.arcline, "connectivity": self.connectivity}
        out.update(self.layers)
        return out


def _rect(x0, y0, x1, y1):
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def _arcline_straight(a, b):
    yaw = math.atan2(b[1] - a[1], b[0] - a[0])
    return {"start_pose": [a[0], a[1], yaw], "end_pose": [b[0], b[1], yaw], "shape": "LSL", "radius": 999.0,
            "segment_length": [0.0, float(math.hypot(b[0] - a[0], b[1] - a[1])), 0.0]}  # fmt: skip


def _arcline_turn(pts, left: bool, r: float):
    d0, d1 = pts[1] - pts[0], pts[-1] - pts[-2]
    y0, y1 = math.atan2(d0[1], d0[0]), math.atan2(d1[1], d1[0])
    return {"start_pose": [float(pts[0][0]), float(pts[0][1]), y0], "end_pose": [float(pts[-1][0]), float(pts[-1][1]), y1],
            "shape": "LSL" if left else "RSR", "radius": float(r), "segment_length": [r * math.pi / 2, 0.0, 0.0]}  # fmt: skip


def write_scene_map(mw: _MapWriter, origin, key, crosswalks) -> None:
    """Lanes, connectors, dividers, drivable area and crossings of one scene's intersection."""
    ox, oy = origin
    sh = lambda p: np.asarray(p, np.float64) + np.array([ox, oy])
    g = approach_geometry()
    area = []
    area.append(mw.polygon(sh(_rect(-ARM, -ROAD_HALF, ARM, ROAD_HALF)), (key, "da", 0)))
    area.append(mw.polygon(sh(_rect(-ROAD_HALF, -ARM, ROAD_HALF, ARM)), (key, "da", 1)))
    area.append(mw.polygon(sh(_rect(-BOX, -BOX, BOX, BOX)), (key, "da", 2)))
    mw.layers["drivable_area"].append({"token": _token(key, "drivable"), "polygon_tokens": area})
    for k in range(4):
        for ln, y in (("inner", INNER), ("outer", OUTER)):
            for part, (xa, xb) in (("in", (-ARM, -BOX)), ("out", (BOX, ARM))):
                tok = _token(key, "lane", k, ln, part)
                poly = _rot(np.asarray(_rect(xa, y - LANE_WIDTH / 2, xb, y + LANE_WIDTH / 2)), k)
                mw.layers["lane"].append({"token": tok, "polygon_token": mw.polygon(sh(poly), (key, "lanepoly", k, ln, part)),
                                          "lane_type": "CAR", "from_edge_line_token": None, "to_edge_line_token": None,
                                          "left_lane_divider_segments": [], "right_lane_divider_segments": []})  # fmt: skip
                a, b = sh(_rot(np.array([[xa, y], [xb, y]]), k))
                mw.arcline[tok] = [_arcline_straight(a, b)]
                mw.connectivity[tok] = {"incoming": [], "outgoing": []}
            conn = [("straight", g[f"straight_{ln}"], None)]
            if ln == "inner":
                conn.append(("left", g["left"], (True, R_LEFT)))
            else:
                conn.append(("right", g["right"], (False, R_RIGHT)))
            for name, pts, turn in conn:
                tok = _token(key, "connector", k, ln, name)
                pts_w = sh(_rot(pts, k))
                mw.layers["lane_connector"].append({"token": tok, "polygon_token": mw.polygon(pts_w[[0, len(pts_w) // 2, -1]], (key, "connpoly", k, ln, name))})
                mw.arcline[tok] = [_arcline_straight(pts_w[0], pts_w[-1]) if turn is None else _arcline_turn(pts_w, *turn)]
                mw.connectivity[tok] = {"incoming": [], "outgoing": []}
        # Dashed divider between the two lanes of a direction, on both arms; centre divider of the road.
        for part, (xa, xb) in (("in", (-ARM, -BOX)), ("out", (BOX, ARM))):
            line = sh(_rot(np.array([[xa, -LANE_WIDTH], [xb, -LANE_WIDTH]]), k))
            mw.layers["lane_divider"].append({"token": _token(key, "ld", k, part), "line_token": mw.line(line, (key, "ldl", k, part)),
                                              "lane_divider_segments": []})  # fmt: skip
        if k < 2:
            for part, (xa, xb) in (("w", (-ARM, -BOX)), ("e", (BOX, ARM))):
                line = sh(_rot(np.array([[xa, 0.0], [xb, 0.0]]), k))
                mw.layers["road_divider"].append({"token": _token(key, "rd", k, part), "line_token": mw.line(line, (key, "rdl", k, part)),
                                                  "road_segment_token": None})  # fmt: skip
    for j, cw in enumerate(crosswalks):
        (x0, y0), (x1, y1) = cw.min(0), cw.max(0)
        mw.layers["ped_crossing"].append({"token": _token(key, "pc", j), "polygon_token": mw.polygon(sh(_rect(x0, y0, x1, y1)), (key, "pcp", j)),
                                          "road_segment_token": None})  # fmt: skip


def _write_mask_png(path: pathlib.Path) -> None:
    """The semantic-prior raster the devkit insists exists (it only renders it; 1 px blank)."""
    from PIL import Image


    path.parent.mkdir(parents=True, exist_ok=True)
    io.atomic_write(path, lambda f: Image.new("L", (1, 1), 0).save(f, format="PNG"))


def _lidar_points(dist, size) -> int:
    if dist > LIDAR_RANGE:
        return 0
    return int(max(1, 4000.0 * size[0] * size[2] / (dist * dist + 4.0)))


def generate(out_dir, *, num_scenes: int = 24, seed: int = 0, seconds: float = 20.0, val_every: int = 5,
             families: tuple = FAMILIES, progress: bool = False) -> pathlib.Path:  # fmt: skip
    """Writes a nuScenes-format synthetic dataset; returns `out_dir`.

    Scene j has family families[(j + seed) % len(families)] (so every family
    appears once num_scenes >= len(families)); scenes j with j % val_every
    == val_every - 1 form the "val" split of `splits.json`, the rest "train".
    """
    from tqdm.auto import tqdm


    if num_scenes < 1:
        raise ValueError(f"num_scenes must be >= 1, got {num_scenes}")
    out = pathlib.Path(out_dir)
    table_dir = out / VERSION
    for d in (table_dir, out / "maps" / "expansion", out / "can_bus"):
        d.mkdir(parents=True, exist_ok=True)
    T = {k: [] for k in ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
                         "log", "scene", "sample", "sample_data", "sample_annotation", "map")}  # fmt: skip
    cat_tok = {}
    for name in CATEGORY_NAMES:
        cat_tok[name] = _token("category", name)
        T["category"].append({"token": cat_tok[name], "name": name, "description": f"synthetic {name}"})
    vis_tok = _token("visibility", 4)
    T["visibility"].append({"token": vis_tok, "level": "v80-100", "description": "visibility of whole object is between 80 and 100%"})
    sensor_tok = _token("sensor", "LIDAR_TOP")
    T["sensor"].append({"token": sensor_tok, "channel": "LIDAR_TOP", "modality": "lidar"})
    cs_tok = _token("calibrated_sensor", "LIDAR_TOP")
    T["calibrated_sensor"].append({"token": cs_tok, "sensor_token": sensor_tok, "translation": LIDAR_TRANSLATION,
                                   "rotation": geometry.quaternion_from_yaw(LIDAR_YAW), "camera_intrinsic": []})  # fmt: skip
    mw = _MapWriter()
    splits = {"train": [], "val": []}
    log_tokens = []
    for j in tqdm(range(num_scenes), desc="synthetic scenes", disable=not progress):
        family = families[(j + seed) % len(families)]
        rng = np.random.default_rng([seed, j])
        sim = Scene(family, rng, seconds)
        n_steps = sim.run()
        origin = (500.0 + j * SCENE_SPACING, 500.0)
        write_scene_map(mw, origin, ("scene", seed, j), sim.crosswalks)
        name = f"scene-{j:04d}"
        splits["val" if j % val_every == val_every - 1 else "train"].append(name)
        log_tok = _token(seed, j, "log")
        log_tokens.append(log_tok)
        T["log"].append({"token": log_tok, "logfile": f"synthetic-{seed}-{j}", "vehicle": "synthetic", "date_captured": "2026-01-01",
                         "location": LOCATION})  # fmt: skip
        scene_tok = _token(seed, j, "scene")
        keysteps = list(range(0, n_steps, KEYFRAME_EVERY))
        sample_toks = [_token(seed, j, "sample", i) for i in range(len(keysteps))]
        base_us = 1_600_000_000_000_000 + j * 100_000_000
        ts = [base_us + int(round(st * SIM_DT * 1e6)) for st in keysteps]
        T["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": len(keysteps), "first_sample_token": sample_toks[0],
                           "last_sample_token": sample_toks[-1], "name": name, "description": f"synthetic family={family}"})  # fmt: skip
        can = []
        for st, h in enumerate(sim.ego.history):
            x, y, yaw, v, a, yr = h
            can.append({"utime": base_us + int(round(st * SIM_DT * 1e6)), "pos": [x + origin[0], y + origin[1], 0.0],
                        "orientation": geometry.quaternion_from_yaw(yaw), "vel": [v, 0.0, 0.0], "accel": [a, 0.0, 9.81],
                        "rotation_rate": [0.0, 0.0, yr]})  # fmt: skip
        io.write_json(out / "can_bus" / f"{name}_pose.json", can, indent=None)
        inst_anns = {}
        for i, st in enumerate(keysteps):
            T["sample"].append({"token": sample_toks[i], "timestamp": ts[i], "prev": sample_toks[i - 1] if i else "",
                                "next": sample_toks[i + 1] if i + 1 < len(keysteps) else "", "scene_token": scene_tok})  # fmt: skip
            x, y, yaw = sim.ego.history[st][:3]
            pose_tok = _token(seed, j, "ego_pose", i)
            T["ego_pose"].append({"token": pose_tok, "timestamp": ts[i], "rotation": geometry.quaternion_from_yaw(yaw),
                                  "translation": [x + origin[0], y + origin[1], 0.0]})  # fmt: skip
            T["sample_data"].append({"token": _token(seed, j, "sd", i), "sample_token": sample_toks[i], "ego_pose_token": pose_tok,
                                     "calibrated_sensor_token": cs_tok, "timestamp": ts[i], "fileformat": "pcd", "is_key_frame": True,
                                     "height": 0, "width": 0, "filename": f"samples/LIDAR_TOP/{name}-{i:03d}.pcd.bin",
                                     "prev": _token(seed, j, "sd", i - 1) if i else "",
                                     "next": _token(seed, j, "sd", i + 1) if i + 1 < len(keysteps) else ""})  # fmt: skip
            lidar = np.array([x + math.cos(yaw) * LIDAR_TRANSLATION[0], y + math.sin(yaw) * LIDAR_TRANSLATION[0]])
            for q, actor in enumerate(sim.actors):
                if actor is sim.ego or actor.history[st] is None:
                    continue
                ax, ay, ayaw = actor.history[st][:3]
                l, w, h = actor.size
                inst_anns.setdefault(q, []).append(
                    {"token": _token(seed, j, "ann", q, i), "sample_token": sample_toks[i], "instance_token": _token(seed, j, "inst", q),
                     "visibility_token": vis_tok, "attribute_tokens": [], "translation": [ax + origin[0], ay + origin[1], h / 2],
                     "size": [w, l, h], "rotation": geometry.quaternion_from_yaw(ayaw),
                     "num_lidar_pts": _lidar_points(float(np.hypot(ax - lidar[0], ay - lidar[1])), actor.size), "num_radar_pts": 0}
                )  # fmt: skip
        for q, anns in inst_anns.items():
            for a_i, ann in enumerate(anns):
                ann["prev"] = anns[a_i - 1]["token"] if a_i else ""
                ann["next"] = anns[a_i + 1]["token"] if a_i + 1 < len(anns) else ""
            T["sample_annotation"].extend(anns)
            T["instance"].append({"token": _token(seed, j, "inst", q), "category_token": cat_tok[sim.actors[q].category],
                                  "nbr_annotations": len(anns), "first_annotation_token": anns[0]["token"],
                                  "last_annotation_token": anns[-1]["token"]})  # fmt: skip
    T["map"].append({"token": _token(seed, "map"), "log_tokens": log_tokens, "category": "semantic_prior",
                     "filename": f"maps/{LOCATION}.png"})  # fmt: skip
    _write_mask_png(out / "maps" / f"{LOCATION}.png")
    for name, rows in T.items():
        io.write_json(table_dir / f"{name}.json", rows, indent=None)
    io.write_json(table_dir / "splits.json", splits)
    io.write_json(out / "maps" / "expansion" / f"{LOCATION}.json", mw.to_json((1000.0 + num_scenes * SCENE_SPACING, 1000.0 + ARM * 2)), indent=None)
    # Written last: a dataset without it is incomplete and is regenerated.
    io.write_json(table_dir / GENERATOR_FILE, generator_params(num_scenes=num_scenes, seed=seed, seconds=seconds, val_every=val_every, families=families))
    print(f"wrote synthetic nuScenes-format dataset {out} ({num_scenes} scenes, version {VERSION})")
    return out


def generator_params(**kw) -> dict:
    return {"generator": "nsjax.data.synthetic", "format": 1, **{k: list(v) if isinstance(v, tuple) else v for k, v in kw.items()}}


def is_complete(out_dir, **params) -> bool:
    """Whether `out_dir` holds a finished dataset written with exactly these generate() parameters."""
    path = pathlib.Path(out_dir) / VERSION / GENERATOR_FILE
    try:
        return json.loads(path.read_text()) == generator_params(**params)
    except (OSError, ValueError):
        return False
