"""One source-independent scene log, and the planning samples cut from it.

Every converter (nuScenes devkit, ScenarioNet, ego trajectories, synthetic)
reduces its input to a `SceneLog`: the keyframes of one scene with global ego
poses, global boxes per keyframe and global map polylines. `scene_records`
then cuts one planning sample per keyframe, in that keyframe's ego frame
(x forward, y left), as a flat record of numpy arrays (`nsjax.data.schema`).
Doing the frame change once, here, keeps every source on the same rules.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from nsjax import vocab
from nsjax.data import geometry
from nsjax.data.schema import DataError

# Boxes without a lidar count (sources that do not have one) use this, so
# that they pass any min_lidar_points filter.
UNKNOWN_LIDAR_POINTS = np.iinfo(np.int32).max


@dataclasses.dataclass
class MapChunks:
    """Global map polylines cut into short pieces and resampled.

    Attributes:
      points: (C, V, 2) m, global.
      kind: (C,) int32 `vocab.MAP_KINDS` code.
      center: (C, 2) m, mean of each piece's vertices.
      radius: (C,) m, largest vertex distance from the centre.
    """

    points: np.ndarray
    kind: np.ndarray
    center: np.ndarray
    radius: np.ndarray

    @classmethod
    def from_polylines(cls, polylines, *, points_per_polyline: int, chunk_length: float) -> MapChunks:
        """`polylines`: iterable of (kind_name, (N, >=2) array); NaN/inf vertices raise."""
        pts, kinds = [], []
        for kind_name, line in polylines:
            line = np.asarray(line, np.float64)[:, :2]
            if not np.isfinite(line).all():
                raise DataError(f"map polyline of kind {kind_name!r} has non-finite vertices")
            pieces = geometry.cut_and_resample(line, chunk_length, points_per_polyline)
            pts.append(pieces)
            kinds += [vocab.code("map_kind", kind_name)] * len(pieces)
        if not kinds:
            return cls.empty(points_per_polyline)
        points = np.concatenate(pts)
        center = points.mean(axis=1)
        radius = np.linalg.norm(points - center[:, None], axis=-1).max(axis=1)
        return cls(points=points, kind=np.asarray(kinds, np.int32), center=center, radius=radius)

    @classmethod
    def empty(cls, points_per_polyline: int) -> MapChunks:
        return cls(np.zeros((0, points_per_polyline, 2)), np.zeros(0, np.int32), np.zeros((0, 2)), np.zeros(0))

    def __len__(self) -> int:
        return len(self.kind)


@dataclasses.dataclass
class SceneLog:
    """The keyframes of one scene, in global coordinates.

    Attributes:
      scene_token, scene_name: identifiers; `source` names the file(s) read
        (used in error messages).
      sample_tokens: (K,) str, one per keyframe, time-ordered.
      timestamps: (K,) float64 s.
      ego_xy: (K, 2) m global position of the planning frame origin.
      ego_yaw: (K,) rad global heading of its forward (+x) axis.
      ego_status: (K, 3) (speed m/s, acceleration m/s^2, yaw rate rad/s) from
        a vehicle bus, or None to derive it from the poses.
      box_frame: (N,) int keyframe index of each box.
      box_xy, box_size, box_yaw: (N, 2) m global centre, (N, 2) m (length,
        width), (N,) rad global heading.
      box_velocity: (N, 2) m/s global (zeros where unknown).
      box_category: (N,) int32 `vocab.CATEGORIES` code.
      box_lidar_points: (N,) int32 lidar points in the box
        (`UNKNOWN_LIDAR_POINTS` where the source has no count).
      map: MapChunks or None.
    """

    scene_token: str
    scene_name: str
    source: str
    sample_tokens: list
    timestamps: np.ndarray
    ego_xy: np.ndarray
    ego_yaw: np.ndarray
    ego_status: np.ndarray | None = None
    box_frame: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    box_xy: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))
    box_size: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))
    box_yaw: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    box_velocity: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))
    box_category: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int32))
    box_lidar_points: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int32))
    map: MapChunks | None = None

    def __len__(self) -> int:
        return len(self.sample_tokens)

    def check(self) -> None:
        """Raises DataError naming the source, sample and field of the first bad value."""
        k = len(self.sample_tokens)
        if k == 0:
            raise DataError(f"{self.source}: scene {self.scene_name!r} ({self.scene_token}) has no keyframes")
        for name, arr, shape in (
            ("timestamps", self.timestamps, (k,)),
            ("ego_xy", self.ego_xy, (k, 2)),
            ("ego_yaw", self.ego_yaw, (k,)),
        ):
            arr = np.asarray(arr)
            if arr.shape != shape:
                raise DataError(
                    f"{self.source}: scene {self.scene_name!r}: {name} has shape {arr.shape}, expected {shape}"
                )
            bad = ~np.isfinite(arr.reshape(k, -1)).all(axis=1)
            if bad.any():
                i = int(np.argmax(bad))
                raise DataError(
                    f"{self.source}: scene {self.scene_name!r} sample {self.sample_tokens[i]}: non-finite ego pose field {name}"
                )
        if np.any(np.diff(self.timestamps) <= 0):
            i = int(np.argmax(np.diff(self.timestamps) <= 0)) + 1
            raise DataError(
                f"{self.source}: scene {self.scene_name!r} sample {self.sample_tokens[i]}: timestamps not increasing"
            )
        if self.ego_status is not None and not np.isfinite(self.ego_status).all():
            i = int(np.argmax(~np.isfinite(self.ego_status).all(axis=1)))
            raise DataError(
                f"{self.source}: scene {self.scene_name!r} sample {self.sample_tokens[i]}: non-finite ego status"
            )
        n = len(self.box_frame)
        for name in ("box_xy", "box_size", "box_yaw", "box_velocity"):
            arr = np.asarray(getattr(self, name), np.float64)
            if arr.shape[:1] != (n,):
                raise DataError(
                    f"{self.source}: scene {self.scene_name!r}: {name} has {arr.shape[:1]} rows, box_frame {n}"
                )
            arr = arr.reshape(n, -1) if n else arr.reshape(0, 1)
            bad = ~np.isfinite(arr).all(axis=1)
            if bad.any():
                j = int(np.argmax(bad))
                token = self.sample_tokens[int(self.box_frame[j])]
                raise DataError(
                    f"{self.source}: scene {self.scene_name!r} sample {token}: non-finite box field {name} (box {j})"
                )
        if n and (self.box_frame.min() < 0 or self.box_frame.max() >= k):
            raise DataError(f"{self.source}: scene {self.scene_name!r}: box_frame outside [0, {k})")


@dataclasses.dataclass(frozen=True)
class Shapes:
    """Sample sizes and ranges (from `nsjax.data.config`)."""

    num_future: int = 6
    num_history: int = 4
    max_agents: int = 64
    max_gt_boxes: int = 128
    max_polylines: int = 96
    points_per_polyline: int = 20
    agent_range: float = 60.0
    gt_box_range: float = 60.0
    map_range: float = 40.0
    min_lidar_points: int = 1

    @classmethod
    def from_config(cls, config) -> Shapes:
        return cls(**{f.name: config[f.name] for f in dataclasses.fields(cls)})


def _local_poses(scene: SceneLog, frames: np.ndarray, i: int):
    """(xy (n, 2), yaw (n,), valid (n,), time (n,) s relative to keyframe i) of keyframes `frames` in keyframe i's frame."""
    k = len(scene)
    valid = (frames >= 0) & (frames < k)
    f = np.clip(frames, 0, k - 1)
    xy = geometry.to_local(scene.ego_xy[f], scene.ego_xy[i], scene.ego_yaw[i])
    yaw = geometry.wrap_angle(scene.ego_yaw[f] - scene.ego_yaw[i])
    time = np.asarray(scene.timestamps, np.float64)[f] - float(scene.timestamps[i])
    return np.where(valid[:, None], xy, 0.0), np.where(valid, yaw, 0.0), valid, np.where(valid, time, 0.0)


def derived_ego_status(scene: SceneLog) -> tuple[np.ndarray, np.ndarray]:
    """(K, 3) speed / acceleration / yaw rate from backward pose differences, and (K,) valid.

    Uses only the current and past keyframes (no look-ahead); valid from the
    third keyframe on, where both differences exist.
    """
    k = len(scene)
    out = np.zeros((k, 3))
    valid = np.arange(k) >= 2
    if k < 2:
        return out, np.zeros(k, bool)
    dt = np.diff(scene.timestamps)
    d = np.diff(scene.ego_xy, axis=0)
    heading = scene.ego_yaw[1:]
    speed = (d[:, 0] * np.cos(heading) + d[:, 1] * np.sin(heading)) / dt  # signed along heading
    out[1:, 0] = speed
    out[1:, 2] = geometry.wrap_angle(np.diff(scene.ego_yaw)) / dt
    out[2:, 1] = np.diff(speed) / dt[1:]
    out[~valid] = 0.0
    return out, valid


def frame_slices(scene: SceneLog) -> list[np.ndarray]:
    order = np.argsort(scene.box_frame, kind="stable")
    bounds = np.searchsorted(scene.box_frame[order], np.arange(len(scene) + 1))
    return [order[bounds[j] : bounds[j + 1]] for j in range(len(scene))]


def pick_boxes(scene, idx, origin, yaw, ref_xy, cap, max_range, min_points):
    """Boxes `idx` of one keyframe in the frame (origin, yaw), nearest to ref_xy first, at most cap."""
    idx = idx[scene.box_lidar_points[idx] >= min_points]
    xy = geometry.to_local(scene.box_xy[idx], origin, yaw)
    dist = np.linalg.norm(xy - ref_xy, axis=-1)
    near = dist <= max_range
    idx, xy, dist = idx[near], xy[near], dist[near]
    keep = np.argsort(dist, kind="stable")[:cap]
    return idx[keep], xy[keep]


def boxes_block(scene, idx, xy, yaw, cap):
    n = len(idx)
    center = np.zeros((cap, 2), np.float32)
    size = np.zeros((cap, 2), np.float32)
    byaw = np.zeros(cap, np.float32)
    valid = np.zeros(cap, bool)
    center[:n] = xy
    size[:n] = scene.box_size[idx]
    byaw[:n] = geometry.wrap_angle(scene.box_yaw[idx] - yaw)
    valid[:n] = True
    return center, size, byaw, valid


def _map_block(chunks: MapChunks | None, origin, yaw, shapes: Shapes):
    p, v = shapes.max_polylines, shapes.points_per_polyline
    points = np.zeros((p, v, 2), np.float32)
    kind = np.zeros(p, np.int32)
    valid = np.zeros((p, v), bool)
    if chunks is None or len(chunks) == 0:
        return points, kind, valid
    r = shapes.map_range
    near = np.linalg.norm(chunks.center - origin, axis=-1) - chunks.radius <= r * np.sqrt(2.0)
    sel = np.nonzero(near)[0]
    local = geometry.to_local(chunks.points[sel], origin, yaw)
    inside = (np.abs(local) <= r).all(axis=-1)
    present = inside.any(axis=1)
    sel, local, inside = sel[present], local[present], inside[present]
    dist = np.where(inside, np.linalg.norm(local, axis=-1), np.inf).min(axis=1)
    keep = np.argsort(dist, kind="stable")[:p]
    n = len(keep)
    points[:n] = np.where(inside[keep][..., None], local[keep], 0.0)
    kind[:n] = chunks.kind[sel[keep]]
    valid[:n] = inside[keep]
    return points, kind, valid


def scene_records(scene: SceneLog, scene_index: int, shapes: Shapes) -> list[dict[str, np.ndarray]]:
    """One flat sample record per keyframe of `scene` (keys of `nsjax.data.schema`)."""
    scene.check()
    k = len(scene)
    T, H, A, G = shapes.num_future, shapes.num_history, shapes.max_agents, shapes.max_gt_boxes
    if scene.ego_status is not None:
        status, status_valid = np.asarray(scene.ego_status, np.float64), np.ones(k, bool)
    else:
        status, status_valid = derived_ego_status(scene)
    per_frame = frame_slices(scene)
    records = []
    for i in range(k):
        origin, yaw = scene.ego_xy[i], scene.ego_yaw[i]
        hist_xy, hist_yaw, hist_valid, hist_time = _local_poses(scene, np.arange(i - H, i), i)
        fut_xy, fut_yaw, fut_valid, fut_time = _local_poses(scene, np.arange(i + 1, i + 1 + T), i)
        # nuScenes command rule on the last valid future position within 3 s (straight without a future).
        last = np.nonzero(fut_valid[: vocab.COMMAND_STEPS])[0]
        command = (
            vocab.command_from_lateral_offset(fut_xy[last[-1], 1]) if len(last) else vocab.COMMANDS.index("straight")
        )

        a_idx, a_xy = pick_boxes(
            scene, per_frame[i], origin, yaw, np.zeros(2), A, shapes.agent_range, shapes.min_lidar_points
        )
        a_center, a_size, a_yaw, a_valid = boxes_block(scene, a_idx, a_xy, yaw, A)
        a_vel = np.zeros((A, 2), np.float32)
        a_vel[: len(a_idx)] = geometry.rotate_to_local(scene.box_velocity[a_idx], yaw)
        a_cat = np.zeros(A, np.int32)
        a_cat[: len(a_idx)] = scene.box_category[a_idx]

        fb = [
            np.zeros((T, G, 2), np.float32),
            np.zeros((T, G, 2), np.float32),
            np.zeros((T, G), np.float32),
            np.zeros((T, G), bool),
        ]
        for t in range(T):
            if not fut_valid[t]:
                continue
            idx, xy = pick_boxes(
                scene, per_frame[i + 1 + t], origin, yaw, fut_xy[t], G, shapes.gt_box_range, shapes.min_lidar_points
            )
            for arr, val in zip(fb, boxes_block(scene, idx, xy, yaw, G)):
                arr[t] = val

        m_points, m_kind, m_valid = _map_block(scene.map, origin, yaw, shapes)
        records.append(
            {
                "token": np.asarray(scene.sample_tokens[i]),
                "scene_token": np.asarray(scene.scene_token),
                "prev_token": np.asarray(scene.sample_tokens[i - 1] if i > 0 else ""),
                "next_token": np.asarray(scene.sample_tokens[i + 1] if i + 1 < k else ""),
                "scene_index": np.asarray(scene_index, np.int32),
                "frame_index": np.asarray(i, np.int32),
                "timestamp": np.asarray(scene.timestamps[i], np.float64),
                "ego_pose": np.array([origin[0], origin[1], yaw], np.float64),
                "ego_history.xy": hist_xy.astype(np.float32),
                "ego_history.yaw": hist_yaw.astype(np.float32),
                "ego_history.valid": hist_valid,
                "ego_history.time": hist_time.astype(np.float32),
                "ego_state.speed": np.asarray(status[i, 0], np.float32),
                "ego_state.acceleration": np.asarray(status[i, 1], np.float32),
                "ego_state.yaw_rate": np.asarray(status[i, 2], np.float32),
                "ego_state.valid": np.asarray(status_valid[i]),
                "future.xy": fut_xy.astype(np.float32),
                "future.yaw": fut_yaw.astype(np.float32),
                "future.valid": fut_valid,
                "future.time": fut_time.astype(np.float32),
                "command": np.asarray(command, np.int32),
                "agents.boxes.center": a_center,
                "agents.boxes.size": a_size,
                "agents.boxes.yaw": a_yaw,
                "agents.boxes.valid": a_valid,
                "agents.velocity": a_vel,
                "agents.category": a_cat,
                "agents.valid": a_valid.copy(),
                "future_boxes.center": fb[0],
                "future_boxes.size": fb[1],
                "future_boxes.yaw": fb[2],
                "future_boxes.valid": fb[3],
                "map.points": m_points,
                "map.kind": m_kind,
                "map.valid": m_valid,
            }
        )
    return records
