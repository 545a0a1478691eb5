"""Facts encoder: a validated scene -> small integer ASP facts.

All arithmetic (gaps, in-path tests, time-to-collision, headway, stopping
distance) happens here in numpy, so Clingo only compares small integers.
The fact predicates below are the whole vocabulary that rule bodies may use
(`FACT_PREDICATES`); units are stated per argument.

Geometry. The ego box is `ego_length` x `ego_width` with its centre
`ego_center_x` ahead of the origin. An object's box is projected onto the
ego axes (its axis-aligned extent after rotation by its yaw). Gaps are the
free space between the two extents along x and along y; `Distance` is
hypot(gap_x, gap_y). The ego's path is a straight corridor of half width
ego_width / 2 + path_margin from the ego's rear to `path_length` ahead of its
front; an object is *in path* when its lateral extent overlaps the corridor
and it lies in that span.

Time to collision (TTC) of an in-path object ahead: gap_x / (v_ego - vx)
when the closing speed exceeds 0.1 m/s, else none. An object outside the
corridor ahead is *entering* the path when its lateral velocity brings its
near edge into the corridor within `entering_horizon` s while the ego gets
there in that time (gap_x <= max(stopping distance, v_ego * horizon)); its
TTC is max(time to enter, gap_x / closing speed). TTC is in deciseconds,
and none above 6 s (`MAX_TTC`).

Stopping distance: v * reaction_time + v^2 / (2 * comfort_decel);
`within_stop(Id)` when an in-path or entering object's gap_x is at most the
stopping distance plus `stop_margin`. Headway to the lead vehicle (nearest
in-path vehicle or cyclist ahead) is gap_x / v_ego in deciseconds (only when
the ego moves).

Objects kept: inside the range box (range_front ahead, range_rear behind,
range_lateral either side), ranked in-path first, then entering, then by
distance; at most `max_objects`, named by slot 1..K in that order.
"""

from __future__ import annotations

import dataclasses
import math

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
    ("passable", 2): "passable(Id, Side): an in-path obstacle can be passed on Side (left|right) by a nudge",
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
    """

    atoms: list
    text: list
    slots: list
    command: str
    current_speed: str

    def program(self) -> str:
        return "\n".join(self.text)


_PARAMS: dict = {}


def _cfg(config, key):
    # ConfigDict lookups are slow on the per-frame path: read each config's floats once
    # (keyed by the config's id and its JSON, so a changed config is re-read).
    cache = _PARAMS.get(id(config))
    if cache is None or cache[0] is not config:
        cache = _PARAMS[id(config)] = (config, {})
    vals = cache[1]
    if key not in vals:
        vals[key] = float(config[key])
    return vals[key]


def speed_class(v: float, config) -> str:
    """The speed class whose nominal speed is nearest below the midpoint to the next one."""
    nominal = [0.0, _cfg(config, "speed_creep"), _cfg(config, "speed_slow"), _cfg(config, "speed_normal"), _cfg(config, "speed_fast")]
    for i in range(len(nominal) - 1):
        if v < 0.5 * (nominal[i] + nominal[i + 1]):
            return SPEED_CLASSES[i]
    return SPEED_CLASSES[-1]


def limit_class(limit: float, config) -> str:
    """Fastest speed class whose nominal speed does not exceed the limit (m/s)."""
    nominal = [0.0, _cfg(config, "speed_creep"), _cfg(config, "speed_slow"), _cfg(config, "speed_normal"), _cfg(config, "speed_fast")]
    best = "zero"
    for name, v in zip(SPEED_CLASSES, nominal):
        if v <= limit + 1e-6:
            best = name
    return best


def stopping_distance(v: float, config) -> float:
    """m: reaction distance plus braking distance at the comfortable deceleration."""
    return v * _cfg(config, "reaction_time") + v * v / (2.0 * _cfg(config, "comfort_decel"))


def _heading_deg(rad: np.ndarray) -> np.ndarray:
    deg = np.degrees(np.arctan2(np.sin(rad), np.cos(rad)))
    q = np.round(deg / HEADING_STEP).astype(np.int64) * HEADING_STEP
    return np.where(q <= -180, q + 360, q)


_COLS = ("x", "y", "vx", "vy", "length", "width", "yaw")


def _object_arrays(objects: list) -> dict:
    table = np.array([[o[k] for k in _COLS] for o in objects], np.float64).reshape(len(objects), len(_COLS))
    cols = {k: table[:, i] for i, k in enumerate(_COLS)}
    cols["cat"] = np.array([_CAT_CODE[o["category"]] for o in objects], np.int64)
    return cols


_CAT_CODE = {c: i for i, c in enumerate(vocab.CATEGORIES)}
_STATIC_CODES = np.array([vocab.CATEGORIES.index(c) for c in STATIC_CATEGORIES])


def geometry(scene: dict, config) -> dict:
    """Per-object derived quantities (float arrays (N,)) of a validated scene."""
    o = _object_arrays(scene["objects"])
    v = max(float(scene["ego"]["speed"]), 0.0)  # reversing is not modelled
    ego_front = _cfg(config, "ego_center_x") + 0.5 * _cfg(config, "ego_length")
    ego_rear = ego_front - _cfg(config, "ego_length")
    hw_ego = 0.5 * _cfg(config, "ego_width")
    hw = hw_ego + _cfg(config, "path_margin")
    c, s = np.abs(np.cos(o["yaw"])), np.abs(np.sin(o["yaw"]))
    ex = 0.5 * (c * o["length"] + s * o["width"])  # half extent along ego x
    ey = 0.5 * (s * o["length"] + c * o["width"])  # half extent along ego y
    xmin, xmax, ymin, ymax = o["x"] - ex, o["x"] + ex, o["y"] - ey, o["y"] + ey
    gap_x = np.maximum(np.maximum(xmin - ego_front, ego_rear - xmax), 0.0)
    gap_y = np.maximum(np.maximum(ymin - hw_ego, -hw_ego - ymax), 0.0)
    dist = np.hypot(gap_x, gap_y)
    front, rear = xmin > ego_front, xmax < ego_rear
    left, right = ymin > hw, ymax < -hw
    centre = ~left & ~right
    in_span = (xmax > ego_rear) & (xmin < ego_front + _cfg(config, "path_length"))
    in_path = centre & in_span & ~rear
    speed = np.hypot(o["vx"], o["vy"])
    closing = v - o["vx"]
    with np.errstate(divide="ignore", invalid="ignore"):
        ttc = np.where((closing > 0.1) & (xmax > ego_front), gap_x / closing, np.inf)
        # Lateral entry: time for the near edge to reach the corridor.
        t_enter = np.where(left & (o["vy"] < -0.1), (ymin - hw) / -o["vy"],
                           np.where(right & (o["vy"] > 0.1), (-hw - ymax) / o["vy"], np.inf))
    d_stop = stopping_distance(v, config)
    horizon = _cfg(config, "entering_horizon")
    reach = max(d_stop, v * horizon)
    entering = ~in_path & (xmax > ego_front) & (t_enter <= horizon) & (gap_x <= reach)
    ttc = np.where(in_path, ttc, np.where(entering, np.maximum(t_enter, ttc), np.inf))
    within_stop = (in_path | entering) & (gap_x <= d_stop + _cfg(config, "stop_margin"))
    is_static_cat = (o["cat"] == _STATIC_CODES[0]) | (o["cat"] == _STATIC_CODES[1])
    moving = (speed >= _cfg(config, "moving_speed")) & ~is_static_cat
    attr = np.where(is_static_cat, 2, np.where(moving, 0, 1))
    lat = np.where(left, 1, np.where(right, 2, 0))
    lon = np.where(front, 0, np.where(rear, 2, 1))
    # sector table [lon][lat] -> REL_POS index; beside & centre is an overlap: treat as front.
    table = np.array([[0, 1, 2], [0, 3, 4], [5, 6, 7]])
    rel = table[lon, lat]
    heading = _heading_deg(np.where(speed >= _cfg(config, "moving_speed"), np.arctan2(o["vy"], o["vx"]), o["yaw"]))
    nudge = _cfg(config, "nudge_max")
    passable_left = in_path & (ymax + hw <= nudge)
    passable_right = in_path & (hw - ymin <= nudge)
    band_x = (xmax > ego_rear) & (xmin < ego_front + _cfg(config, "side_clear_length"))
    side_band = (hw, hw + nudge + 0.5)
    occ_left = band_x & (ymax > side_band[0]) & (ymin < side_band[1]) & ~in_path
    occ_right = band_x & (-ymin > side_band[0]) & (-ymax < side_band[1]) & ~in_path
    inside = (o["x"] > ego_rear - _cfg(config, "range_rear")) & (o["x"] < ego_front + _cfg(config, "range_front")) & (
        np.abs(o["y"]) <= _cfg(config, "range_lateral"))
    return dict(
        cat=o["cat"], dist=dist, gap_x=gap_x, speed=speed, heading=heading, rel=rel, attr=attr, ttc=ttc,
        in_path=in_path, entering=entering, within_stop=within_stop, passable_left=passable_left,
        passable_right=passable_right, inside=inside, side_clear_left=not occ_left.any(),
        side_clear_right=not occ_right.any(), d_stop=d_stop, v=v,
    )


def _select(g: dict, k: int) -> np.ndarray:
    """Indices of the kept objects in slot order: in path, then entering, then nearest."""
    idx = np.flatnonzero(g["inside"])
    if len(idx) == 0:
        return idx
    key = np.lexsort((g["dist"][idx], ~g["entering"][idx], ~g["in_path"][idx]))
    return idx[key][:k]


def _clip_int(x: float, hi: int) -> int:
    # floor with a 1e-6 tolerance: 4.9999999 (float noise of an exact 5) reads 5
    return int(min(max(math.floor(x + 1e-6), 0), hi))


def encode(scene: dict, config) -> Facts:
    """Facts of a *validated* scene (`scene.validate_scene`)."""
    g = geometry(scene, config)
    keep = _select(g, int(_cfg(config, "max_objects")))
    v = g["v"]
    command = scene["ego"]["command"]
    cur = speed_class(v, config)
    atoms, text, slots = [], [], []
    moving_ego = v >= _cfg(config, "moving_speed")
    lead_slot, lead_gap = None, math.inf
    for s, j in enumerate(keep, start=1):
        slots.append(scene["objects"][j]["id"])
        cat = vocab.CATEGORIES[int(g["cat"][j])]
        dist = _clip_int(g["dist"][j], MAX_DISTANCE)
        spd = _clip_int(round(float(g["speed"][j])), MAX_SPEED)
        head = int(g["heading"][j])
        pos = REL_POS[int(g["rel"][j])]
        attr = ATTRIBUTES[int(g["attr"][j])]
        t = float(g["ttc"][j]) * 10.0
        ttc = _clip_int(t, MAX_TTC) if t < MAX_TTC + 1 else "none"
        atoms += [("o_cat", s, cat), ("o_dist", s, dist), ("o_speed", s, spd), ("o_head", s, head),
                  ("o_pos", s, pos), ("o_attr", s, attr), ("o_ttc", s, ttc)]
        text.append(f"object({s},{cat},{dist},{spd},{head},{pos},{attr},{ttc}).")
        for flag, name in (("in_path", "in_path"), ("entering", "entering_path"), ("within_stop", "within_stop")):
            if g[flag][j]:
                atoms.append((name, s))
                text.append(f"{name}({s}).")
        for side in SIDES:
            if g[f"passable_{side}"][j]:
                atoms.append(("passable", s, side))
                text.append(f"passable({s},{side}).")
        if g["in_path"][j] and cat in ("vehicle", "cyclist") and pos == "front" and g["gap_x"][j] < lead_gap:
            lead_slot, lead_gap = s, float(g["gap_x"][j])
    if lead_slot is not None:
        atoms.append(("lead", lead_slot))
        text.append(f"lead({lead_slot}).")
        if moving_ego and lead_gap / v * 10.0 < MAX_HEADWAY + 1:
            h = _clip_int(lead_gap / v * 10.0, MAX_HEADWAY)
            atoms.append(("headway", h))
            text.append(f"headway({h}).")
    ev = _clip_int(round(v), MAX_SPEED)
    ds = _clip_int(g["d_stop"], MAX_STOP_DISTANCE)
    atoms += [("ego_speed", ev), ("command", command), ("current_speed", cur), ("stop_distance", ds)]
    text += [f"ego_speed({ev}).", f"command({command}).", f"current_speed({cur}).", f"stop_distance({ds})."]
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
    return Facts(atoms=atoms, text=text, slots=slots, command=command, current_speed=cur)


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
        "#external lead(S) : slot(S).",
        "#external passable(S,D) : slot(S), D=(left;right).",
        f"#external ego_speed(0..{MAX_SPEED}).",
        f"#external command(({';'.join(vocab.COMMANDS)})).",
        f"#external current_speed(({';'.join(SPEED_CLASSES)})).",
        f"#external headway(0..{MAX_HEADWAY}).",
        f"#external stop_distance(0..{MAX_STOP_DISTANCE}).",
        "#external left_lane_free.",
        "#external right_lane_free.",
        "#external side_clear((left;right)).",
        f"#external speed_limit(0..{MAX_SPEED}).",
        f"#external limit_class(({';'.join(SPEED_CLASSES)})).",
    ]
    return "\n".join(lines) + "\n"
