"""nuScenes ego keyframe trajectories (JSON) -> ego-only SceneLogs.

Input layout: {"split", "num_scenes", "scenes": {map_name: [{"scene_token",
"scene_name", "timestamps" (µs), "trajectory" [[x, y, z], ...]}, ...]}}.
There are no headings, agents or map: the heading of each keyframe is
derived from motion (`geometry.heading_from_motion`, central differences,
carried over while the ego stands still), ego status from the poses by
backward differences. Scenes are ordered by scene name; sample tokens are
"<scene token>-<keyframe index:03d>".
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from nsjax.data import geometry
from nsjax.data.scene import SceneLog
from nsjax.data.schema import DataError

MIN_HEADING_STEP = 0.2  # m, displacement over the difference window below which heading is carried over


def load_json(path) -> dict:
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"ego trajectories file not found: {path}")
    try:
        data = json.loads(path.read_text())
    except ValueError as e:
        raise DataError(f"{path}: malformed JSON ({e})") from e
    except RecursionError:
        raise DataError(f"{path}: malformed JSON (nested too deeply)") from None
    if not isinstance(data, dict) or not isinstance(data.get("scenes"), dict):
        raise DataError(f"{path}: expected an object with a 'scenes' mapping of map name -> scene list")
    for map_name, scenes in data["scenes"].items():
        if not isinstance(scenes, list) or not all(isinstance(e, dict) for e in scenes):
            raise DataError(f"{path}: scenes[{map_name!r}] must be a list of scene objects")
    return data


def scene_from_entry(entry: dict, *, map_name: str, where: str) -> SceneLog:
    for key in ("scene_token", "scene_name", "timestamps", "trajectory"):
        if key not in entry:
            raise DataError(f"{where}: scene entry in {map_name!r} lacks field {key!r}")
    name = str(entry["scene_name"])
    ts = np.asarray(entry["timestamps"], np.float64) * 1e-6  # µs -> s
    if len(ts) == 0:
        raise DataError(f"{where}: scene {name} ({entry['scene_token']}) has no keyframes")
    xyz = np.asarray(entry["trajectory"], np.float64)
    if xyz.ndim != 2 or xyz.shape[1] < 2 or len(xyz) != len(ts):
        raise DataError(f"{where}: scene {name}: trajectory shape {xyz.shape} does not match {len(ts)} timestamps")
    tokens = [f"{entry['scene_token']}-{k:03d}" for k in range(len(ts))]
    bad = ~np.isfinite(xyz[:, :2]).all(axis=1)
    if bad.any():
        raise DataError(
            f"{where}: scene {name} sample {tokens[int(np.argmax(bad))]}: non-finite ego pose field trajectory"
        )
    xy = xyz[:, :2]
    return SceneLog(
        scene_token=str(entry["scene_token"]),
        scene_name=name,
        source=where,
        sample_tokens=tokens,
        timestamps=ts,
        ego_xy=xy,
        ego_yaw=geometry.heading_from_motion(xy, min_step=MIN_HEADING_STEP),
        ego_status=None,
    )


def iter_scenes(path):
    """(scene key, loader) pairs, ordered by scene name."""
    data = load_json(path)
    entries = [(m, e) for m, lst in data["scenes"].items() for e in lst]
    entries.sort(key=lambda me: str(me[1].get("scene_name", "")))
    return [
        (str(e.get("scene_name")), (lambda m=m, e=e: scene_from_entry(e, map_name=m, where=str(path))))
        for m, e in entries
    ]


def default_file(root, split: str) -> pathlib.Path:
    """The split's file in the shared ego-trajectories folder (split = train | val)."""
    root = pathlib.Path(root)
    if root.is_file():
        return root
    if split not in ("train", "val"):
        raise DataError(f"ego trajectories split must be train or val, got {split!r}")
    return root / f"ego_trajectories_{split}.json"
