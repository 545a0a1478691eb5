"""ScenarioNet scenario pickles -> SceneLog.

ScenarioNet ("scenario description") files are Python pickles, so they are
read with `SafeUnpickler`, which rebuilds numpy arrays and builtin
containers and rejects every other global with an error naming the file and
the global. Tracks are at 10 Hz; nuScenes keyframes are every 5th step from
step 0 (`keyframe_every`). The ego track is `metadata["sdc_id"]`; its
heading and position define the planning frame. For nuScenes scenarios the
origin is moved 0.94 m forward to LIDAR_TOP (ScenarioNet stores the ego pose),
matching the devkit path. Ego status comes from the 10 Hz track by backward differences
(speed = velocity along the heading). Sample tokens are
"<scenario token>-<keyframe index:03d>" (ScenarioNet keeps no per-keyframe
nuScenes tokens). Map features: LANE_* -> lane_centerline; ROAD_LINE_BROKEN_*
and *_YELLOW road lines -> lane_divider; "boundary_*" features, ROAD_EDGE_*
and other solid white lines -> road_boundary; CROSSWALK -> crossing
(polygon outline).
"""

from __future__ import annotations

import pathlib
import pickle

import numpy as np

from nsjax.data import categories, geometry
from nsjax.data.scene import UNKNOWN_LIDAR_POINTS, MapChunks, SceneLog
from nsjax.data.schema import DataError

# (module, name) globals a ScenarioNet pickle may reference: numpy array
# reconstruction and builtin containers, nothing that can run code.
ALLOWED_GLOBALS = frozenset(
    {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "list"),
        ("builtins", "dict"),
        ("builtins", "tuple"),
        ("collections", "OrderedDict"),
    }
)
STEP_DT = 0.1  # s between ScenarioNet nuScenes track steps (10 Hz)
NUSCENES_LIDAR_FORWARD = 0.943713  # m, LIDAR_TOP ahead of the nuScenes ego pose (calibrated_sensor, all logs ~equal)


class UnsafePickleError(DataError):
    """A pickle references a global outside ALLOWED_GLOBALS."""


class SafeUnpickler(pickle.Unpickler):
    def __init__(self, file, path: str):
        super().__init__(file)
        self._path = path

    def find_class(self, module: str, name: str):
        if (module, name) not in ALLOWED_GLOBALS:
            raise UnsafePickleError(f"{self._path}: pickle references disallowed global {module}.{name}")
        return super().find_class(module, name)


def load_pickle(path) -> dict:
    """Reads one ScenarioNet file with the restricted unpickler."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"ScenarioNet file not found: {path}")
    try:
        with open(path, "rb") as f:
            obj = SafeUnpickler(f, str(path)).load()
    except UnsafePickleError:
        raise
    except Exception as e:  # truncated or not a pickle
        raise DataError(f"{path}: not a readable ScenarioNet pickle ({type(e).__name__}: {e})") from e
    if not isinstance(obj, dict):
        raise DataError(f"{path}: expected a scenario dict, got {type(obj).__name__}")
    for key in ("tracks", "metadata", "length", "map_features"):
        if key not in obj:
            raise DataError(f"{path}: scenario lacks field {key!r}")
    return obj


def list_files(root) -> list[pathlib.Path]:
    """Scenario pickles under `root` (a file or a folder), sorted by name."""
    root = pathlib.Path(root)
    if root.is_file():
        return [root]
    if not root.is_dir():
        raise DataError(f"ScenarioNet input not found: {root}")
    files = sorted(p for p in root.glob("*.pkl") if p.name not in ("dataset_summary.pkl", "dataset_mapping.pkl"))
    if not files:
        raise DataError(f"{root}: no ScenarioNet .pkl files")
    return files


def _map_kind(feature_id: str, feature_type: str) -> str | None:
    t = feature_type.upper()
    if t.startswith("LANE"):
        return "lane_centerline"
    if t == "CROSSWALK":
        return "crossing"
    if feature_id.startswith("boundary") or t.startswith("ROAD_EDGE") or t == "BOUNDARY_LINE":
        return "road_boundary"
    if t.startswith("ROAD_LINE_BROKEN") or "YELLOW" in t:
        return "lane_divider"
    if t.startswith("ROAD_LINE"):
        return "road_boundary"
    return None  # stop signs, speed bumps, driveways: not planner map polylines


def map_chunks(features: dict, *, points_per_polyline: int, chunk_length: float, where: str) -> MapChunks:
    lines = []
    for fid, feat in features.items():
        kind = _map_kind(str(fid), str(feat.get("type", "")))
        if kind is None:
            continue
        geom = feat.get("polygon") if kind == "crossing" else feat.get("polyline")
        if geom is None or len(geom) < 2:
            continue
        arr = np.asarray(geom, np.float64)
        if kind == "crossing":
            arr = np.concatenate([arr[:, :2], arr[:1, :2]])
        if not np.isfinite(arr).all():
            raise DataError(f"{where}: map feature {fid!r} has non-finite vertices")
        lines.append((kind, arr[:, :2]))
    return MapChunks.from_polylines(lines, points_per_polyline=points_per_polyline, chunk_length=chunk_length)


def _state(track, key, where, tid):
    try:
        return np.asarray(track["state"][key], np.float64)
    except KeyError:
        raise DataError(f"{where}: track {tid!r} lacks state field {key!r}") from None


def scenario_token(scenario: dict, where: str) -> str:
    """The scene token a scenario's samples carry (`where` names its file)."""
    meta = scenario["metadata"]
    return str(meta.get("scenario_token", meta.get("id", pathlib.Path(where).stem)))


def lane_polygons(scenario: dict) -> list[np.ndarray]:
    """(N, 2) outlines of the scenario's lane features that carry a polygon (global, as the map)."""
    out = []
    for feat in scenario.get("map_features", {}).values():
        poly = feat.get("polygon") if str(feat.get("type", "")).startswith("LANE") else None
        if poly is not None and len(poly) >= 3:
            poly = np.asarray(poly, np.float64)[:, :2]
            if np.isfinite(poly).all():
                out.append(poly)
    return out


def scene_from_scenario(
    scenario: dict,
    *,
    where: str,
    keyframe_every: int = 5,
    points_per_polyline: int = 20,
    chunk_length: float = 20.0,
    use_map: bool = True,
) -> SceneLog:
    """One SceneLog from a loaded scenario dict (`where` names the file in errors)."""
    meta = scenario["metadata"]
    length = int(scenario["length"])
    steps = np.arange(0, length, keyframe_every)
    sdc = meta.get("sdc_id", "ego")
    if sdc not in scenario["tracks"]:
        raise DataError(f"{where}: ego track {sdc!r} not in tracks")
    scene_token = scenario_token(scenario, where)
    name = str(meta.get("scenario_id", meta.get("id", scene_token)))
    tokens = [f"{scene_token}-{j:03d}" for j in range(len(steps))]
    ts = np.asarray(meta.get("ts", np.arange(length) * STEP_DT), np.float64)

    ego = scenario["tracks"][sdc]
    pos = _state(ego, "position", where, sdc)[:, :2]
    heading = _state(ego, "heading", where, sdc).reshape(-1)
    vel = _state(ego, "velocity", where, sdc)[:, :2]
    for fname, arr in (("position", pos), ("heading", heading), ("velocity", vel)):
        bad = ~np.isfinite(arr.reshape(len(arr), -1)[steps]).all(axis=1)
        if bad.any():
            raise DataError(f"{where}: sample {tokens[int(np.argmax(bad))]}: non-finite ego {fname}")
    if str(meta.get("dataset", "")).lower() == "nuscenes":
        # Planning frame at LIDAR_TOP, as for the devkit path: ScenarioNet keeps the ego pose (rear axle).
        pos = pos + NUSCENES_LIDAR_FORWARD * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    speed = vel[:, 0] * np.cos(heading) + vel[:, 1] * np.sin(heading)
    accel = np.concatenate([[0.0], np.diff(speed) / STEP_DT])
    yaw_rate = np.concatenate([[0.0], geometry.wrap_angle(np.diff(heading)) / STEP_DT])
    status = np.stack([speed, accel, yaw_rate], axis=-1)[steps]

    frame, xy, size, yaw, velo, cat = [], [], [], [], [], []
    for tid, track in scenario["tracks"].items():
        if tid == sdc:
            continue
        valid = _state(track, "valid", where, tid).reshape(-1)[steps] > 0
        if not valid.any():
            continue
        j = np.nonzero(valid)[0]
        s = steps[j]
        frame.append(j)
        xy.append(_state(track, "position", where, tid)[s, :2])
        size.append(
            np.stack(
                [_state(track, "length", where, tid).reshape(-1)[s], _state(track, "width", where, tid).reshape(-1)[s]],
                -1,
            )
        )
        yaw.append(_state(track, "heading", where, tid).reshape(-1)[s])
        velo.append(_state(track, "velocity", where, tid)[s, :2])
        code = categories.from_scenarionet(str(track.get("type", "")), (track.get("metadata") or {}).get("type"))
        cat.append(np.full(len(j), code, np.int32))
    cat_ = lambda parts, shape, dt=np.float64: np.concatenate(parts).astype(dt) if parts else np.zeros(shape, dt)
    chunks = None
    if use_map:
        chunks = map_chunks(
            scenario["map_features"], points_per_polyline=points_per_polyline, chunk_length=chunk_length, where=where
        )
    return SceneLog(
        scene_token=scene_token,
        scene_name=name,
        source=where,
        sample_tokens=tokens,
        timestamps=ts[steps],
        ego_xy=pos[steps],
        ego_yaw=geometry.wrap_angle(heading[steps]),
        ego_status=status,
        box_frame=cat_(frame, (0,), np.int64),
        box_xy=cat_(xy, (0, 2)),
        box_size=cat_(size, (0, 2)),
        box_yaw=cat_(yaw, (0,)),
        box_velocity=cat_(velo, (0, 2)),
        box_category=cat_(cat, (0,), np.int32),
        box_lidar_points=np.full(sum(len(f) for f in frame), UNKNOWN_LIDAR_POINTS, np.int32),
        map=chunks,
    )


def iter_scenes(
    root, *, points_per_polyline: int = 20, chunk_length: float = 20.0, use_map: bool = True, keyframe_every: int = 5
):
    """(scene key, loader) pairs, one per file, loading lazily."""
    for path in list_files(root):
        yield path.stem, (
            lambda p=path: scene_from_scenario(
                load_pickle(p), where=str(p), keyframe_every=keyframe_every, points_per_polyline=points_per_polyline,
                chunk_length=chunk_length, use_map=use_map,
            )
        )  # fmt: skip
