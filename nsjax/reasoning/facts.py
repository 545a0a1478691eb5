"""Facts encoder: a validated scene -> small integer ASP facts.

All arithmetic (gaps, in-path tests, time-to-collision, headway, stopping
distance) happens here in numpy, so Clingo only compares small integers.
The fact predicates below are the whole vocabulary that rule bodies may use
(`FACT_PREDICATES`); units are stated per argument.

Geometry. The ego box is `ego_length` x `ego_width` with its centre
`ego_center_x` ahead of the origin. An object's box is projected onto the
ego axes (its axis-aligned extent after rotation by its yaw). Gaps are the
free space between the two extents along x and along y; `Distance` is
hypot(gap_x, gap_y). The ego's path is a corridor of half width
ego_width / 2 + path_margin from the ego's rear to `path_length` ahead of its
front, along the path the ego will drive for its command: the scene's `path`
(from the map's lane centre lines, `scene.scene_from_sample`) when it has
one, else a bicycle-model arc for the command (`command_arc`; straight ahead
for `straight`). Every object is first put into path coordinates: arc
length s along the centre line (the ego origin at 0; behind the ego the line
runs straight back), lateral offset d (left +), and its yaw and velocity
relative to the path heading at s. All the tests below then read x as s and
y as d. An object is *in path* when its lateral extent overlaps the corridor
and it lies in that span, unless it crosses the corridor ahead (moving across
it more than twice as fast as along it) and its far edge leaves it at least
`crossing_clear_margin` s before the ego's front gets to it at the ego's speed
(`_clears_crossing`): crossing traffic that is gone by then needs no braking.
A vehicle standing still beside the corridor whose near edge is within
`occlusion_gap` of it (into the ego's lane: double-parked, a van half on the
kerb) and whose front end is ahead within the stopping distance plus margin
is *occluding*: whoever stands in front of it is hidden from the ego, and
`axioms/safety.lp` caps the speed past it at `slow` (`occluded_kerb`).

Closing speed: v_ego - v_s (v_s the object's velocity along the path). Time
to collision (TTC) of an in-path object ahead: gap_x / closing speed when
the closing speed exceeds `closing_min`, else none. An object outside the
corridor ahead is *entering* the path when its lateral velocity brings its
near edge into the corridor within `entering_horizon` s while the ego gets
there in that time (gap_x <= max(stopping distance, v_ego * horizon) + w * horizon)
and it is still inside the corridor when the ego arrives (its far edge leaves no
earlier than gap_x / (v_ego + w), and it enters before the ego has passed it),
w = max(-v_s, 0) the speed at which it comes towards the ego (0 unless oncoming); its
TTC is max(time to enter, min(gap_x / closing speed, gap_x / v_ego)). On a curved corridor the
lateral velocity is read in the path frame at the object's arc length, a linearisation: an entering
object must also overlap the corridor laterally when moved on straight in the ego frame at the start,
middle or end of (the first 2 s of) that predicted crossing (`_enters_curved`). TTC is in deciseconds,
and none above 6 s (`MAX_TTC`).

Stopping distance: v * reaction_time + v^2 / (2 * comfort_decel). An object
moving along the path at u = max(v_s, 0) needs only the relative stopping
distance (v - u) * reaction_time + (v^2 - u^2) / (2 * comfort_decel):
`within_stop(Id)` when an in-path or entering object closes in (closing
speed above `closing_min`) and its gap_x is at most that plus
`stop_margin`; a lead at the ego's speed or pulling away is never within
the stopping distance. Headway to the lead vehicle (nearest in-path vehicle
or cyclist ahead) is gap_x / v_ego in deciseconds, stated only when the ego
moves and closes in on its lead.

Route and trend facts: `sharp_curve` when the corridor bends within the next
max(3 s, 15 m) tighter than the ego can take at its speed with
`turn_lateral_accel` (`sharp_curve`; a command's arc, without a map, never
is); `path_bends(Side)` when the map's path (not a command's arc) heads at
least `bend_heading` to Side at the arc length the ego drives in
`bend_horizon` s (at its speed; none below BEND_MIN_REACH m of driving, the
curvature window); `lead_pulling_away` when the lead moves along the
corridor faster than the ego by more than `closing_min`. From the ego's measured acceleration a
(scene `ego.acceleration`, absent: none of these): `ego_accelerating` when
a >= `trend_accel`; `ego_braking` when a <= -`trend_brake`; `ego_stopping`
when the ego moves (>= `moving_speed`), decelerates and would stand within
`trend_stop_time` at that rate (v <= -a * trend_stop_time).

Speeds above the current one: `unsafe_speed(Class)` for every speed class
faster than the current class at whose nominal speed u the hazard axioms
would bound the ego below that class, the ego's own facts recomputed at u
for the kept in-path and entering objects: a pedestrian / cyclist or a
stopped vehicle within the relative stopping distance at u (A3 / A6: creep),
a TTC at u under `ttc_safety` (A4: slow; under `ttc_emergency`: zero), a
headway at u to a lead the ego would close in on under `headway_min` (A5:
slow). The arbitration caps a decision's speed below the slowest unsafe
class (`speed_hazard`), whichever tier suggests it: the axioms check the
speed a decision asks for, not only the one the ego drives at. Entering
objects keep the entering test and the time to enter of the current speed.

Objects kept: inside the range box (range_front ahead, range_rear behind,
range_lateral either side), ranked in-path first, then entering, then by
distance; at most `max_objects`, named by slot 1..K in that order.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import math
import operator

import numpy as np

from nsjax import vocab

# Relative position sectors of an object with respect to the ego corridor.
REL_POS = ("front", "front_left", "front_right", "left", "right", "rear", "rear_left", "rear_right")
ATTRIBUTES = ("moving", "stopped", "static")
SIDES = ("left", "right")
STATIC_CATEGORIES = ("barrier", "traffic_cone")  # never move: always attribute `static`
VRU_CATEGORIES = ("pedestrian", "cyclist")
SPEED_CLASSES = ("zero", "creep", "slow", "normal", "fast")  # ordered; `current` names one of these per frame

# Integer domains (inclusive) of the fact arguments; values are clipped into them.
MAX_DISTANCE = 60  # m (the front range; farther gaps read 60)
MAX_SPEED = 30  # m/s (108 km/h; faster reads 30)
MAX_TTC = 60  # ds (6 s, twice the warning threshold); longer TTCs are `none`
MAX_HEADWAY = 40  # ds (4 s, well past the 1.5-2 s rules); longer headways are not stated
MAX_STOP_DISTANCE = 60  # m (the front range; longer reads 60)
HEADING_STEP = 30  # deg: headings are multiples of 30 in (-180, 180]
HEADINGS = tuple(range(-180 + HEADING_STEP, 181, HEADING_STEP))

# name/arity -> argument meaning. The vocabulary of every rule body.
FACT_PREDICATES: dict[tuple[str, int], str] = {
    ("object", 8): "object(Id, Category, Distance m, Speed m/s, Heading deg, RelPos, Attribute, TTC ds|none)",
    ("in_path", 1): "in_path(Id): the object overlaps the ego's corridor ahead",
    ("entering_path", 1): "entering_path(Id): the object will enter the corridor within the horizon",
    ("within_stop", 1): "within_stop(Id): in/entering the path within the stopping distance plus margin",
    ("lead", 1): "lead(Id): nearest in-path vehicle or cyclist ahead",
    ("occluding", 1): "occluding(Id): a stopped vehicle beside the corridor, into the ego's lane, within the "
    "stopping distance: it hides what stands in front of it",
    ("passable", 2): "passable(Id, Side): an in-path obstacle can be passed on Side (left|right) by a nudge",
    (
        "evadable",
        2,
    ): "evadable(Id, Side): an object in or entering the path can be passed on Side by a shift of up to evade_max",
    ("ego_speed", 1): "ego_speed(V): ego speed, m/s",
    ("command", 1): "command(C): navigation command left|right|straight",
    ("current_speed", 1): "current_speed(S): the speed class the ego drives at now (zero..fast)",
    ("headway", 1): "headway(H): time gap to the lead vehicle, ds",
    ("stop_distance", 1): "stop_distance(D): ego stopping distance, m",
    ("left_lane_free", 0): "left_lane_free: the adjacent left lane exists and is free",
    ("right_lane_free", 0): "right_lane_free: the adjacent right lane exists and is free",
    ("side_clear", 1): "side_clear(Side): no object in the band a nudge to Side would use",
    ("speed_limit", 1): "speed_limit(L): posted limit, m/s",
    ("limit_class", 1): "limit_class(S): the fastest speed class within the limit",
    ("sharp_curve", 0): "sharp_curve: the corridor bends ahead tighter than the ego can take at its speed",
    ("lead_pulling_away", 0): "lead_pulling_away: the lead moves along the corridor faster than the ego",
    ("path_bends", 1): "path_bends(Side): the map lane the ego drives turns to Side (left|right) within bend_horizon",
    ("ego_accelerating", 0): "ego_accelerating: the ego's measured acceleration is at least trend_accel",
    ("ego_braking", 0): "ego_braking: the ego brakes harder than trend_brake",
    ("ego_stopping", 0): "ego_stopping: at its measured deceleration the moving ego stands within trend_stop_time",
    ("unsafe_speed", 1): "unsafe_speed(S): a class above the current one that the safety axioms would slow down at",
}
# Constants allowed per argument position of object/8 (None: integer).
OBJECT_ARGS = ("id", "category", "distance", "speed", "heading", "rel_pos", "attribute", "ttc")


@dataclasses.dataclass
class Facts:
    """One frame's facts.

    Attributes:
      atoms: the true input atoms as tuples (predicate, *args), in the engine's
        internal form (object/8 split into o_cat, o_dist, ... per slot).
      text: the same facts as ASP text lines, object/8 form (trace, prompts).
      slots: scene object id of each slot 1..K (index 0 is slot 1).
      command, current_speed: convenience copies.
      corridor: the path the in-path tests used (`Corridor`: source, centre
        line, each kept slot's path coordinates s / d, m).
    """

    atoms: list
    text: list
    slots: list
    command: str
    current_speed: str
    corridor: Corridor | None = None

    def program(self) -> str:
        return "\n".join(self.text)


@dataclasses.dataclass
class Corridor:
    """The path the in-path tests used: source ("map", "arc", "straight" or the scene path's label),
    centre line (M, 2) m, and the kept slots' path coordinates s, d (K,) m."""

    source: str
    line: np.ndarray
    s: np.ndarray
    d: np.ndarray

    def to_json(self, points: int = 9) -> dict:
        step = max(1, (len(self.line) - 1) // (points - 1))
        pts = self.line[::step]
        return {
            "source": self.source,
            "points": np.round(pts, 2).tolist(),
            "slots": {
                str(i + 1): {"s": round(float(a), 2), "d": round(float(b), 2)}
                for i, (a, b) in enumerate(zip(self.s, self.d))
            },
        }


_KEYS = (
    "crossing_clear_margin",
    "occlusion_gap",
    "ego_center_x",
    "ego_length",
    "ego_width",
    "path_margin",
    "path_length",
    "range_front",
    "range_rear",
    "range_lateral",
    "moving_speed",
    "closing_min",
    "reaction_time",
    "comfort_decel",
    "stop_margin",
    "entering_horizon",
    "nudge_max",
    "evade_max",
    "side_clear_length",
    "max_objects",
    "turn_lateral_accel",
    "turn_min_radius",
    "trend_accel",
    "trend_brake",
    "trend_stop_time",
    "bend_heading",
    "bend_horizon",
    "speed_creep",
    "speed_slow",
    "speed_normal",
    "speed_fast",
)
_NS: dict = {}


def _params(config):
    """The config floats of the per-frame path as attributes, read once per config object (ConfigDict lookups
    are slow on the per-frame path; keyed by the config's id and checked by identity, so another config is
    read afresh). `nominal`: the speed classes' nominal speeds, m/s."""
    hit = _NS.get(id(config))
    if hit is None or hit[0] is not config:
        vals = {k: float(config[k]) for k in _KEYS}
        vals["nominal"] = (0.0, vals["speed_creep"], vals["speed_slow"], vals["speed_normal"], vals["speed_fast"])
        vals["line_length"] = vals["path_length"] + vals["ego_center_x"] + 0.5 * vals["ego_length"]
        vals["rear_reach"] = vals["range_rear"] + vals["ego_length"] + 10.0  # m: the corridor runs this far behind
        hit = _NS[id(config)] = (config, type("Params", (), vals)())
    return hit[1]


def speed_class(v: float, config) -> str:
    """The speed class whose nominal speed is nearest below the midpoint to the next one."""
    nominal = _params(config).nominal
    for i in range(len(nominal) - 1):
        if v < 0.5 * (nominal[i] + nominal[i + 1]):
            return SPEED_CLASSES[i]
    return SPEED_CLASSES[-1]


def limit_class(limit: float, config) -> str:
    """Fastest speed class whose nominal speed does not exceed the limit (m/s)."""
    nominal = _params(config).nominal
    best = "zero"
    for name, v in zip(SPEED_CLASSES, nominal):
        if v <= limit + 1e-6:
            best = name
    return best


def stopping_distance(v: float, config) -> float:
    """m: reaction distance plus braking distance at the comfortable deceleration."""
    P = _params(config)
    return v * P.reaction_time + v * v / (2.0 * P.comfort_decel)


def _heading(rad: float) -> int:
    """deg: the angle wrapped into (-180, 180] and rounded to a multiple of HEADING_STEP (math's sin, cos and
    atan2 give numpy's values bit for bit; round is half-even as np.round)."""
    q = round(math.degrees(math.atan2(math.sin(rad), math.cos(rad))) / HEADING_STEP) * HEADING_STEP
    return q + 360 if q <= -180 else q


_COLS = ("x", "y", "vx", "vy", "length", "width", "yaw")
_ROW = operator.itemgetter(*_COLS)


def _object_table(objects: list) -> np.ndarray:
    """(n, len(_COLS)) float64: the objects' _COLS fields, one row each (fromiter: faster than np.array)."""
    values = itertools.chain.from_iterable(map(_ROW, objects))
    return np.fromiter(values, np.float64, len(objects) * len(_COLS)).reshape(len(objects), len(_COLS))


def _object_arrays(table: np.ndarray) -> dict:
    """Column views of an object table."""
    return dict(zip(_COLS, table.T))


# sector table [lon][lat] -> REL_POS index; beside & centre is an overlap: treat as front.
_SECTORS = ((0, 1, 2), (0, 3, 4), (5, 6, 7))


# --- the path corridor ---------------------------------------------------------------------------

PATH_STEP = 2.0  # m: spacing of the resampled corridor centre line
ARC_MAX_TURN = math.pi / 2  # rad: a command's arc turns at most 90 deg, then runs straight


_ARCS: dict = {}


def command_arc(command: str, v: float, config) -> tuple[np.ndarray, tuple | None]:
    """(centre line (M, 2), its `prepare_line` tables) of the ego's path for `command` without a map:
    a bicycle-model arc (tables None for the straight line, where path and ego coordinates coincide).

    Straight for `straight`; for `left` / `right` a circle of the radius the
    ego can drive at its speed with `turn_lateral_accel` (v^2 / R), never
    tighter than `turn_min_radius`, turning at most 90 deg and then straight.
    """
    P = _params(config)
    length = P.line_length
    if command == "straight":
        return np.array([[0.0, 0.0], [length, 0.0]]), None
    # radius on a 0.5 m grid: arcs repeat across frames and are built once (cached per config and length)
    radius = round(2.0 * max(v * v / P.turn_lateral_accel, P.turn_min_radius)) / 2.0
    key = (id(config), command, radius, length)
    hit = _ARCS.get(key)
    if hit is not None:
        return hit
    if len(_ARCS) > 4096:
        _ARCS.clear()
    side = 1.0 if command == "left" else -1.0
    s = np.arange(0.0, length + PATH_STEP, PATH_STEP)
    phi = np.minimum(s / radius, ARC_MAX_TURN)
    rest = np.maximum(s - radius * ARC_MAX_TURN, 0.0)
    x = radius * np.sin(phi) + rest * np.cos(phi)
    y = side * (radius * (1.0 - np.cos(phi)) + rest * np.sin(phi))
    line = np.stack([x, y], axis=1)
    _ARCS[key] = out = (line, prepare_line(line, _rear_reach(config)))
    return out


def sharp_curve(line: np.ndarray, v: float, config) -> bool:
    """Whether the corridor bends, within the next max(3 s of driving, 15 m), tighter than the ego can take at its
    speed with `turn_lateral_accel` (curvature from heading changes over ~6 m; a command's arc never is)."""
    if len(line) < 4 or v <= 0.0:
        return False
    seg = np.diff(line, axis=0)
    ds = np.hypot(seg[:, 0], seg[:, 1])
    head = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    s_mid = np.cumsum(ds) - 0.5 * ds
    span = 6.0  # m: curvature window (3 points of a 2 m centre line), smooths vertex noise
    w = max(1, int(round(span / max(float(np.median(ds)), 1e-3))))
    if len(head) <= w:
        return False
    kappa = np.abs(head[w:] - head[:-w]) / np.maximum(s_mid[w:] - s_mid[:-w], 1e-3)
    near = s_mid[w:] <= max(3.0 * v, 15.0)
    return bool((near & (kappa * v * v > _params(config).turn_lateral_accel)).any())


BEND_MIN_REACH = 6.0  # m: below one curvature window of driving the path's heading there is vertex noise


def path_bend(line: np.ndarray, v: float, P) -> str | None:
    """ "left" / "right" when the centre line (M, 2), from the ego origin heading +x, heads at least
    `bend_heading` to that side at the arc length the ego drives in `bend_horizon` s, else None."""
    reach = v * P.bend_horizon
    if reach < BEND_MIN_REACH or len(line) < 2:
        return None
    seg = np.diff(line, axis=0)
    ends = np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))
    k = min(int(np.searchsorted(ends, reach)), len(seg) - 1)  # the segment the ego reaches then
    head = math.degrees(math.atan2(seg[k, 1], seg[k, 0]))
    if abs(head) < P.bend_heading:
        return None
    return "left" if head > 0 else "right"


def _rear_reach(config) -> float:
    return _params(config).rear_reach


def corridor_line(scene: dict, config) -> tuple[np.ndarray, str, tuple | None]:
    """(centre line (M, 2) from the ego origin forward, source, `prepare_line` tables or None when straight):
    the scene's `path` if it has one, else the command's arc."""
    path = scene.get("path")
    v = max(float(scene["ego"]["speed"]), 0.0)
    if path is not None and len(path["points"]) >= 2:
        pts = np.asarray(path["points"], np.float64)
        line = extend_line(pts, _params(config).line_length)
        return line, str(path.get("source", "scene")), prepare_line(line, _rear_reach(config))
    command = scene["ego"]["command"]
    line, prepared = command_arc(command, v, config)
    return line, "arc" if command != "straight" else "straight", prepared


def extend_line(pts: np.ndarray, length: float) -> np.ndarray:
    """The polyline continued straight along its last segment until it is `length` m long (one PATH_STEP more:
    past its end a point projects onto that straight continuation either way)."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    total = float(seg.sum())
    if total >= length or seg[-1] <= 1e-9:
        return pts
    u = (pts[-1] - pts[-2]) / seg[-1]
    return np.concatenate([pts, (pts[-1] + u * (length - total + PATH_STEP))[None]], axis=0)


def prepare_line(line: np.ndarray, rear: float) -> tuple:
    """Per-segment tables of a centre line for `to_path_frame` (built once per line)."""
    # behind the ego the corridor runs straight back along the ego's own heading (+x)
    pts = np.concatenate([(line[0] - np.array([rear, 0.0]))[None], line], axis=0)
    a, d_ab = pts[:-1], np.diff(pts, axis=0)
    seg_len = np.maximum(np.hypot(d_ab[:, 0], d_ab[:, 1]), 1e-9)
    u = d_ab / seg_len[:, None]
    normal = np.stack([-u[:, 1], u[:, 0]], axis=1)
    s0 = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]]) - rear
    ends = np.zeros(len(a), bool)
    ends[[0, -1]] = True
    return (
        np.concatenate([u.T, normal.T], axis=1),
        np.concatenate([(a * u).sum(1), (a * normal).sum(1)]),
        seg_len,
        s0,
        ends,
        np.arctan2(u[:, 1], u[:, 0]),
    )


def to_path_frame(prepared: tuple, xy: np.ndarray):
    """Path coordinates of points `xy` (N, 2): (s arc length m, d lateral offset m, left +, theta path heading rad).

    `prepared` is `prepare_line(line, rear)` of a centre line (M, 2) that
    starts at the ego origin; the line runs straight back along the ego's
    heading by `rear` m (objects behind get s < 0) and straight on past its
    end. Each point takes its nearest segment.
    """
    proj, offs, seg_len, s0, ends, heading = prepared
    m = len(seg_len)
    both = xy @ proj - offs  # (N, 2M): m along each segment from its start, then m to its left
    along, cross = both[:, :m], both[:, m:]
    over = along - np.minimum(np.maximum(along, 0.0), seg_len)  # np.clip's wrapper costs more
    j = (over * over + cross * cross).argmin(axis=1)
    rows = np.arange(len(xy))
    along_j = along[rows, j]
    # on a segment s runs along it; past the first / last segment the straight continuation gives s
    s = s0[j] + np.where(ends[j], along_j, np.minimum(np.maximum(along_j, 0.0), seg_len[j]))
    return s, cross[rows, j], heading[j]


def path_objects(o: dict, prepared: tuple | None) -> dict:
    """The object columns in path coordinates: x -> s, y -> d, yaw and velocity relative to the path heading
    (`prepared` None: the straight corridor, where path and ego coordinates coincide)."""
    if prepared is None:
        return o
    s, d, theta = to_path_frame(prepared, np.array([o["x"], o["y"]]).T)
    c, sn = np.cos(theta), np.sin(theta)
    return dict(o, x=s, y=d, vx=o["vx"] * c + o["vy"] * sn, vy=-o["vx"] * sn + o["vy"] * c, yaw=o["yaw"] - theta)


ENTER_CHECK = np.array([0.0, 0.5, 1.0])  # fractions of the (first 2 s of the) predicted crossing at which it is checked


def _enters_curved(raw: dict, prepared: tuple, candidate: np.ndarray, t_enter, t_exit, hw: float) -> np.ndarray:
    """(n,) bool: of the `candidate` objects (entering by their path-frame velocity at their current arc
    length), those whose footprint, moved on straight in the ego frame, overlaps the curved corridor laterally at
    some time of the predicted crossing. The path-frame velocity is a linearisation at the object's s: oncoming
    traffic beside a turning corridor seems to cross it there while it drives past the ego's straight part."""
    idx = candidate.nonzero()[0]
    x, y, vx, vy, length, width, yaw = np.array([raw[k] for k in _COLS])[:, idx, None]  # (m, 1) each: one gather
    t_in = t_enter[idx, None]
    t = t_in + np.minimum(t_exit[idx, None] - t_in, 2.0) * ENTER_CHECK  # (m, k) s
    _, d, theta = to_path_frame(prepared, np.array([(x + vx * t).ravel(), (y + vy * t).ravel()]).T)
    rel = yaw - theta.reshape(t.shape)
    ey = 0.5 * (np.abs(np.sin(rel)) * length + np.abs(np.cos(rel)) * width)
    out = candidate.copy()
    out[idx] = (np.abs(d.reshape(t.shape)) - ey < hw).any(axis=1)
    return out


def geometry(scene: dict, config) -> dict:
    """What ranks the objects of a validated scene inside the range box and what the side bands need, in path
    coordinates: float / bool arrays (n,) (`index`: their positions in scene["objects"]); `slot_values` derives
    the rest for the kept ones (vectorised here only what every object needs: numpy's cost is per call)."""
    P = _params(config)
    objects = scene["objects"]
    table = _object_table(objects)
    x, y = table[:, 0], table[:, 1]
    v = max(float(scene["ego"]["speed"]), 0.0)  # reversing is not modelled
    line, source, prepared = corridor_line(scene, config)
    ego_front = P.ego_center_x + 0.5 * P.ego_length
    ego_rear = ego_front - P.ego_length
    # only objects inside the range box can become facts (and every side band lies inside it)
    in_range = (x > ego_rear - P.range_rear) & (x < ego_front + P.range_front) & (np.abs(y) <= P.range_lateral)
    index = in_range.nonzero()[0]  # (np.flatnonzero's wrapper costs 5 times more)
    raw = _object_arrays(table[index])
    o = path_objects(raw, prepared) if len(index) else raw
    hw_ego = 0.5 * P.ego_width
    hw = hw_ego + P.path_margin
    # rows: along the path (x), across it (y); (2, n) arrays halve the numpy calls
    cos_sin = np.abs(np.array([np.cos(o["yaw"]), np.sin(o["yaw"])]))
    half = 0.5 * (cos_sin * o["length"] + cos_sin[::-1] * o["width"])  # half extents along and across the path
    centre = np.array([o["x"], o["y"]])
    (xmin, ymin), (xmax, ymax) = lo, hi = centre - half, centre + half
    # free space between the object's and the ego's extents
    ego_lo, ego_hi = np.array([[ego_rear], [-hw_ego]]), np.array([[ego_front], [hw_ego]])
    gap_x, gap_y = np.maximum(np.maximum(lo - ego_hi, ego_lo - hi), 0.0)
    in_path = (ymin <= hw) & (ymax >= -hw) & (xmax > ego_rear) & (xmin < ego_front + P.path_length)
    in_path &= ~_clears_crossing(o, lo, hi, gap_x, v, ego_front, hw, P)
    d_stop = stopping_distance(v, config)
    box = (xmin, xmax, ymin, ymax)
    entering, times = _entering(o, box, gap_x, v, max(d_stop, v * P.entering_horizon), ego_front, hw, P)
    if prepared is not None and np.count_nonzero(entering):  # count_nonzero: faster than .any()
        entering &= _enters_curved(raw, prepared, entering, times[0], times[1], hw)
    band_x = (xmax > ego_rear) & (xmin < ego_front + P.side_clear_length) & ~in_path
    # a stopped vehicle beside the corridor, into the ego's lane, whose front end is still ahead within the
    # stopping distance: what stands in front of it (a pedestrian about to cross) is hidden from the ego
    near_edge = np.maximum(ymin - hw, -ymax - hw)
    vehicle = np.array([objects[i]["category"] == "vehicle" for i in index.tolist()], bool)
    still = np.hypot(o["vx"], o["vy"]) < P.moving_speed
    occluding = vehicle & still & ~in_path & ~entering & (near_edge <= P.occlusion_gap)
    occluding &= (xmax > ego_front) & (gap_x <= d_stop + P.stop_margin)
    side_band = (hw, hw + P.nudge_max + 0.5)
    occ_left = band_x & (ymax > side_band[0]) & (ymin < side_band[1])
    occ_right = band_x & (-ymin > side_band[0]) & (-ymax < side_band[1])
    return dict(
        dist=np.hypot(gap_x, gap_y),
        gap_x=gap_x,
        in_path=in_path,
        entering=entering,
        occluding=occluding,
        t_enter=times[0],
        box=box,
        raw=raw,
        path=o,
        index=index,
        side_clear_left=not np.count_nonzero(occ_left),
        side_clear_right=not np.count_nonzero(occ_right),
        d_stop=d_stop,
        v=v,
        s=o["x"],
        d=o["y"],
        # the arc of a command without a map is the bend the ego's speed allows: never sharp
        line=line,
        source=source,
        sharp=source not in ("arc", "straight") and sharp_curve(line, v, config),
        bend=None if source in ("arc", "straight") else path_bend(line, v, P),
    )


def _clears_crossing(o: dict, lo: np.ndarray, hi: np.ndarray, gap_x: np.ndarray, v: float, ego_front, hw, P):
    """(n,) bool: an object crossing the corridor ahead (moving across it more than twice as fast as along it)
    whose far edge leaves the corridor `crossing_clear_margin` s before the ego's front gets to it at the ego's
    speed: a crossing that will be over (a red-light runner 17 m ahead at 9 m/s across, the ego at 9 m/s)."""
    vx, vy = o["vx"], o["vy"]
    crossing = (np.abs(vy) >= P.moving_speed) & (np.abs(vy) > 2.0 * np.abs(vx)) & (lo[0] > ego_front)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_exit = np.where(vy > 0, (hw - lo[1]) / vy, (hi[1] + hw) / -vy)
    return crossing & (t_exit + P.crossing_clear_margin <= gap_x / max(v, 0.1))


def _entering(o: dict, box: tuple, gap_x: np.ndarray, v: float, reach: float, ego_front: float, hw: float, P):
    """(entering (n,) bool, (t_enter, t_exit) (n,) s) by the objects' path-frame lateral velocity: the near edge
    of an object beside the corridor ahead reaches it within the horizon, the ego gets there within it too
    (gap_x <= `reach`, and the object's own approach over the horizon where it comes towards the ego), and
    the object is still inside while the ego passes (a crossing that is over before the ego arrives is not),
    the ego arriving at its speed plus the object's speed towards it (an oncoming car drifting over the centre
    line meets the ego at both speeds: by the ego's alone its drift would seem over before they meet). The
    few candidates are tested in plain Python (the same float operations)."""
    xmin, xmax, ymin, ymax = box
    vy = o["vy"]
    # an object coming towards the ego meets it at both speeds: the ego "gets there" at the approach speed
    approach = v + np.maximum(-o["vx"], 0.0)
    reach = reach + (approach - v) * P.entering_horizon
    from_left = (ymin > hw) & (vy < -0.1)
    candidate = ((from_left | ((ymax < -hw) & (vy > 0.1))) & (xmax > ego_front) & (gap_x <= reach)).nonzero()[0]
    entering = np.zeros(len(gap_x), bool)
    times = np.full((2, len(gap_x)), np.inf)
    if len(candidate) == 0:
        return entering, times
    rows = np.array([ymin, ymax, vy, gap_x, xmax - xmin, from_left, approach]).T[candidate].tolist()  # np.stack: slower
    for i, (lo, hi, lat_v, gap, length, left, closing) in zip(candidate.tolist(), rows):
        # time for the near edge to reach the corridor, and for the far edge to leave it on the other side
        t_enter, t_exit = ((lo - hw) / -lat_v, (hi + hw) / -lat_v) if left else ((-hw - hi) / lat_v, (hw - lo) / lat_v)
        # the ego's front reaches the object's near end, and its rear passes the far end
        speed = max(closing, 0.1)
        t_arrive, t_pass = gap / speed, (gap + length + P.ego_length) / speed
        if t_enter <= P.entering_horizon and t_exit >= t_arrive and t_enter <= t_pass:
            entering[i] = True
            times[0, i], times[1, i] = t_enter, t_exit
    return entering, times


# One kept object's fact values before clipping (m, m/s, deg, s; closing: ego speed minus its speed along the path;
# ahead: its far end is past the ego's front; t_enter: s until it enters the corridor, inf unless entering).
Slot = collections.namedtuple(
    "Slot",
    "dist speed heading rel_pos attr ttc in_path entering within_stop "
    "passable_left passable_right evadable_left evadable_right gap_x closing ahead t_enter occluding",
)


def slot_values(g: dict, keep: np.ndarray, categories: list, P) -> list:
    """A `Slot` per kept object (`keep`: indices into `geometry`'s arrays, slot order; `categories`: theirs):
    speeds in m/s (along the path), heading in deg (ego frame), rel_pos / attr as REL_POS / ATTRIBUTES
    indices, ttc in s (inf: none). Plain Python on the few kept objects (numpy costs more per call); the float
    operations are those a vectorised version would do, in the same order (so the values are the same)."""
    if len(keep) == 0:
        return []
    o, raw, (xmin, xmax, ymin, ymax) = g["path"], g["raw"], g["box"]
    cols = (
        g["dist"],
        g["gap_x"],
        g["in_path"],
        g["entering"],
        g["t_enter"],
        g["occluding"],
        xmin,
        xmax,
        ymin,
        ymax,
        o["vx"],
        np.hypot(o["vx"], o["vy"]),
        raw["vx"],
        raw["vy"],
        raw["yaw"],
        np.hypot(raw["vx"], raw["vy"]),
    )
    v = g["v"]
    ego_front = P.ego_center_x + 0.5 * P.ego_length
    ego_rear = ego_front - P.ego_length
    hw = 0.5 * P.ego_width + P.path_margin
    out = []
    for category, row in zip(categories, np.array(cols).T[keep].tolist()):
        (
            dist,
            gap_x,
            in_path,
            entering,
            t_enter,
            occluding,
            x0,
            x1,
            y0,
            y1,
            vx,
            speed,
            raw_vx,
            raw_vy,
            yaw,
            raw_speed,
        ) = row
        in_path, entering = bool(in_path), bool(entering)
        closing = v - vx
        ttc = _ttc(gap_x, closing, x1 > ego_front, in_path, entering, t_enter, v, P)
        within_stop = (in_path or entering) and _within_stop(gap_x, closing, entering, v, vx, P)
        attr = 2 if category in STATIC_CATEGORIES else 0 if speed >= P.moving_speed else 1
        lat = 1 if y0 > hw else 2 if y1 < -hw else 0
        lon = 0 if x0 > ego_front else 2 if x1 < ego_rear else 1
        # headings stay in the ego frame: the direction an object moves (or faces) relative to the ego
        heading = _heading(math.atan2(raw_vy, raw_vx) if raw_speed >= P.moving_speed else yaw)
        out.append(
            Slot(
                dist,
                speed,
                heading,
                _SECTORS[lon][lat],
                attr,
                ttc,
                in_path,
                entering,
                within_stop,
                in_path and y1 + hw <= P.nudge_max,
                in_path and hw - y0 <= P.nudge_max,
                (in_path or entering) and y1 + hw <= P.evade_max,
                (in_path or entering) and hw - y0 <= P.evade_max,
                gap_x,
                closing,
                x1 > ego_front,
                t_enter,
                bool(occluding),
            )
        )
    return out


def _ttc(
    gap_x: float, closing: float, ahead: bool, in_path: bool, entering: bool, t_enter: float, v: float, P
) -> float:
    """s (inf: none): an object's time to collision at ego speed v (module docstring), `closing` = v minus its
    speed along the path, `ahead`: its far end past the ego's front."""
    ttc = gap_x / closing if closing > P.closing_min and ahead else math.inf
    if not in_path:
        ttc = max(t_enter, min(ttc, gap_x / max(v, 0.1))) if entering else math.inf
    return ttc


def _within_stop(gap_x: float, closing: float, entering: bool, v: float, vx: float, P) -> bool:
    """Whether an in-path or entering object lies within the relative stopping distance at ego speed v: what the
    ego needs to match the object's speed along the path (vx), reacting first; a lead at the ego's speed or
    pulling away needs none (it brakes no harder than the ego could)."""
    v_along = max(vx, 0.0)  # an oncoming object does not help
    d_rel = max(v - v_along, 0.0) * P.reaction_time + max(v * v - v_along * v_along, 0.0) / (2.0 * P.comfort_decel)
    return (closing > P.closing_min or entering) and gap_x <= d_rel + P.stop_margin


def _select(g: dict, k: int) -> np.ndarray:
    """Indices of the kept objects in slot order: in path, then entering, then nearest."""
    idx = np.arange(len(g["index"]))
    if len(idx) == 0:
        return idx
    key = np.lexsort((g["dist"][idx], ~g["entering"][idx], ~g["in_path"][idx]))
    return idx[key][:k]


def _clip_int(x: float, hi: int) -> int:
    # floor with a 1e-6 tolerance: 4.9999999 (float noise of an exact 5) reads 5 (comparisons: faster than min / max)
    f = math.floor(x + 1e-6)
    return 0 if f < 0 else hi if f > hi else f


def encode(scene: dict, config) -> Facts:
    """Facts of a *validated* scene (`scene.validate_scene`)."""
    P = _params(config)
    g = geometry(scene, config)
    keep = _select(g, int(P.max_objects))
    v = g["v"]
    command = scene["ego"]["command"]
    cur = speed_class(v, config)
    atoms, text, slots = [], [], []
    moving_ego = v >= P.moving_speed
    lead, lead_slot, lead_gap = None, None, math.inf
    kept = [scene["objects"][i] for i in g["index"][keep].tolist()]
    categories = [o["category"] for o in kept]
    hazards = []  # (category, Slot) of the kept in-path / entering objects
    for s, (cat, k) in enumerate(zip(categories, slot_values(g, keep, categories, P)), start=1):
        slots.append(kept[s - 1]["id"])
        if (k.in_path or k.entering) and not parked(cat, k, g):
            hazards.append((cat, k))
        dist = _clip_int(k.dist, MAX_DISTANCE)
        spd = _clip_int(round(k.speed), MAX_SPEED)
        pos = REL_POS[k.rel_pos]
        attr = ATTRIBUTES[k.attr]
        t = k.ttc * 10.0
        ttc = _clip_int(t, MAX_TTC) if t < MAX_TTC + 1 else "none"
        atoms += [
            ("o_cat", s, cat),
            ("o_dist", s, dist),
            ("o_speed", s, spd),
            ("o_head", s, k.heading),
            ("o_pos", s, pos),
            ("o_attr", s, attr),
            ("o_ttc", s, ttc),
        ]
        text.append(f"object({s},{cat},{dist},{spd},{k.heading},{pos},{attr},{ttc}).")
        for flag, name in (
            (k.in_path, "in_path"),
            (k.entering, "entering_path"),
            (k.within_stop, "within_stop"),
            (k.occluding, "occluding"),
        ):
            if flag:
                atoms.append((name, s))
                text.append(f"{name}({s}).")
        for flag, side in ((k.passable_left, "left"), (k.passable_right, "right")):
            if flag:
                atoms.append(("passable", s, side))
                text.append(f"passable({s},{side}).")
        for flag, side in ((k.evadable_left, "left"), (k.evadable_right, "right")):
            if flag:
                atoms.append(("evadable", s, side))
                text.append(f"evadable({s},{side}).")
        if k.in_path and cat in ("vehicle", "cyclist") and pos == "front" and k.gap_x < lead_gap:
            lead, lead_slot, lead_gap = k, s, k.gap_x
    if lead is not None:
        atoms.append(("lead", lead_slot))
        text.append(f"lead({lead_slot}).")
        if -lead.closing > P.closing_min and lead.attr == 0:
            atoms.append(("lead_pulling_away",))
            text.append("lead_pulling_away.")
        if moving_ego and lead.closing > P.closing_min and lead_gap / v * 10.0 < MAX_HEADWAY + 1:
            h = _clip_int(lead_gap / v * 10.0, MAX_HEADWAY)
            atoms.append(("headway", h))
            text.append(f"headway({h}).")
    bounding_lead = None if lead is None or parked(categories[lead_slot - 1], lead, g) else lead
    for name in unsafe_speeds(v, hazards, bounding_lead, config):
        atoms.append(("unsafe_speed", name))
        text.append(f"unsafe_speed({name}).")
    ev = _clip_int(round(v), MAX_SPEED)
    ds = _clip_int(g["d_stop"], MAX_STOP_DISTANCE)
    atoms += [("ego_speed", ev), ("command", command), ("current_speed", cur), ("stop_distance", ds)]
    text += [f"ego_speed({ev}).", f"command({command}).", f"current_speed({cur}).", f"stop_distance({ds})."]
    if g["sharp"]:
        atoms.append(("sharp_curve",))
        text.append("sharp_curve.")
    if g["bend"] is not None:
        atoms.append(("path_bends", g["bend"]))
        text.append(f"path_bends({g['bend']}).")
    for name in trend_facts(v, scene["ego"].get("acceleration"), P):
        atoms.append((name,))
        text.append(f"{name}.")
    for side in SIDES:
        if g[f"side_clear_{side}"]:
            atoms.append(("side_clear", side))
            text.append(f"side_clear({side}).")
    m = scene.get("map", {})
    for name in ("left_lane_free", "right_lane_free"):
        if m.get(name, False):
            atoms.append((name,))
            text.append(f"{name}.")
    if "speed_limit" in m:
        lim = _clip_int(round(m["speed_limit"]), MAX_SPEED)
        lc = limit_class(float(m["speed_limit"]), config)
        atoms += [("speed_limit", lim), ("limit_class", lc)]
        text += [f"speed_limit({lim}).", f"limit_class({lc})."]
    corridor = Corridor(source=g["source"], line=g["line"], s=g["s"][keep], d=g["d"][keep])
    return Facts(atoms=atoms, text=text, slots=slots, command=command, current_speed=cur, corridor=corridor)


def parked(category: str, k: Slot, g: dict) -> bool:
    """A stopped vehicle that reaches into the path by no more than a nudge on a side whose band is clear: the
    axioms pass it as a static obstacle (safety.lp A6a), so no speed is unsafe for it."""
    return (
        category == "vehicle"
        and k.in_path
        and k.attr == 1
        and ((k.passable_left and g["side_clear_left"]) or (k.passable_right and g["side_clear_right"]))
    )


def _bound_at(u: float, v: float, hazards: list, lead, config) -> int:
    """The lowest speed rank (SPEED_CLASSES index) the hazard axioms would bound the ego to at speed u (m/s),
    its facts recomputed at u: `hazards` are (category, Slot) of the in-path / entering objects at the current
    speed v, `lead` the lead's Slot or None. len(SPEED_CLASSES): no bound."""
    P = _params(config)
    ttc_emergency, ttc_safety = deciseconds(config.ttc_emergency), deciseconds(config.ttc_safety)
    bound = len(SPEED_CLASSES)
    for cat, k in hazards:
        vx = v - k.closing  # the object's speed along the path
        closing = u - vx
        if _within_stop(k.gap_x, closing, k.entering, u, vx, P) and (
            cat in VRU_CATEGORIES or (cat == "vehicle" and k.in_path and k.attr == 1)
        ):
            bound = min(bound, 1)  # A3 / A6: creep
        t = _ttc(k.gap_x, closing, k.ahead, k.in_path, k.entering, k.t_enter, u, P) * 10.0
        ds = _clip_int(t, MAX_TTC) if t < MAX_TTC + 1 else math.inf  # as `encode` states it (none past 6 s)
        if ds < ttc_emergency:
            bound = 0  # A1
        elif ds < ttc_safety:
            bound = min(bound, 2)  # A4: slow
    if lead is not None and u > 0.0 and u - (v - lead.closing) > P.closing_min:
        h = lead.gap_x / u * 10.0
        if h < MAX_HEADWAY + 1 and _clip_int(h, MAX_HEADWAY) < deciseconds(config.headway_min):
            bound = min(bound, 2)  # A5: slow
    return bound


def deciseconds(seconds) -> int:
    """A duration in the facts' resolution (ds), as the axioms' #const thresholds read it."""
    return int(round(float(seconds) * 10))


def unsafe_speeds(v: float, hazards: list, lead, config) -> list:
    """The speed classes above the current class of speed v whose nominal speed the hazard axioms would
    bound below that class (`_bound_at`)."""
    nominal = _params(config).nominal
    current = SPEED_CLASSES.index(speed_class(v, config))
    return [
        SPEED_CLASSES[r]
        for r in range(current + 1, len(SPEED_CLASSES))
        if _bound_at(nominal[r], v, hazards, lead, config) < r
    ]


def trend_facts(v: float, accel: float | None, P) -> tuple:
    """The names of the ego-trend facts at speed v (m/s) and measured acceleration (m/s^2, None: unknown)."""
    if accel is None:
        return ()
    out = []
    if accel >= P.trend_accel:
        out.append("ego_accelerating")
    if accel <= -P.trend_brake:
        out.append("ego_braking")
    if v >= P.moving_speed and accel < 0.0 and v <= -accel * P.trend_stop_time:
        out.append("ego_stopping")
    return tuple(out)


def external_domains(config) -> str:
    """`#external` declarations of every input atom the encoder can emit (the `base` program)."""
    k = int(config.max_objects)
    cats = ";".join(vocab.CATEGORIES)
    heads = ";".join(str(h) for h in HEADINGS)
    lines = [
        f"slot(1..{k}).",
        f"#external o_cat(S,C) : slot(S), C=({cats}).",
        f"#external o_dist(S,D) : slot(S), D=0..{MAX_DISTANCE}.",
        f"#external o_speed(S,V) : slot(S), V=0..{MAX_SPEED}.",
        f"#external o_head(S,H) : slot(S), H=({heads}).",
        f"#external o_pos(S,P) : slot(S), P=({';'.join(REL_POS)}).",
        f"#external o_attr(S,A) : slot(S), A=({';'.join(ATTRIBUTES)}).",
        f"#external o_ttc(S,T) : slot(S), T=(0..{MAX_TTC};none).",
        "#external in_path(S) : slot(S).",
        "#external entering_path(S) : slot(S).",
        "#external within_stop(S) : slot(S).",
        "#external occluding(S) : slot(S).",
        "#external lead(S) : slot(S).",
        "#external passable(S,D) : slot(S), D=(left;right).",
        "#external evadable(S,D) : slot(S), D=(left;right).",
        f"#external ego_speed(0..{MAX_SPEED}).",
        f"#external command(({';'.join(vocab.COMMANDS)})).",
        f"#external current_speed(({';'.join(SPEED_CLASSES)})).",
        f"#external headway(0..{MAX_HEADWAY}).",
        f"#external stop_distance(0..{MAX_STOP_DISTANCE}).",
        "#external left_lane_free.",
        "#external sharp_curve.",
        "#external lead_pulling_away.",
        "#external path_bends((left;right)).",
        "#external ego_accelerating.",
        "#external ego_braking.",
        "#external ego_stopping.",
        f"#external unsafe_speed(({';'.join(SPEED_CLASSES[1:])})).",
        "#external right_lane_free.",
        "#external side_clear((left;right)).",
        f"#external speed_limit(0..{MAX_SPEED}).",
        f"#external limit_class(({';'.join(SPEED_CLASSES)})).",
    ]
    return "\n".join(lines) + "\n"
