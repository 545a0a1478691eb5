"""The synthetic scenes' simulator: intersections, lane paths, actors and the IDM ego expert.

`Scene(family, rng, seconds).run()` simulates one scenario at 10 Hz and
leaves every actor's per-step `history`; `nsjax.data.synthetic` writes the
result as a nuScenes-format dataset.

World: each scene owns a four-way intersection of two 4-lane roads
(2 lanes per direction, 3.5 m wide, right-hand traffic, 50 km/h limit).
Scenario families (`FAMILIES`): free cruising, car following
with a braking lead, a stopped vehicle to pass by a lane change, a
half-parked vehicle to nudge around, a pedestrian crossing at a crosswalk,
a cut-in from the next lane, left and right turns at the intersection
(yielding to oncoming traffic), and a sudden obstacle that needs an
emergency stop. Vehicles (ego included) drive along lane paths with the
Intelligent Driver Model against whatever occupies their corridor; the
ego expert also slows for curvature (lateral acceleration <= 2.5 m/s^2),
keeps its cruise speed, stops at the red light of its approach, yields to
pedestrians on crosswalks and to oncoming traffic when turning left,
changes lane or nudges only with a clear gap, and never exceeds
|a| <= 8 m/s^2. Parked cars and bicycles, sidewalk pedestrians, barriers
and cones line the ego's route. The speeds, accelerations, stops, lane
changes and agent densities are calibrated to real nuScenes driving
(docs/synthetic_calibration.md: each parameter with the statistic it was
fitted to). Everything is deterministic from the rng.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from nsjax.data import geometry

FAMILIES = ("cruise", "follow_brake", "stopped_lane_change", "stopped_nudge", "pedestrian_crossing", "cut_in",
            "turn_left", "turn_right", "emergency_obstacle")  # fmt: skip

SIM_DT = 0.1  # s per simulation step (10 Hz)
KEYFRAME_EVERY = 5  # steps between keyframes (2 Hz)
LANE_WIDTH = 3.5  # m
ARM = 250.0  # m, length of each road arm from the intersection centre
BOX = 12.0  # m, half-size of the intersection box (stop lines at +-BOX)
ROAD_HALF = 2 * LANE_WIDTH  # m, half-width of a road (2 lanes per direction)
SIDEWALK = ROAD_HALF + 2.5  # m from the road centre to the sidewalk's first walking strip
SPEED_LIMIT = 13.9  # m/s (50 km/h)
A_MAX = 2.0  # m/s^2, IDM acceleration
B_COMFORT = 3.0  # m/s^2, IDM comfortable deceleration
A_EMERGENCY = 8.0  # m/s^2, hardest braking allowed (tyre limit)
A_LAT_MAX = 2.5  # m/s^2, ego lateral acceleration budget in curves
HEADWAY = 1.5  # s, IDM time headway
GAP_ACCEPT = 4.5  # s, smallest time gap to oncoming traffic the ego accepts for a left turn
MIN_GAP = 2.5  # m, IDM standstill gap

EGO_SIZE = (4.084, 1.85)  # m (length, width)
CAR_SIZES = ((4.6, 1.9, 1.6), (4.2, 1.8, 1.5), (5.2, 2.0, 1.9), (9.0, 2.5, 3.2))  # (l, w, h) m
PED_SIZE = (0.6, 0.7, 1.75)
BICYCLE_SIZE = (1.8, 0.6, 1.7)
BARRIER_SIZE = (2.0, 0.6, 1.0)  # (length along the road, width, height) m
CONE_SIZE = (0.4, 0.4, 0.8)

# Calibration to real nuScenes driving (docs/synthetic_calibration.md has each value with the statistic it was
# fitted to: the ego-trajectory train split and the 6 mini train scenes, through `nsjax data compare`).
EGO_CRUISE = (5.0, 12.0)  # m/s, ego desired speed per scene (uniform): ego-train speed median 5.3, 95 % 10.5 m/s
TRAFFIC_CRUISE = (5.0, 12.0)  # m/s, other drivers' desired speeds (the same urban traffic)
DRIVER_ACCEL = 1.4  # m/s^2, IDM a of the ego and traffic: ego-train 3-s acceleration, 95 % quantile +0.95
DRIVER_DECEL = 1.5  # m/s^2, IDM b: ego-train 3-s acceleration, 5 % quantile -0.92
RED_SHARE = 0.8  # share of signal scenes whose ego approach starts on red: ego-train standing-still share 19 %
RED_WAIT = (4.0, 14.0)  # s the light stays red once the ego would have reached the line (uniform)
QUEUED_START = 0.35  # share of red-light scenes that start with the ego waiting in the queue (departures)
PARKED_PER_M = 1 / 12.0  # parked cars per metre of kerb near the ego: mini-train vehicles per frame (16.3)
WALKERS_PER_M = 1 / 23.0  # pedestrians per metre of sidewalk near the ego: mini-train pedestrians per frame (10.8)
BIKES_PER_M = 1 / 175.0  # parked bicycles per metre of sidewalk: mini-train cyclists per frame (1.3)
BARRIER_ROWS_PER_M = 1 / 1250.0  # roadside barrier rows per metre of kerb: mini-train barriers per frame (3.9)
BARRIER_ROW = (8, 20)  # barriers in a row (uniform integer), BARRIER_SPACING apart
BARRIER_SPACING = 2.5  # m between barrier centres along a row
CONE_GROUPS_PER_M = 1 / 520.0  # kerbside cone groups per metre of kerb: mini-train traffic cones per frame (3.2)
CONE_GROUP = (4, 10)  # cones in a group, CONE_SPACING apart
CONE_SPACING = 1.5  # m between cone centres along a group
LANE_CHANGE_SHARE = 0.9  # share of cruise / follow scenes with a lane change: ego-train |lateral at 3 s| > 2 m (12.7 %)
NEAR = 70.0  # m, clutter is placed within this distance of the ego's route over the scene


# ----------------------------------------------------------------------------- paths


@dataclasses.dataclass
class Path:
    """A dense polyline with arc length, heading and curvature (local scene frame)."""

    xy: np.ndarray  # (M, 2) m
    s: np.ndarray  # (M,) m
    yaw: np.ndarray  # (M,) rad
    kappa: np.ndarray  # (M,) 1/m

    @classmethod
    def from_points(cls, xy) -> Path:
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


def rotate_quarter(points, k):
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
        pts = [g["in_inner"], g["left"], rotate_quarter(g["out_inner"], 1)]
    elif kind == "right":  # exit southbound outer lane = rotation 3
        pts = [g["in_outer"], g["right"], rotate_quarter(g["out_outer"], 3)]
    else:
        raise ValueError(f"unknown route kind {kind!r}")
    return Path.from_points(np.concatenate(pts))


def lane_path(rotation: int, lane: str, through: bool = True) -> Path:
    """Straight path of one approach (rotation k quarter turns from eastbound)."""
    g = approach_geometry()
    pts = [g[f"in_{lane}"], g[f"straight_{lane}"], g[f"out_{lane}"]] if through else [g[f"in_{lane}"]]
    return Path.from_points(rotate_quarter(np.concatenate(pts), rotation))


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
    clutter: bool = False  # kerbside / sidewalk object off every lane corridor and crosswalk: no driver checks it
    signal: bool = False  # vehicles: stops at the ego approach's stop line while its light is red
    walk_from: float = 0.0  # s, pedestrians start walking then
    walk_until: float = 1e9  # s
    brake: tuple | None = None  # (t_start, decel m/s^2, duration s)
    lane_shift: tuple | None = None  # (t_start, duration s, delta m[, t_back s]): cut-in (and back from t_back)
    ignores_ego: bool = False  # an inattentive driver (long-tail adversaries): does not brake for the ego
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


def _within(n: int, x0: float, hi: float, spacing: float) -> int:
    """How many of a row's n objects, `spacing` apart from x0 on, stay on its kerb segment [.., hi].

    A row drawn near a segment's end would otherwise run on past it: across the intersection box and the cross
    road's lanes (a 20-barrier row is 47.5 m long; the box and its crosswalks keep 20 m free).
    """
    return max(1, min(n, int((hi - x0) // spacing) + 1))


def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def idm_accel(v, v0, gap, dv, a_max: float = A_MAX, b: float = B_COMFORT):
    """IDM acceleration (m/s^2) for speed v, desired v0, gap (m, inf if free), closing speed dv, IDM a and b."""
    s_star = MIN_GAP + max(0.0, v * HEADWAY + v * dv / (2 * math.sqrt(a_max * b)))
    free = 1.0 - (max(v, 0.0) / max(v0, 0.1)) ** 4
    inter = (s_star / max(gap, 0.1)) ** 2 if np.isfinite(gap) else 0.0
    return float(np.clip(a_max * (free - inter), -A_EMERGENCY, a_max))


# ----------------------------------------------------------------------------- scene simulation


class Scene:
    """One scenario: actors, crosswalks, and the ego expert's logic."""

    def __init__(self, family: str, rng: np.random.Generator, seconds: float):
        self.family, self.rng, self.seconds = family, rng, seconds
        self.t = 0.0
        self.actors: list[Actor] = []
        self.crosswalks = [
            (rotate_quarter(np.array([[-BOX - 4.5, -ROAD_HALF], [-BOX - 0.5, ROAD_HALF]]), k)) for k in range(4)
        ]
        self.ego_offset = None  # (s_start, ramp m, delta m, s_end or None): lane change / nudge profile
        self._setup()

    # --- set-up of each family -------------------------------------------------
    def _car(self, path, s, v, **kw):
        l, w, h = CAR_SIZES[int(self.rng.integers(len(CAR_SIZES)))]
        cat = "vehicle.truck" if l > 8 else "vehicle.car"
        kw.setdefault("signal", bool(abs(path.xy[0, 0] + ARM) < 1.0 and path.xy[0, 1] < 0.0))  # on the ego's approach
        a = Actor(
            "vehicle", cat, (l, w, h), path=path, s=s, v=v, v0=kw.pop("v0", self.rng.uniform(*TRAFFIC_CRUISE)), **kw
        )
        self.actors.append(a)
        return a

    def _static(self, category, size, xy, yaw=0.0, appear=0.0):
        a = Actor("static", category, size, xy=np.asarray(xy, np.float64), yaw=yaw, appear=appear)
        self.actors.append(a)
        return a

    def _kerb_positions(self, lo, hi, per_m, spacing, keep_clear=()) -> list:
        """Poisson(per_m * length) positions in [lo, hi], at least `spacing` apart, outside `keep_clear` intervals."""
        if hi <= lo:
            return []
        xs = np.sort(self.rng.uniform(lo, hi, size=int(self.rng.poisson(per_m * (hi - lo)))))
        return [x for x in _spaced(xs, spacing) if not any(a <= x <= b for a, b in keep_clear)]

    def _clutter(self, x_lo, x_hi, *, cross: bool, keep_clear):
        """Parked cars and bicycles, sidewalk pedestrians, barrier rows and cone groups near the ego's route.

        Along the ego's road for x in [x_lo, x_hi] (keep_clear: x intervals left free on the ego's kerb) and,
        when the ego gets near the intersection (`cross`), along the cross road within NEAR of it.
        """
        r, first = self.rng, len(self.actors)
        box = BOX + 8.0  # the intersection and its crosswalks stay free
        segments = []  # (rotation, lo, hi): x-ranges of the eastbound frame, rotated onto the road
        for lo, hi in ((x_lo, min(x_hi, -box)), (max(x_lo, box), x_hi)):
            segments.append((0, lo, hi))
        if cross:
            segments += [(1, -NEAR, -box), (1, box, NEAR)]
        for rot, lo, hi in segments:
            for side in (-1.0, 1.0):
                clear = list(keep_clear) if (rot == 0 and side < 0) else []
                yaw = rot * math.pi / 2 + (0.0 if side < 0 else math.pi)
                for x0 in self._kerb_positions(lo, hi, CONE_GROUPS_PER_M, 30.0, clear):
                    n = _within(int(r.integers(CONE_GROUP[0], CONE_GROUP[1] + 1)), x0, hi, CONE_SPACING)
                    for k in range(n):
                        self._static(
                            "movable_object.trafficcone",
                            CONE_SIZE,
                            rotate_quarter(np.array([x0 + CONE_SPACING * k, side * (ROAD_HALF + 0.3)]), rot),
                        )
                    clear.append((x0 - 4.0, x0 + CONE_SPACING * n + 4.0))
                for x0 in self._kerb_positions(lo, hi, BARRIER_ROWS_PER_M, 60.0):
                    n = _within(int(r.integers(BARRIER_ROW[0], BARRIER_ROW[1] + 1)), x0, hi, BARRIER_SPACING)
                    for k in range(n):
                        self._static(
                            "movable_object.barrier",
                            BARRIER_SIZE,
                            rotate_quarter(np.array([x0 + BARRIER_SPACING * k, side * (SIDEWALK + 5.5)]), rot),
                            yaw=yaw,
                        )
                for x in self._kerb_positions(lo, hi, PARKED_PER_M, 6.5, clear):
                    l, w, h = CAR_SIZES[int(r.integers(3))]
                    self._static(
                        "vehicle.car", (l, w, h), rotate_quarter(np.array([x, side * (ROAD_HALF + 1.1)]), rot), yaw=yaw
                    )
                for x in self._kerb_positions(lo, hi, BIKES_PER_M, 1.0):
                    self._static(
                        "vehicle.bicycle",
                        BICYCLE_SIZE,
                        rotate_quarter(np.array([x, side * (SIDEWALK + 4.0)]), rot),
                        yaw=yaw + math.pi / 2,
                    )
                # Strip 0 of the sidewalk: people standing; strips 1-3: walkers at one speed per strip, away from the
                # intersection (so no one overtakes another, nor walks into the intersection's traffic).
                away = 1.0 if lo >= 0 else -1.0
                for q in range(4):
                    v = 0.0 if q == 0 else away * r.uniform(0.8, 1.5)
                    vel = rotate_quarter(np.array([v, 0.0]), rot)
                    for x in self._kerb_positions(lo, hi, WALKERS_PER_M / 4, 1.0):
                        xy = rotate_quarter(np.array([x, side * (SIDEWALK + 0.8 * q)]), rot)
                        self.actors.append(Actor("pedestrian", "human.pedestrian.adult", PED_SIZE, xy=xy,
                                                 yaw=float(math.atan2(vel[1], vel[0])) if v else rot * math.pi / 2, vel=vel))  # fmt: skip
        # Kerb objects sit >= 2.8 m from a lane centre (a corridor reaches <= 2.3 m), walkers start outside the
        # intersection and walk away from it: none can enter a corridor or a crosswalk, so drivers skip them (speed).
        for a in self.actors[first:]:
            a.clutter = True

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
        ego_lane_path = lane_path(0, lane)
        self.v_cruise = r.uniform(*EGO_CRUISE)
        v_init = self.v_cruise * r.uniform(0.6, 1.0)
        t_event = r.uniform(0.3, 0.5) * self.seconds  # s, when the family's event should meet the ego
        s_line = ARM - BOX  # arc length of the ego approach's stop line on every eastbound path
        self.red_until = -1.0  # s: the ego approach's light is red until then (stop-and-go at a signal)
        signal = fam in ("cruise", "follow_brake", "turn_left", "turn_right") and r.random() < RED_SHARE
        self.queued = signal and r.random() < QUEUED_START
        if self.queued:  # waiting at the red light behind 0-3 cars: a departure
            v_init, back = 0.0, 1.0
            self.red_until = r.uniform(1.0, 0.4 * self.seconds)
            for _ in range(int(r.integers(0, 4))):
                car = self._car(ego_lane_path, 0.0, 0.0)
                car.s = s_line - back - car.size[0] / 2
                back += car.size[0] + MIN_GAP
            s0 = s_line - back - EGO_SIZE[0] / 2
        elif signal:  # reaches a red light and waits there
            t_arrive = r.uniform(0.15, 0.6) * self.seconds
            s0 = max(5.0, s_line - v_init * t_arrive)
            self.red_until = t_arrive + r.uniform(*RED_WAIT)
            if kind != "straight":  # the turn itself is the family's event: it happens within the scene
                self.red_until = min(self.red_until, self.seconds - 8.0)
        elif kind == "straight":
            s0 = r.uniform(10.0, 40.0)
        else:  # reach the intersection around t_event
            s0 = max(5.0, s_line - v_init * t_event)
        self.ego = Actor("ego", "ego", (*EGO_SIZE, 1.6), path=self.route, s=s0, v=v_init, v0=self.v_cruise)
        self.actors.append(self.ego)
        s_event = s0 + v_init * t_event
        other_lane = "inner" if lane == "outer" else "outer"
        self.lane_change = None  # (arc length, lateral delta m): a lane change of the ego's own choosing
        if fam in ("cruise", "follow_brake") and r.random() < LANE_CHANGE_SHARE:
            self.lane_change = (s0 + r.uniform(3.0, 50.0), (INNER - OUTER) if lane == "outer" else (OUTER - INNER))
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
        # Clear of the family's event on the ego's kerb: the stopped car, the mid-block crosswalk.
        x_event = -ARM + s_event
        keep_clear = (
            [(x_event - 20.0, x_event + 25.0)]
            if fam in ("stopped_lane_change", "stopped_nudge", "pedestrian_crossing")
            else []
        )
        x_reach = -ARM + s0 + self.v_cruise * self.seconds  # the farthest the ego can get along its road
        self._clutter(
            max(-ARM, -ARM + s0 - NEAR), min(ARM, x_reach + NEAR), cross=x_reach > -NEAR, keep_clear=keep_clear
        )
        if fam in ("cruise", "turn_left", "turn_right"):
            if r.random() < 0.6 and kind == "straight":
                self._car(ego_lane_path, s0 + r.uniform(40, 80), v_init)
            if fam == "turn_left":  # oncoming traffic the ego must yield to
                v = r.uniform(8, 12)  # reaches the intersection 1-3 s before the ego: the ego may have to wait
                self._car(lane_path(2, "inner"), ARM - BOX - v * max(0.5, t_event - r.uniform(1.0, 3.0)), v, v0=v)
        elif fam == "follow_brake" and not self.queued:  # (queued: the queue ahead is the lead)
            lead = self._car(ego_lane_path, s0 + r.uniform(18, 30), v_init, v0=max(v_init, self.v_cruise * 0.9))
            # (start s, m/s^2, s): a gentle stop in traffic, then IDM drives on (stop-and-go)
            lead.brake = (max(1.0, t_event + r.uniform(-2.0, 1.0)), r.uniform(1.5, 3.0), r.uniform(2.0, 5.0))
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
            # Barely faster than the ego and close: it cuts in 6-12 m ahead, inside the ego's headway.
            c = self._car(
                lane_path(0, other_lane), s0 + r.uniform(8, 14), v_init + r.uniform(0.0, 1.0), v0=self.v_cruise
            )
            c.lane_shift = (r.uniform(1.0, 3.0), r.uniform(2.0, 3.5), OUTER - INNER)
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
        objs = [o for o in self.actors if not o.clutter and o.history and o.history[-1] is not None]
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
            if o is me or ahead <= 0 or ahead > 120 or (me.ignores_ego and o.kind == "ego"):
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
        v_ok = np.sqrt(v_curve**2 + 2.0 * 0.6 * DRIVER_DECEL * np.maximum(p.s[ahead] - s - self.ego.size[0] / 2, 0.0))
        return float(min(self.v_cruise, v_ok.min() if ahead.any() else self.v_cruise))

    def _occupied_crosswalks(self):
        """(bounds, pedestrians on it) for each crosswalk with someone on it now (computed once per step)."""
        peds = [
            o
            for o in self.actors
            if o.kind == "pedestrian" and not o.clutter and o.history and o.history[-1] is not None
        ]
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

    def _signal_stops(self, me: Actor) -> list[float]:
        """The ego approach's stop line while its light is red, for a driver on it that can still stop there."""
        s_line = ARM - BOX
        gap = s_line - 1.0 - me.s - me.size[0] / 2
        if self.t >= self.red_until or gap < -0.5 or me.s > s_line:
            return []
        if gap > 0.5 and me.v * me.v / (2.0 * gap) > 4.0:
            return []  # too close to stop comfortably when it is red: drives through
        return [s_line - 1.0]

    def _stop_points(self):
        """Arc lengths where the ego must stop: crosswalks with a pedestrian, left-turn yield line."""
        ego = self.ego
        stops = self._crosswalk_stops(ego, self.route) + self._signal_stops(ego)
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

    def _target_lane_clear(self, delta) -> bool:
        """No vehicle beside the ego at lateral offset `delta`, nor one ahead there that is slower than the ego."""
        ego = self.ego
        for a in self.actors:
            if a.kind == "vehicle" and a.history and a.history[-1] is not None:
                sa, da = self.route.project([a.history[-1][:2]])
                ds = float(sa[0]) - ego.s
                if abs(float(da[0]) - delta) < 2.5 and (-20.0 < ds < 10.0 or (10.0 <= ds < 35.0 and a.v < ego.v)):
                    return False
        return True

    def _plan_passing(self):
        """Start a lane change / nudge around a stopped vehicle in the ego lane when the gap is clear."""
        ego = self.ego
        if self.ego_offset is None and self.lane_change is not None and ego.s >= self.lane_change[0] and ego.v > 2.0:
            if self._target_lane_clear(self.lane_change[1]):
                self.ego_offset = (ego.s, 3.0 * (max(self.v_cruise, ego.v) + 1.0), self.lane_change[1], None)
            return
        if self.ego_offset is not None or self.family not in ("stopped_lane_change", "stopped_nudge"):
            return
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
            if not self._target_lane_clear(delta):
                return
            # Ramp length for the cruise speed (+1 m/s), so the lateral acceleration stays < A_LAT_MAX.
            ramp = (2.2 if nudge else 3.0) * (max(self.v_cruise, ego.v) + 1.0)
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
            v = (
                a.v
                if a.path is not None
                else (
                    float(np.linalg.norm(a.vel)) if a.vel is not None and a.walk_from <= self.t < a.walk_until else 0.0
                )
            )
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
        acc[id(ego)] = idm_accel(ego.v, self._ego_v0(), gap, ego.v - v_lead, DRIVER_ACCEL, DRIVER_DECEL)
        for a in self.actors:
            if a.kind != "vehicle" or t < a.appear:
                continue
            if a.v0 <= 0.0:  # parked / waiting at a red light
                continue
            if a.brake is not None and a.brake[0] <= t < a.brake[0] + a.brake[2]:
                acc[id(a)] = -a.brake[1]
                continue
            off = lambda s, a=a: a.d
            g, vl = self._corridor_gap(a, a.path, off, present)
            for s_stop in self._crosswalk_stops(a, a.path) + (
                self._signal_stops(a) if a.signal else []
            ):  # crosswalks, red light
                if s_stop - a.s - a.size[0] / 2 < g:
                    g, vl = s_stop - a.s - a.size[0] / 2, 0.0
            acc[id(a)] = idm_accel(a.v, a.v0, g, a.v - vl, DRIVER_ACCEL, DRIVER_DECEL)
        for a in self.actors:
            s_old, d_old = a.s, a.d
            if id(a) in acc:
                a.v = max(0.0, a.v + acc[id(a)] * dt)
                a.s += a.v * dt
            if a.lane_shift is not None:
                t0, dur, delta, *back = a.lane_shift
                a.d = delta * float(_smooth((t - t0) / dur) - (_smooth((t - back[0]) / dur) if back else 0.0))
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
