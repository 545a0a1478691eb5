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
# Lane connectors through junctions have no polygon in ScenarioNet's nuScenes maps (issue 14: only ~45 % of
# LANE_SURFACE_STREET features carry one), so the drivable area adds the centre lines grown by half a lane.
CENTERLINE_BUFFER = 2.0  # m, docs/closed_loop.md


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


def logged_scene(records, *, where: str, polygons=()) -> LoggedScene:
    """A LoggedScene from one scene's records (time-ordered); `polygons`: the scene's lane outlines, if any."""
    if not records:
        raise SimInputError(f"{where}: scene has no samples")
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
    )


def scenarionet_lane_polygons(input_dir) -> dict[str, list[np.ndarray]]:
    """Scene token -> lane polygons of every ScenarioNet pickle in `input_dir` (the store keeps only centre lines)."""
    out = {}
    for path in scenarionet.list_files(input_dir):
        scenario = scenarionet.load_pickle(path)
        out[scenarionet.scenario_token(scenario, str(path))] = scenarionet.lane_polygons(scenario)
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
