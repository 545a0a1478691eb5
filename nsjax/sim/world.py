"""The logged world a simulation replays: one scene's keyframe records, in global coordinates.

A store keeps every keyframe in its own ego frame (nsjax/data/README.md);
the simulator needs the scene in one fixed frame, so `LoggedScene` lifts
each keyframe's agents and map back to global coordinates through the
keyframe's `ego_pose`. The raw records are kept as well: the simulator
cuts its samples from them (`nsjax.sim.sample.sample_record`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely

from nsjax import kbm, vocab
from nsjax.data import scenarionet
from nsjax.data.schema import DataError
from nsjax.sim import frames

DT = kbm.DT  # s between keyframes (2 Hz, the planner's rate)
# Lane connectors through junctions have no polygon in ScenarioNet's nuScenes maps (only ~45 % of the mini
# scenes' LANE_SURFACE_STREET features carry one), so the drivable area adds the centre lines grown by half a lane.
CENTERLINE_BUFFER = 2.0  # m, docs/closed_loop.md
CONNECTOR_TOUCH = 0.5  # m: a connector's end this close to an outlined lane's start or end joins that lane
# A keyframe whose logged speed is zero although the ego moved into it faster than this is not a logged
# state but the end of a ScenarioNet track: its last state has no velocity and a shortened step (on every
# moving mini scene the last keyframe implies -2.7 to -11.9 m/s^2, where no other keyframe exceeds 2.9).
STOPPED_SPEED = 0.05  # m/s
MOVING_SPEED = 0.5  # m/s


class SimInputError(DataError):
    """A store or scene the simulator cannot run on (empty, too short); names the store and scene."""


@dataclasses.dataclass
class LoggedScene:
    """One scene of a store in global coordinates.

    Attributes:
      scene_token: the scene's token; `tokens` (K,) its sample tokens.
      records: K store records (dicts of `nsjax.data.schema`), time-ordered.
      ego_pose: (K, 3) logged global (x, y, yaw) per keyframe.
      ego_speed: (K,) m/s logged speed (ego status, or from the poses).
      agent_boxes: (K, A, 5) global (x, y, length, width, yaw) per keyframe.
      agent_velocity: (K, A, 2) m/s global.
      agent_category: (K, A) int32 `vocab.CATEGORIES`.
      agent_valid: (K, A) bool.
      drivable: shapely geometry of the drivable area, or None without a map.
      track_ids: (K, A) agent track ids (`nsjax.sim.reactive.associate`), filled on first use.
      lane_polygons: how many lane outlines joined the drivable area (0: the centre lines alone).
    """

    scene_token: str
    tokens: list
    records: list
    ego_pose: np.ndarray
    ego_speed: np.ndarray
    agent_boxes: np.ndarray
    agent_velocity: np.ndarray
    agent_category: np.ndarray
    agent_valid: np.ndarray
    drivable: object | None
    track_ids: np.ndarray | None = None
    lane_polygons: int = 0  # lane outlines joined to the drivable area (0: centre lines only)

    def __len__(self) -> int:
        return len(self.records)


def drivable_area(records, *, buffer: float = CENTERLINE_BUFFER, polygons=()):
    """Union of lane polygons (global (N, 2) rings, where a source has them) and every lane centre line
    of the records' maps buffered by `buffer`; None when the records carry no lane centre line."""
    lane = vocab.MAP_KINDS.index("lane_centerline")
    lines = set()
    for r in records:
        pts = frames.to_global(np.asarray(r["map.points"], np.float64), np.asarray(r["ego_pose"], np.float64))
        valid, kind = np.asarray(r["map.valid"], bool), np.asarray(r["map.kind"])
        for p, v in zip(pts[kind == lane], valid[kind == lane]):
            if v.sum() >= 2:  # the same piece is seen from many keyframes: dedupe at cm precision
                lines.add(tuple(map(tuple, np.round(p[v], 2))))
    shapes = [shapely.LineString(line) for line in lines]
    shapes += [shapely.Polygon(ring) for ring in polygons if len(ring) >= 3]
    if not shapes:
        return None
    return shapely.union_all([s.buffer(buffer) if isinstance(s, shapely.LineString) else s.buffer(0) for s in shapes])


def track_end_artifacts(records) -> int:
    """How many trailing keyframes are a track's end artifact: logged speed zero (valid ego status) while the
    logged pose moved into the keyframe faster than MOVING_SPEED."""
    n = 0
    for k in range(len(records) - 1, 0, -1):
        r, prev = records[k], records[k - 1]
        step = (
            np.linalg.norm(np.asarray(r["ego_pose"], np.float64)[:2] - np.asarray(prev["ego_pose"], np.float64)[:2])
            / DT
        )
        if not (
            bool(r["ego_state.valid"]) and abs(float(r["ego_state.speed"])) < STOPPED_SPEED and step > MOVING_SPEED
        ):
            break
        n += 1
    return n


def without_trailing(records, drop: int) -> list:
    """The records without their last `drop` keyframes; future points on a dropped keyframe become invalid."""
    if drop == 0:
        return list(records)
    keep = len(records) - drop
    out = []
    for j, r in enumerate(records[:keep]):
        valid = np.asarray(r["future.valid"], bool).copy()
        valid[max(keep - 1 - j, 0) :] = False  # future point m (0-based) is keyframe j + m + 1
        out.append({**r, "future.valid": valid})
    return out


def logged_scene(records, *, where: str, polygons=()) -> LoggedScene:
    """A LoggedScene from one scene's records (time-ordered), without a track's end artifact
    (`track_end_artifacts`); `polygons`: the scene's lane outlines, if any."""
    if not records:
        raise SimInputError(f"{where}: scene has no samples")
    records = without_trailing(records, track_end_artifacts(records))
    pose = np.stack([np.asarray(r["ego_pose"], np.float64) for r in records])
    speed = np.asarray([float(r["ego_state.speed"]) if bool(r["ego_state.valid"]) else np.nan for r in records])
    # without ego status: the logged displacement per keyframe
    step = np.r_[np.nan, np.linalg.norm(np.diff(pose[:, :2], axis=0), axis=-1) / DT]
    speed = np.where(np.isfinite(speed), speed, np.nan_to_num(step))
    boxes, vel = [], []
    for r, p in zip(records, pose):
        c = frames.to_global(np.asarray(r["agents.boxes.center"], np.float64), p)
        yaw = frames.wrap(np.asarray(r["agents.boxes.yaw"], np.float64) + p[2])
        boxes.append(np.concatenate([c, np.asarray(r["agents.boxes.size"], np.float64), yaw[:, None]], axis=-1))
        vel.append(frames.rotate(np.asarray(r["agents.velocity"], np.float64), p[2]))
    return LoggedScene(
        scene_token=str(records[0]["scene_token"]),
        tokens=[str(r["token"]) for r in records],
        records=list(records),
        ego_pose=pose,
        ego_speed=speed,
        agent_boxes=np.stack(boxes),
        agent_velocity=np.stack(vel),
        agent_category=np.stack([np.asarray(r["agents.category"], np.int32) for r in records]),
        agent_valid=np.stack([np.asarray(r["agents.valid"], bool) for r in records]),
        drivable=drivable_area(records, polygons=polygons),
        lane_polygons=sum(1 for ring in polygons if len(ring) >= 3),
    )


def _half_width(centerline: np.ndarray, outline: np.ndarray) -> float | None:
    """Half the width of a lane: the median distance of its inner centre-line vertices to its outline; None
    when the centre line has no inner vertex or the outline is not a simple ring."""
    ring = shapely.Polygon(outline).buffer(0)
    if len(centerline) < 3 or ring.geom_type != "Polygon":
        return None
    return float(np.median(shapely.distance(ring.exterior, shapely.points(centerline[1:-1]))))


def connector_surfaces(scenario: dict, *, touch: float = CONNECTOR_TOUCH) -> list[np.ndarray]:
    """(N, 2) outlines of the lane connectors (lanes with a centre line only): each centre line grown by the
    half-width of the widest outlined lane it continues or leads into (an end within `touch` of that lane's
    start or end), where that is wider than CENTERLINE_BUFFER. A connector carries its lanes' width through
    the junction; CENTERLINE_BUFFER alone narrows a wide lane to 4 m there."""
    lanes = [f for f in scenario.get("map_features", {}).values() if str(f.get("type", "")).startswith("LANE")]
    outlined, connectors = [], []
    for f in lanes:
        line = np.asarray(f.get("polyline", np.zeros((0, 2))), np.float64)[:, :2]
        if len(line) < 2 or not np.isfinite(line).all():
            continue
        poly = f.get("polygon")
        if poly is not None and len(poly) >= 3:
            half = _half_width(line, np.asarray(poly, np.float64)[:, :2])
            if half is not None:
                outlined.append((line[0], line[-1], half))
        else:
            connectors.append(line)
    out = []
    for line in connectors:
        halves = [
            h
            for start, end, h in outlined
            if np.linalg.norm(line[0] - end) < touch or np.linalg.norm(line[-1] - start) < touch
        ]
        if halves and max(halves) > CENTERLINE_BUFFER:
            surface = shapely.LineString(line).buffer(max(halves), cap_style="flat")
            out += [np.asarray(g.exterior.coords) for g in getattr(surface, "geoms", [surface]) if not g.is_empty]
    return out


def scenarionet_lane_polygons(input_dir) -> dict[str, list[np.ndarray]]:
    """Scene token -> lane outlines of every ScenarioNet pickle in `input_dir` (the store keeps only centre
    lines): the lanes' own polygons and the lane connectors' surfaces (`connector_surfaces`)."""
    out = {}
    for path in scenarionet.list_files(input_dir):
        scenario = scenarionet.load_pickle(path)
        out[scenarionet.scenario_token(scenario, str(path))] = scenarionet.lane_polygons(scenario) + connector_surfaces(
            scenario
        )
    return out


def load_scenes(store, *, scenes=None, lane_polygons: dict | None = None) -> list[LoggedScene]:
    """Every scene of a `SampleStore` (or the first `scenes` of them), in store order; `lane_polygons`
    (scene token -> outlines, `scenarionet_lane_polygons`) join the drivable area."""
    if len(store) == 0:
        raise SimInputError(f"{store.path}: the store holds no samples")
    tokens = np.asarray(store.scene_tokens)
    order = list(dict.fromkeys(tokens.tolist()))
    if scenes is not None:
        order = order[: int(scenes)]
    out = []
    for token in order:
        idx = np.flatnonzero(tokens == token)
        records = store.records(idx)
        records.sort(key=lambda r: int(r["frame_index"]))
        polygons = (lane_polygons or {}).get(token, ())
        out.append(logged_scene(records, where=f"{store.path}: scene {token}", polygons=polygons))
    return out
