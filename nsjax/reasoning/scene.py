"""The scene contract: one JSON form for the Python API, the CLI and the precompute.

A scene is in the current ego frame (x forward, y left, metres, m/s, rad):

    {"ego": {"speed": 6.9, "command": "straight", "acceleration": -0.4},
     "objects": [{"id": "p1", "category": "pedestrian", "x": 4.5, "y": 0.3,
                  "vx": 0.0, "vy": -1.2, "length": 0.7, "width": 0.7, "yaw": -1.57}],
     "map": {"left_lane_free": true, "right_lane_free": false, "speed_limit": 13.9}}

Required: `ego.speed` (m/s), `ego.command` (`vocab.COMMANDS`), and for each
object `category` (`vocab.CATEGORIES`), `x`, `y`. Optional: `ego.acceleration`
(m/s^2 along the ego's heading, measured from its recent past, e.g. its timed
past poses (`ego_acceleration`); absent: unknown, no trend facts), `objects`
(default none), object `id` (default its index), `vx`, `vy` (default 0,
absolute velocity in ego axes), `length`, `width` (default a typical size of
the category), `yaw` (default the direction of motion, else 0); `map` and
each of its fields (`left_lane_free`, `right_lane_free`: bool, unknown means
not free; `speed_limit`: m/s); top-level `token` (sample token); top-level
`path`, the centre line of the path the ego will drive for its command,
`{"points": [[x, y], ...], "source": "map"}` (at least 2 finite points,
ego frame, from near the ego forward; `source` a free label, default
"scene"): the corridor of the in-path tests follows it (without it, a
bicycle-model arc for the command; see `nsjax.reasoning.facts`). Unknown
fields are errors, so a typo never passes silently.

Categories from nuScenes classes (`nsjax.data.categories` implements it):
vehicle.{car,truck,bus.*,construction,emergency.*,trailer} -> vehicle;
vehicle.{bicycle,motorcycle} -> cyclist; human.pedestrian.* -> pedestrian;
movable_object.barrier -> barrier; movable_object.trafficcone -> traffic_cone;
animal, debris, pushable_pullable, bicycle_rack and anything else -> other.
"""

from __future__ import annotations

import math
import pathlib

import numpy as np

from nsjax import io, vocab
from nsjax.data import geometry
from nsjax.errors import UserError


class SceneError(UserError, ValueError):
    """A scene does not follow the contract; the message names the field."""


# Typical footprint (length, width) in m when a scene omits the size.
DEFAULT_SIZE = {
    "vehicle": (4.6, 1.9),
    "pedestrian": (0.7, 0.7),
    "cyclist": (1.8, 0.7),
    "barrier": (2.0, 0.5),
    "traffic_cone": (0.4, 0.4),
    "other": (1.0, 1.0),
}
_EGO_FIELDS = {"speed", "command", "acceleration"}
_OBJECT_FIELDS = {"id", "category", "x", "y", "vx", "vy", "length", "width", "yaw"}
_MAP_FIELDS = {"left_lane_free", "right_lane_free", "speed_limit"}
_TOP_FIELDS = {"ego", "objects", "map", "token", "path"}
_PATH_FIELDS = {"points", "source"}
MAX_PATH_POINTS = 256
# |value| bound of every number (m, m/s, rad): far past any real scene, and small enough that squares
# and products in the encoder stay finite (1e308 passed `isfinite` and overflowed in the stop distance).
NUMBER_LIMIT = 1e6


def _number(value, where: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneError(f"{where} must be a number, got {type(value).__name__} {value!r}")
    try:
        v = float(value)
    except OverflowError:  # an integer too large for a float
        raise SceneError(
            f"{where} must be within +-{NUMBER_LIMIT:g}, got an integer of {len(str(value))} digits"
        ) from None
    if not math.isfinite(v):
        raise SceneError(f"{where} must be finite, got {value!r}")
    if abs(v) > NUMBER_LIMIT:
        raise SceneError(f"{where} must be within +-{NUMBER_LIMIT:g}, got {value!r}")
    if positive and v <= 0:
        raise SceneError(f"{where} must be > 0, got {value!r}")
    return v


def _unknown(d: dict, allowed: set, where: str) -> None:
    extra = sorted(set(d) - allowed)
    if extra:
        raise SceneError(f"{where}: unknown field {extra[0]!r} (allowed: {', '.join(sorted(allowed))})")


def _choice(value, table, where: str) -> str:
    if value not in table:
        raise SceneError(f"{where} must be one of {list(table)}, got {value!r}")
    return value


def validate_scene(scene) -> dict:
    """Checks a scene against the contract and returns it normalised (defaults filled, floats)."""
    if not isinstance(scene, dict):
        raise SceneError(f"scene must be a JSON object, got {type(scene).__name__}")
    _unknown(scene, _TOP_FIELDS, "scene")
    ego = scene.get("ego")
    if not isinstance(ego, dict):
        raise SceneError("ego: required object with 'speed' and 'command'")
    _unknown(ego, _EGO_FIELDS, "ego")
    for f in ("speed", "command"):
        if f not in ego:
            raise SceneError(f"ego.{f} is required")
    out_ego = {
        "speed": _number(ego["speed"], "ego.speed"),
        "command": _choice(ego["command"], vocab.COMMANDS, "ego.command"),
    }
    if ego.get("acceleration") is not None:
        out_ego["acceleration"] = _number(ego["acceleration"], "ego.acceleration")

    objects = scene.get("objects", [])
    if not isinstance(objects, list):
        raise SceneError(f"objects must be a list, got {type(objects).__name__}")
    out_objects, seen = [], set()
    for i, o in enumerate(objects):
        where = f"objects[{i}]"
        if not isinstance(o, dict):
            raise SceneError(f"{where} must be an object, got {type(o).__name__}")
        _unknown(o, _OBJECT_FIELDS, where)
        for f in ("category", "x", "y"):
            if f not in o:
                raise SceneError(f"{where}.{f} is required")
        cat = _choice(o["category"], vocab.CATEGORIES, f"{where}.category")
        oid = o.get("id", str(i))
        if isinstance(oid, bool) or not isinstance(oid, (str, int)):
            raise SceneError(f"{where}.id must be a string or integer, got {oid!r}")
        oid = str(oid)
        if oid in seen:
            raise SceneError(f"{where}.id {oid!r} is not unique")
        seen.add(oid)
        rec = {"id": oid, "category": cat}
        for f in ("x", "y"):
            rec[f] = _number(o[f], f"{where}.{f}")
        for f in ("vx", "vy"):
            rec[f] = _number(o.get(f, 0.0), f"{where}.{f}")
        dl, dw = DEFAULT_SIZE[cat]
        rec["length"] = _number(o.get("length", dl), f"{where}.length", positive=True)
        rec["width"] = _number(o.get("width", dw), f"{where}.width", positive=True)
        if "yaw" in o:
            rec["yaw"] = _number(o["yaw"], f"{where}.yaw")
        else:
            rec["yaw"] = math.atan2(rec["vy"], rec["vx"]) if math.hypot(rec["vx"], rec["vy"]) > 0 else 0.0
        out_objects.append(rec)

    m = scene.get("map", {})
    if m is None:
        m = {}
    if not isinstance(m, dict):
        raise SceneError(f"map must be an object, got {type(m).__name__}")
    _unknown(m, _MAP_FIELDS, "map")
    out_map = {}
    for f in ("left_lane_free", "right_lane_free"):
        if f in m:
            if not isinstance(m[f], bool):
                raise SceneError(f"map.{f} must be true or false, got {m[f]!r}")
            out_map[f] = m[f]
    if "speed_limit" in m and m["speed_limit"] is not None:
        out_map["speed_limit"] = _number(m["speed_limit"], "map.speed_limit", positive=True)
    out = {"ego": out_ego, "objects": out_objects, "map": out_map}
    if scene.get("path") is not None:
        out["path"] = _validate_path(scene["path"])
    if "token" in scene:
        if not isinstance(scene["token"], str):
            raise SceneError(f"token must be a string, got {scene['token']!r}")
        out["token"] = scene["token"]
    return out


def _validate_path(path) -> dict:
    if not isinstance(path, dict):
        raise SceneError(f"path must be an object with 'points', got {type(path).__name__}")
    _unknown(path, _PATH_FIELDS, "path")
    pts = path.get("points")
    if not isinstance(pts, list) or not 2 <= len(pts) <= MAX_PATH_POINTS:
        raise SceneError(
            f"path.points must be a list of 2 to {MAX_PATH_POINTS} [x, y] points, got "
            f"{len(pts) if isinstance(pts, list) else type(pts).__name__}"
        )
    out = []
    for i, p in enumerate(pts):
        if not isinstance(p, (list, tuple)) or len(p) != 2:
            raise SceneError(f"path.points[{i}] must be [x, y], got {p!r}")
        out.append([_number(p[0], f"path.points[{i}][0]"), _number(p[1], f"path.points[{i}][1]")])
    for i in range(1, len(out)):
        if math.hypot(out[i][0] - out[i - 1][0], out[i][1] - out[i - 1][1]) < 1e-6:
            raise SceneError(f"path.points[{i}] repeats the point before it")
    source = path.get("source", "scene")
    if not isinstance(source, str) or source in ("arc", "straight"):
        raise SceneError(f"path.source must be a string other than 'arc' / 'straight' (reserved), got {source!r}")
    return {"points": out, "source": source}


def load_scene(path) -> dict:
    """Reads and validates a scene JSON file; errors name the file."""
    path = pathlib.Path(path)
    try:
        raw = io.loads_json(path.read_text())
    except OSError as e:
        raise SceneError(f"{path}: cannot read ({e.strerror})") from e
    except io.DuplicateKeyError as e:  # json would keep the last copy: the scene is ambiguous
        raise SceneError(f"{path}: {e} in a JSON object (the scene is ambiguous)") from None
    except ValueError as e:  # UnicodeDecodeError included
        raise SceneError(f"{path}: not valid JSON ({e})") from e
    except RecursionError:
        raise SceneError(f"{path}: not valid JSON (nested too deeply)") from None
    try:
        return validate_scene(raw)
    except SceneError as e:
        raise SceneError(f"{path}: {e}") from e


# --- from a store sample -------------------------------------------------------

LANE_BAND = (1.8, 5.4)  # m: band of the adjacent lane (3.6 m lanes) beside the ego's lane centre, for lane-free tests
LANE_FREE_SPAN = (-10.0, 30.0)  # m: x span that must be empty for the adjacent lane to count as free
LANE_CLEAR_AHEAD = 10.0  # m: a car this far ahead in the next lane, at least as fast as the ego, leaves it free
LANE_GAP_TIME = 3.0  # s: behind, the lane must also be empty of cars that would close in on the ego within this
LANE_BESIDE = (1.75, 5.25)  # m: |y| of the centre line of a lane beside the ego (half a lane to one and a half)


def _lane_present(points: np.ndarray, valid: np.ndarray, kind: np.ndarray, side: float) -> bool:
    """Whether a lane centreline of the ego's direction runs beside the ego on `side` (+1 left, -1 right): a
    segment of one (points in driving order) LANE_BESIDE m to that side, from 5 m behind to 15 m ahead, heading
    within 60 deg of the ego (the oncoming lane beside the ego is no lane to change into). From half a lane:
    halfway through a lane change the lane it moves to is still beside it."""
    centre = kind == vocab.MAP_KINDS.index("lane_centerline")
    pts, ok = points[centre][..., :2], valid[centre]
    if pts.shape[1] < 2:
        return False
    seg = pts[:, 1:] - pts[:, :-1]  # (L, N - 1, 2)
    mid = 0.5 * (pts[:, 1:] + pts[:, :-1])
    y = mid[..., 1] * side
    ahead = seg[..., 0] > 0.5 * np.hypot(seg[..., 0], seg[..., 1])  # cos(heading) > cos(60 deg)
    near = (mid[..., 0] > -5.0) & (mid[..., 0] < 15.0) & (y > LANE_BESIDE[0]) & (y < LANE_BESIDE[1])
    return bool((near & ahead & ok[:, 1:] & ok[:, :-1]).any())


def _leaves(sample):
    """Getter of a sample's leaves by dotted key: an `nsjax.types.Sample`, or a store record dict of them."""
    if isinstance(sample, dict):

        def get(key):
            try:
                return sample[key]
            except KeyError:
                raise SceneError(f"store record lacks field {key!r}") from None

        return get

    def get(key):
        v = sample
        for part in key.split("."):
            v = getattr(v, part)
        return v

    return get


def _optional(get, key):
    try:
        return get(key)
    except (SceneError, AttributeError):
        return None


HISTORY_DT = (
    vocab.KEYFRAME_DT
)  # s: the last history pose lies one keyframe (2 Hz) back (where the sample has no pose times)


def _history_dt(history_time, history_valid):
    """(..., H) s between consecutive history poses and from the last one to now (> 0), from the poses' own
    timestamps where given (nuScenes keyframes are 0.4-0.6 s apart), else HISTORY_DT each."""
    hv = np.asarray(history_valid, bool)
    if history_time is None:
        return np.full(hv.shape, HISTORY_DT)
    t = np.concatenate([np.asarray(history_time, np.float64), np.zeros(hv.shape[:-1] + (1,))], axis=-1)
    dt = np.diff(t, axis=-1)
    return np.where(np.isfinite(dt) & (dt > 1e-3), dt, HISTORY_DT)


def ego_speed(speed, speed_valid, history_xy, history_valid, history_time=None) -> np.ndarray | float:
    """m/s the engine takes as the ego's speed: the ego status where valid, else the distance from the last
    history pose over its time before now (`history_time`, s, negative; HISTORY_DT without it), else 0 (no
    past: `ego_speed_known` is False); works on one sample or on stacked arrays (leading N)."""
    speed = np.asarray(speed, np.float64)
    hx = np.asarray(history_xy, np.float64)
    dt = _history_dt(history_time, history_valid)
    from_history = np.hypot(hx[..., -1, 0], hx[..., -1, 1]) / dt[..., -1]
    out = np.where(
        np.asarray(speed_valid, bool), speed, np.where(np.asarray(history_valid, bool)[..., -1], from_history, 0.0)
    )
    out = np.where(np.isfinite(out), out, 0.0)
    return float(out) if out.ndim == 0 else out


def ego_speed_known(speed_valid, history_valid) -> np.ndarray | bool:
    """Whether `ego_speed` measured the speed (ego status, or a past pose), rather than assuming 0."""
    out = np.asarray(speed_valid, bool) | np.asarray(history_valid, bool)[..., -1]
    return bool(out) if out.ndim == 0 else out


def ego_acceleration(history_xy, history_valid, history_time=None) -> np.ndarray | float:
    """m/s^2: the ego's measured acceleration from its timed past poses, NaN where fewer than two exist.

    The speeds over the last two pose intervals (the last history pose to
    now, the one before to it) differ by a over the time between the
    intervals' midpoints: a = (v_last - v_before) / ((dt_last + dt_before) / 2).
    One sample or stacked arrays (leading N).
    """
    hx = np.asarray(history_xy, np.float64)
    hv = np.asarray(history_valid, bool)
    if hx.shape[-2] < 2:
        out = np.full(hx.shape[:-2], np.nan)
        return float(out) if out.ndim == 0 else out
    dt = _history_dt(history_time, hv)
    last = np.hypot(hx[..., -1, 0], hx[..., -1, 1]) / dt[..., -1]
    before = np.hypot(hx[..., -1, 0] - hx[..., -2, 0], hx[..., -1, 1] - hx[..., -2, 1]) / dt[..., -2]
    out = np.where(hv[..., -1] & hv[..., -2], (last - before) / (0.5 * (dt[..., -1] + dt[..., -2])), np.nan)
    out = np.where(np.isfinite(out), out, np.nan)
    return float(out) if out.ndim == 0 else out


def scene_from_sample(sample) -> dict:
    """The scene contract for one store sample (`nsjax.types.Sample`, numpy leaves, no batch dims).

    `sample` may also be the store's raw record (`SampleStore.record(i)`, a
    dict keyed "agents.valid", ...), which skips building the dataclass (the
    precompute's hot path). Objects are the sample's valid agents. The map part is derived: an
    adjacent lane is free when a lane centreline of the ego's direction runs beside the ego on that
    side (`_lane_present`: 1.75-5.25 m off, from 5 m behind to 15 m ahead) and no
    agent occupies that lane band (1.8-5.4 m beside the centre line of the ego's lane, in its frame:
    `_in_lane_frame`) from 10 m behind (further for one closing in: `LANE_GAP_TIME`) to 30 m ahead
    (one more than 10 m ahead that drives away at least as fast as the ego does not). nuScenes
    has no speed limits, so `speed_limit` is left out. The ego speed is
    `ego_speed`'s, its acceleration `ego_acceleration`'s (left out with
    fewer than two past poses); `path` is `lane_path`'s for the command
    (when the ego is on a lane of the map).
    """
    get = _leaves(sample)
    valid = np.asarray(get("agents.valid"), bool)
    if valid.ndim != 1:
        raise SceneError(f"scene_from_sample takes one sample; agents.valid has shape {valid.shape}")
    centre = np.asarray(get("agents.boxes.center"), np.float64)
    size = np.asarray(get("agents.boxes.size"), np.float64)
    yaw = np.asarray(get("agents.boxes.yaw"), np.float64)
    vel = np.asarray(get("agents.velocity"), np.float64)
    cat = np.asarray(get("agents.category"))
    # an agent with any non-finite field is dropped rather than failing the frame
    valid = (
        valid & np.isfinite(centre).all(-1) & np.isfinite(size).all(-1) & np.isfinite(yaw) & np.isfinite(vel).all(-1)
    )
    idx = np.flatnonzero(valid)
    centre, size, yaw, vel, cat = centre[idx], np.maximum(size[idx], 0.1), yaw[idx], vel[idx], cat[idx]
    names = [vocab.CATEGORIES[int(c)] if 0 <= int(c) < len(vocab.CATEGORIES) else "other" for c in cat]
    table = np.concatenate([centre, vel, size, yaw[:, None]], axis=1).tolist()
    # Built directly in the normalised form of validate_scene (every value is a finite float by construction).
    objects = [
        {
            "id": str(int(j)),
            "category": n,
            "x": r[0],
            "y": r[1],
            "vx": r[2],
            "vy": r[3],
            "length": r[4],
            "width": r[5],
            "yaw": r[6],
        }
        for j, n, r in zip(idx, names, table)
    ]
    hxy, hvalid, htime = get("ego_history.xy"), get("ego_history.valid"), _optional(get, "ego_history.time")
    speed = ego_speed(get("ego_state.speed"), get("ego_state.valid"), hxy, hvalid, htime)
    accel = ego_acceleration(hxy, hvalid, htime)
    points, pvalid, kind = (
        np.asarray(get("map.points")),
        np.asarray(get("map.valid"), bool),
        np.asarray(get("map.kind")),
    )
    command = int(np.asarray(get("command")))
    if not 0 <= command < len(vocab.COMMANDS):
        raise SceneError(f"sample command code {command} out of range")
    route = lane_route(points, pvalid, kind, vocab.COMMANDS[command])
    along, across, v_along = _in_lane_frame(centre[:, :2], vel[:, :2], route)
    # from behind, also one that closes in on the ego within LANE_GAP_TIME (a car coming up the next lane at
    # 7 m/s, 11.6 m behind an ego at 3.8 m/s, met it halfway through its change)
    rear = LANE_FREE_SPAN[0] - LANE_GAP_TIME * np.maximum(v_along - speed, 0.0)
    in_x = (along > rear) & (along < LANE_FREE_SPAN[1])
    # ... but for one ahead by more than LANE_CLEAR_AHEAD that drives away from the ego at least as fast: the
    # gap it leaves only grows (a faster car passing in the next lane does not hold a lane change for 30 m)
    in_x &= ~((along > LANE_CLEAR_AHEAD) & (v_along >= speed))
    free = {}
    for name, side in (("left_lane_free", 1.0), ("right_lane_free", -1.0)):
        y = across * side
        occupied = bool((in_x & (y > LANE_BAND[0]) & (y < LANE_BAND[1])).any())
        free[name] = _lane_present(points, pvalid, kind, side) and not occupied
    out = {"ego": {"speed": speed, "command": vocab.COMMANDS[command]}, "objects": objects, "map": free}
    if math.isfinite(accel):
        out["ego"]["acceleration"] = accel
    if route is not None:
        out["path"] = {"points": _offset_line(*route).tolist(), "source": "map"}
    return out


def _in_lane_frame(xy: np.ndarray, vel: np.ndarray, route) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(along, across) m of points (N, 2) of the ego frame and the speed along (N,) of velocities (N, 2), in the
    frame of the lane the ego is on: from the ego's projection on its centre line (`lane_route`), along the
    lane's heading there and to its left; without a lane, the ego frame's own. The adjacent lanes' bands are the
    lane's, not the ego's: an ego halfway through a lane change, or yawed towards the next lane, would see the
    car it passes, or one parked at the kerb, in the lane it moves to."""
    line = None if route is None else route[0]
    step = None if line is None else np.linalg.norm(line[1:] - line[0], axis=1)
    if step is None or not (step > 1e-6).any():
        return xy[:, 0], xy[:, 1], vel[:, 0]
    ahead = line[1 + int(np.argmax(step > 1e-6))]  # the line may start with the ego's projection twice
    heading = math.atan2(ahead[1] - line[0, 1], ahead[0] - line[0, 0])
    local = geometry.to_local(xy, line[0], heading)
    return local[:, 0], local[:, 1], geometry.rotate_to_local(vel, heading)[:, 0]


# --- the commanded path along the lane centre lines ----------------------------------------------

LANE_MATCH_DISTANCE = 2.5  # m: the ego origin lies this close to the centre line of the lane it is on
LANE_MATCH_HEADING = math.radians(35.0)  # rad: and heads this close to its direction
LANE_JOIN = 1.5  # m: a piece whose start lies this close to another's end continues it
PATH_REACH = 65.0  # m: the path is followed this far (the corridor's 60 m and the ego's front)
MAX_BRANCHES = 64  # lane sequences explored per frame (junctions branch)
BRANCH_COMPARE = 30.0  # m: branches are compared by their heading this far along
PATH_STEP = 2.0  # m: spacing of the path's points


def _pieces(points, valid, kind):
    """The centre-line pieces as (K_i, 2) arrays of their valid vertices (>= 2), in travel order."""
    lanes = np.flatnonzero((kind == vocab.MAP_KINDS.index("lane_centerline")) & (valid.sum(axis=1) >= 2))
    return [points[p][valid[p]].astype(np.float64) for p in lanes]


def _heading(a: np.ndarray, b: np.ndarray) -> float:
    return math.atan2(b[1] - a[1], b[0] - a[0])


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _starts_on(pieces) -> list[tuple[int, int, np.ndarray, float]]:
    """(piece, vertex index after the ego's projection, the projection, signed offset of the ego) of each lane
    piece the ego drives on: its centre line passes within LANE_MATCH_DISTANCE of the origin heading within
    LANE_MATCH_HEADING; pieces that fork from one point (a straight lane and a turn lane) are all kept."""
    n = max(len(p) for p in pieces)
    pts = np.full((len(pieces), n, 2), np.nan)
    for i, p in enumerate(pieces):
        pts[i, : len(p)] = p
    a, d = pts[:, :-1], np.diff(pts, axis=1)  # (K, n-1, 2); padding segments are NaN
    L2 = np.maximum(d[..., 0] ** 2 + d[..., 1] ** 2, 1e-12)
    t = np.clip(-(a[..., 0] * d[..., 0] + a[..., 1] * d[..., 1]) / L2, 0.0, 1.0)
    fx, fy = a[..., 0] + t * d[..., 0], a[..., 1] + t * d[..., 1]
    dist = np.where(np.isnan(fx), np.inf, np.hypot(fx, fy))
    j = np.argmin(dist, axis=1)
    rows = np.arange(len(pieces))
    dj, tj = dist[rows, j], t[rows, j]
    head = np.arctan2(d[rows, j, 1], d[rows, j, 0])
    last = np.array([len(p) - 2 for p in pieces])
    ok = (dj <= LANE_MATCH_DISTANCE) & (np.abs(_wrap(head)) <= LANE_MATCH_HEADING) & ~((tj >= 1.0) & (j == last))
    if not ok.any():
        return []
    best = dj[ok].min()
    keep = ok & (dj <= best + 0.5)
    # a fork's branches share their start: an ego off-centre toward a turn lane sits nearer to it than to the
    # straight lane it drives on, and the nearest piece alone turned it at a junction it meant to cross
    start = pts[:, 0]
    forks = np.hypot(*(start[:, None] - start[None, keep]).transpose(2, 0, 1)).min(axis=1) < LANE_JOIN
    keep |= ok & forks
    out = []
    for i in np.flatnonzero(keep):
        k = j[i]
        offset = float((d[i, k, 1] * fx[i, k] - d[i, k, 0] * fy[i, k]) / math.sqrt(L2[i, k]))  # origin left of lane: +
        out.append((int(i), int(k) + 1, np.array([fx[i, k], fy[i, k]]), offset))
    return out


def _successor_table(pieces) -> list[list[int]]:
    """For each piece, the pieces that continue it: starting within LANE_JOIN of its end, heading within 60 deg."""
    first = np.array([p[:2] for p in pieces])  # (K, 2, 2)
    last = np.array([p[-2:] for p in pieces])
    starts, ends = first[:, 0], last[:, 1]
    start_head = np.arctan2(first[:, 1, 1] - first[:, 0, 1], first[:, 1, 0] - first[:, 0, 0])
    end_head = np.arctan2(last[:, 1, 1] - last[:, 0, 1], last[:, 1, 0] - last[:, 0, 0])
    near = np.hypot(ends[:, None, 0] - starts[None, :, 0], ends[:, None, 1] - starts[None, :, 1]) < LANE_JOIN
    turn = np.abs(_wrap(start_head[None, :] - end_head[:, None]))
    ok = near & (turn < math.radians(60))
    np.fill_diagonal(ok, False)
    return [np.flatnonzero(row).tolist() for row in ok]


def _length(pts) -> float:
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


def lane_path(points, valid, kind, command: str):
    """(M, 2) centre line of the path the ego drives for `command` along the map's lanes, or None without a lane
    (`lane_route`, kept at the ego's offset from the lane centre and starting at the ego origin)."""
    route = lane_route(points, valid, kind, command)
    return None if route is None else _offset_line(*route)


def lane_centerline(points, valid, kind, command: str):
    """(M, 2) the lane centre line itself of `lane_route` from the ego's projection on it, every PATH_STEP m
    (where a planner steers back to the lane centre), or None without a lane."""
    route = lane_route(points, valid, kind, command)
    return None if route is None else _offset_line(route[0], 0.0, from_origin=False)


def lane_route(points, valid, kind, command: str):
    """(the lane centre line (M, 2) from the ego's projection on it, the ego's signed offset from it, m, left +)
    of the path the ego drives for `command` along the map's lanes, or None without a lane.

    From the lane the ego is on (origin within LANE_MATCH_DISTANCE of its
    centre line, heading within LANE_MATCH_HEADING), lane pieces are followed
    through their successors (a piece starting where another ends) up to
    PATH_REACH m; at a junction the branch is the one that ends most to the
    left for `left`, most to the right for `right`, with the least heading
    change for `straight` (heading 30 m along). The line starts at the ego's
    projection on it.
    """
    pieces = _pieces(np.asarray(points), np.asarray(valid, bool), np.asarray(kind))
    starts = _starts_on(pieces) if pieces else []
    if not starts:
        return None
    successors = _successor_table(pieces)
    done, stack = [], []
    for i0, j0, foot, offset in starts:
        stack.append(([i0], np.concatenate([foot[None], pieces[i0][j0:]], axis=0), offset))
    while stack and len(done) + len(stack) < MAX_BRANCHES:
        seq, pts, offset = stack.pop()
        nxt = [k for k in successors[seq[-1]] if k not in seq] if _length(pts) < PATH_REACH else []
        if not nxt:
            done.append((pts, offset))
            continue
        for k in nxt:
            stack.append((seq + [k], np.concatenate([pts, pieces[k][1:]], axis=0), offset))
    done += [(pts, offset) for _, pts, offset in stack]

    def score(pts):
        # the heading change 30 m along (or at the end of a shorter branch): the most positive for left
        cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
        k = int(min(np.searchsorted(cum, BRANCH_COMPARE), len(pts) - 1))
        head = _wrap(_heading(pts[k - 1], pts[k]))
        return {"left": -head, "right": head}.get(command, abs(head))

    return min(done, key=lambda d: score(d[0]))


def _offset_line(pts: np.ndarray, offset: float, *, from_origin: bool = True) -> np.ndarray:
    """The lane centre line from the ego's projection on it, resampled every PATH_STEP m and shifted by the
    ego's offset from it (so it starts at the ego origin): drivers hold their position in a lane (off-centre
    beside parked cars, in wide lanes); a corridor drawn back to the centre line ran across kerb-side people."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.r_[True, seg > 1e-6]
    pts = pts[keep]
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    s = np.arange(0.0, min(cum[-1], PATH_REACH) + 1e-9, PATH_STEP)
    if len(s) < 2:
        s = np.array([0.0, cum[-1]])
    x, y = np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])
    # the normal of the centre line (left), from the resampled tangents
    tx, ty = np.gradient(x), np.gradient(y)
    norm = np.maximum(np.hypot(tx, ty), 1e-9)
    nx, ny = -ty / norm, tx / norm
    out = np.stack([x + nx * offset, y + ny * offset], axis=1)
    if from_origin:
        out[0] = 0.0  # exactly the origin (the projection plus the offset, up to float noise)
    return out[:MAX_PATH_POINTS]
