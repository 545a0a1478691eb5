"""nuScenes through `nuscenes-devkit` -> SceneLogs.

Ground truth follows SparseDrive's converter: the planning frame of a
keyframe is its LIDAR_TOP pose (ego_pose composed with the LIDAR_TOP
calibrated_sensor). nuScenes' LIDAR_TOP axes are x right, y forward; the
planning frame is x forward, y left, so the frame's heading is the global
direction of the lidar's +y axis and that is the only conversion made.
Future keyframes are the next T samples of the scene (padded and masked past
the scene end, in `nsjax.data.scene`); future GT boxes are the annotations of
those keyframes with at least `min_lidar_points` lidar points.
Box size: nuScenes wlh -> (length, width) = (l, w); heading from the
annotation quaternion; velocity as `NuScenes.box_velocity` computes it (0 where
the devkit has none; `box_velocities`). Ego status (speed, acceleration, yaw rate) comes from the
CAN bus expansion's `pose` messages (the last message at or before the
keyframe) when `dataroot/can_bus` exists, else from the poses. The map comes
from `NuScenesMap` when `dataroot/maps/expansion/<location>.json` exists:
lane and lane-connector centre lines (arcline paths discretised at 1 m) ->
lane_centerline; lane_divider and road_divider lines -> lane_divider; the
outline of the union of drivable areas -> road_boundary; ped_crossing
outlines -> crossing.
"""

from __future__ import annotations

import functools
import json
import os
import re
import pathlib

import numpy as np

from nsjax.data import categories, geometry
from nsjax.data.scene import MapChunks, SceneLog
from nsjax.data.schema import DataError

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log", "scene",
          "sample", "sample_data", "sample_annotation", "map")  # fmt: skip
LANE_RESOLUTION = 1.0  # m between discretised centre-line points
SPLITS_FILE = "splits.json"  # optional {split: [scene names]} beside the tables (written by the synthetic generator)


def _table_root(dataroot, version: str) -> pathlib.Path:
    """The folder of a dataset's tables, every table of TABLES in it (a DataError names the one missing)."""
    table_root = pathlib.Path(dataroot) / version
    if not table_root.is_dir():
        raise DataError(f"nuScenes tables not found: {table_root} (dataroot={dataroot}, version={version})")
    for name in TABLES:
        if not (table_root / f"{name}.json").is_file():
            raise DataError(f"nuScenes table missing: {table_root / f'{name}.json'}")
    return table_root


def load_nuscenes(dataroot, version: str):
    """`NuScenes(version, dataroot)` with errors that name the missing or malformed table."""
    from nuscenes.nuscenes import NuScenes

    table_root = _table_root(dataroot, version)

    class _Checked(NuScenes):
        def __load_table__(self, table_name):
            path = table_root / f"{table_name}.json"
            try:
                return super().__load_table__(table_name)
            except ValueError as e:
                raise DataError(f"{path}: malformed JSON ({e})") from e

    try:
        return _Checked(version=version, dataroot=str(dataroot), verbose=False)
    except DataError:
        raise
    except (KeyError, IndexError) as e:
        raise DataError(f"{table_root}: inconsistent tables (dangling token or missing field {e})") from e
    except AssertionError as e:  # the devkit asserts on e.g. a missing map mask
        raise DataError(f"{table_root}: {e}") from e


def scene_names_for_split(dataroot, version: str, split: str, all_names: list[str]) -> list[str]:
    """Scene names of an official split (or of the dataset's own splits.json), in dataset order."""
    if split == "all":
        return list(all_names)
    own = pathlib.Path(dataroot) / version / SPLITS_FILE
    if own.is_file():
        try:
            splits = json.loads(own.read_text())
        except ValueError as e:
            raise DataError(f"{own}: malformed JSON ({e})") from e
    else:
        from nuscenes.utils.splits import create_splits_scenes

        splits = create_splits_scenes(verbose=False)
    if split not in splits:
        raise DataError(f"unknown split {split!r} for {version}; known: {sorted(splits)}")
    wanted = set(splits[split])
    names = [n for n in all_names if n in wanted]
    if not names:
        raise DataError(f"split {split!r} has no scenes in {pathlib.Path(dataroot) / version}")
    return names


def lidar_pose(nusc, sample: dict) -> tuple[np.ndarray, float]:
    """Global (x, y) and forward heading of a sample's LIDAR_TOP (forward = the lidar's +y axis)."""
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    r_ego = geometry.rotation_matrix(pose["rotation"])
    r_lidar = r_ego @ geometry.rotation_matrix(cs["rotation"])
    t = np.asarray(pose["translation"], np.float64) + r_ego @ np.asarray(cs["translation"], np.float64)
    forward = r_lidar[:, 1]
    return t[:2], float(np.arctan2(forward[1], forward[0]))


def map_chunks(dataroot, location: str, *, points_per_polyline: int, chunk_length: float) -> MapChunks | None:
    """Map polylines of one location from the map expansion, or None when it is absent."""
    path = pathlib.Path(dataroot) / "maps" / "expansion" / f"{location}.json"
    if not path.is_file():
        return None
    from nuscenes.map_expansion.map_api import NuScenesMap
    from shapely.geometry import MultiPolygon, Polygon
    from shapely.ops import unary_union

    try:
        nmap = NuScenesMap(dataroot=str(dataroot), map_name=location)
    except ValueError as e:
        raise DataError(f"{path}: malformed JSON ({e})") from e
    except KeyError as e:
        raise DataError(f"{path}: map lacks layer or token {e}") from e
    lines = []
    lanes = nmap.discretize_lanes([r["token"] for r in nmap.lane + nmap.lane_connector], LANE_RESOLUTION)
    for pts in lanes.values():
        if len(pts) >= 2:
            lines.append(("lane_centerline", np.asarray(pts)[:, :2]))
    node_xy = {n["token"]: (n["x"], n["y"]) for n in nmap.node}
    for layer in ("lane_divider", "road_divider"):
        for rec in getattr(nmap, layer):
            pts = [node_xy[t] for t in nmap.get("line", rec["line_token"])["node_tokens"]]
            if len(pts) >= 2:
                lines.append(("lane_divider", np.asarray(pts)))
    polys = [nmap.extract_polygon(t) for rec in nmap.drivable_area for t in rec["polygon_tokens"]]
    area = unary_union([p for p in polys if p.is_valid and not p.is_empty]) if polys else Polygon()
    for poly in area.geoms if isinstance(area, MultiPolygon) else [area]:
        if poly.is_empty:
            continue
        for ring in [poly.exterior, *poly.interiors]:
            lines.append(("road_boundary", np.asarray(ring.coords)))
    for rec in nmap.ped_crossing:
        poly = nmap.extract_polygon(rec["polygon_token"])
        if not poly.is_empty:
            lines.append(("crossing", np.asarray(poly.exterior.coords)))
    return MapChunks.from_polylines(lines, points_per_polyline=points_per_polyline, chunk_length=chunk_length)


def _can_status(can, scene_name: str, timestamps_us: np.ndarray) -> np.ndarray | None:
    """(K, 3) speed / acceleration / yaw rate from CAN `pose` messages, or None if the scene has none."""
    path = pathlib.Path(can.can_dir) / f"{scene_name}_pose.json"
    if not path.is_file() or not re.match(r"^scene-\d{4}$", scene_name) or int(scene_name[-4:]) in can.can_blacklist:
        return None
    try:
        msgs = can.get_messages(scene_name, "pose", print_warnings=False)
    except ValueError as e:
        raise DataError(f"{path}: malformed JSON ({e})") from e
    if not msgs:
        return None
    utime = np.asarray([m["utime"] for m in msgs], np.int64)
    j = np.clip(np.searchsorted(utime, timestamps_us, side="right") - 1, 0, len(msgs) - 1)
    return np.asarray([[msgs[i]["vel"][0], msgs[i]["accel"][0], msgs[i]["rotation_rate"][2]] for i in j], np.float64)


# The devkit's bound on the time between the two annotations a velocity is differenced from (its box_velocity's
# max_time_diff): past it the instance was not seen for a while and its velocity is unknown. Centred differences
# (a previous and a next annotation) span two intervals, so twice the bound applies to them.
VELOCITY_MAX_TIME_DIFF = 1.5  # s


def box_velocities(nusc, anns: list[dict], timestamps_us: np.ndarray) -> np.ndarray:
    """(N, 2) m/s global velocity of each annotation in `anns` (records of keyframes at `timestamps_us` (N,)).

    What `NuScenes.box_velocity` gives, its neighbours found by token in `anns` and the arithmetic done over
    arrays (not ~5 devkit lookups and a small array per annotation): the difference of the previous and the next
    annotation of the instance (the annotation itself where one is missing) over their time apart; 0 where it
    has neither neighbour or they are further apart than `VELOCITY_MAX_TIME_DIFF` (twice that for centred
    differences), where the devkit returns NaN. Neighbours outside `anns` are looked up in the devkit.
    """
    n = len(anns)
    if n == 0:
        return np.zeros((0, 2))
    row = {a["token"]: i for i, a in enumerate(anns)}
    xy = np.asarray([a["translation"][:2] for a in anns], np.float64).reshape(n, 2)
    t = np.asarray(timestamps_us, np.int64)

    def neighbour(side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        has = np.zeros(n, bool)
        nxy, nt = xy.copy(), t.copy()  # where missing, the annotation itself (as the devkit does)
        for i, a in enumerate(anns):
            tok = a[side]
            if not tok:
                continue
            has[i] = True
            k = row.get(tok)
            if k is not None:
                nxy[i], nt[i] = xy[k], t[k]
            else:
                other = nusc.get("sample_annotation", tok)
                nxy[i], nt[i] = other["translation"][:2], nusc.get("sample", other["sample_token"])["timestamp"]
        return has, nxy, nt

    has_prev, first_xy, first_t = neighbour("prev")
    has_next, last_xy, last_t = neighbour("next")
    dt = 1e-6 * last_t - 1e-6 * first_t  # s, in the devkit's order of operations
    bound = np.where(has_prev & has_next, 2.0 * VELOCITY_MAX_TIME_DIFF, VELOCITY_MAX_TIME_DIFF)
    known = (has_prev | has_next) & (dt <= bound)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = (last_xy - first_xy) / dt[:, None]
    return np.where(known[:, None] & np.isfinite(v), v, 0.0)


def scene_log(nusc, scene: dict, *, chunks: MapChunks | None, can=None) -> SceneLog:
    where = os.path.join(nusc.dataroot, nusc.version)
    tokens, ts, xy, yaw = [], [], [], []
    frame, anns = [], []
    tok = scene["first_sample_token"]
    while tok:
        sample = nusc.get("sample", tok)
        j = len(tokens)
        tokens.append(tok)
        ts.append(sample["timestamp"])
        if "LIDAR_TOP" not in sample["data"]:
            raise DataError(f"{where}: sample {tok}: no LIDAR_TOP keyframe sample_data")
        p, h = lidar_pose(nusc, sample)
        xy.append(p)
        yaw.append(h)
        for ann_token in sample["anns"]:
            frame.append(j)
            anns.append(nusc.get("sample_annotation", ann_token))
        tok = sample["next"]
    if not tokens:
        raise DataError(f"{where}: scene {scene['name']} ({scene['token']}) has no samples")
    ts_us = np.asarray(ts, np.int64)
    status = _can_status(can, scene["name"], ts_us) if can is not None else None
    arr = lambda v, shape, dt=np.float64: np.asarray(v, dt).reshape(shape)
    box_frame = arr(frame, (-1,), np.int64)
    size = arr([a["size"] for a in anns], (-1, 3))
    return SceneLog(
        scene_token=scene["token"],
        scene_name=scene["name"],
        source=where,
        sample_tokens=tokens,
        timestamps=ts_us * 1e-6,
        ego_xy=np.asarray(xy, np.float64),
        ego_yaw=np.asarray(yaw, np.float64),
        ego_status=status,
        box_frame=box_frame,
        box_xy=arr([a["translation"][:2] for a in anns], (-1, 2)),
        box_size=size[:, [1, 0]],  # wlh -> (length, width)
        box_yaw=geometry.yaws_from_quaternions(arr([a["rotation"] for a in anns], (-1, 4))),
        box_velocity=box_velocities(nusc, anns, ts_us[box_frame]),
        box_category=arr([categories.from_nuscenes(a["category_name"]) for a in anns], (-1,), np.int32),
        box_lidar_points=arr([a["num_lidar_pts"] for a in anns], (-1,), np.int32),
        map=chunks,
    )


def scene_table_names(dataroot, version: str) -> list[str]:
    """The scene names of `scene.json`, in dataset order, read without the devkit (whose index takes seconds):
    enough to know which scenes a conversion covers, e.g. to find its store already complete."""
    path = _table_root(dataroot, version) / "scene.json"
    try:
        rows = json.loads(path.read_text())
        return [str(r["name"]) for r in rows]
    except ValueError as e:
        raise DataError(f"{path}: malformed JSON ({e})") from e
    except (TypeError, KeyError) as e:
        raise DataError(f"{path}: every scene record needs a 'name' ({type(e).__name__}: {e})") from e


def iter_scenes(dataroot, version: str, split: str = "all", *, points_per_polyline: int = 20, chunk_length: float = 20.0,
                use_map: bool = True, use_can_bus: bool = True):  # fmt: skip
    """(scene name, loader) pairs for a split, in dataset order; maps are built once per location.

    The devkit (tables, index, CAN bus) loads on the first scene loaded, not here: a conversion found
    complete never pays for it."""
    names = scene_names_for_split(dataroot, version, split, scene_table_names(dataroot, version))
    maps: dict[str, MapChunks | None] = {}

    @functools.cache
    def devkit():
        nusc = load_nuscenes(dataroot, version)
        can = None
        if use_can_bus and (pathlib.Path(dataroot) / "can_bus").is_dir():
            from nuscenes.can_bus.can_bus_api import NuScenesCanBus

            can = NuScenesCanBus(dataroot=str(dataroot))
        return nusc, can, {s["name"]: s for s in nusc.scene}

    def load(name):
        nusc, can, by_name = devkit()
        scene = by_name[name]
        location = nusc.get("log", scene["log_token"])["location"]
        if use_map and location not in maps:
            maps[location] = map_chunks(
                dataroot, location, points_per_polyline=points_per_polyline, chunk_length=chunk_length
            )
        return scene_log(nusc, scene, chunks=maps.get(location), can=can)

    return [(n, (lambda n=n: load(n))) for n in names]
