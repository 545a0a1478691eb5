"""Synthetic driving scenes written as a nuScenes-format dataset.

The project's embedded default data: `generate(out_dir, num_scenes=, seed=)`
writes `out_dir/<version>/*.json` (the 13 tables `NuScenes` loads, plus
`splits.json`), `out_dir/maps/expansion/<location>.json` (a map-expansion
file `NuScenesMap` loads: nodes, lines, polygons, lanes, lane connectors
with arcline paths, dividers, drivable area, pedestrian crossings) and
`out_dir/can_bus/scene-XXXX_pose.json` (CAN bus `pose` messages), so the
devkit converter reads it exactly as it reads nuScenes. No sensor files are
written (the converter reads none).

The scenes come from the simulator `nsjax.data.synthetic_sim` (its world,
families and ego expert are described there), placed 1 km apart on one map.
Simulation at 10 Hz, keyframes every 5th step (2 Hz), like nuScenes.
Everything is deterministic from `seed`.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import math
import multiprocessing
import os
import pathlib

import numpy as np

from nsjax import io
from nsjax.data import geometry, longtail
from nsjax.data.synthetic_sim import (  # noqa: F401  (re-exported: the simulator's constants are part of this module's API)
    A_EMERGENCY,
    A_LAT_MAX,
    A_MAX,
    ARM,
    B_COMFORT,
    BOX,
    EGO_SIZE,
    FAMILIES,
    INNER,
    KEYFRAME_EVERY,
    LANE_WIDTH,
    OUTER,
    R_LEFT,
    R_RIGHT,
    ROAD_HALF,
    SIM_DT,
    SPEED_LIMIT,
    Scene,
    rotate_quarter,
    approach_geometry,
    lane_path,
    route,
)

# The families in the proportions of real driving (docs/synthetic_calibration.md): scene j gets
# SCHEDULE[(j + seed) % len(SCHEDULE)]; its first len(FAMILIES) entries are every family once (with
# seed 0, scenes 0-8 hold every safety case); the rest weight cruising, following in
# stop-and-go traffic and turns (fitted to the ego-train standing-still and |lateral at 3 s| > 2 m shares).
SCHEDULE = FAMILIES + ("cruise", "turn_right", "follow_brake", "turn_left", "turn_right", "cruise", "turn_left", "follow_brake",
                      "turn_right", "turn_left")  # fmt: skip
# Named family schedules (`nsjax data convert --source synthetic --suite NAME`): the default training data, and
# the long-tail suite of pre-crash scenarios (nsjax.data.longtail), every family in turn.
SUITES = {"default": SCHEDULE, "longtail": longtail.FAMILIES}
SUITE_SECONDS = {"longtail": longtail.SECONDS}  # a suite's own scene length (the default one's: the data config's)
LOCATION = "singapore-onenorth"  # the devkit accepts only the four nuScenes map names
VERSION = "v1.0-synthetic"
GENERATOR_FILE = "generator.json"  # completion marker with the generate() parameters
SCENE_SPACING = 1000.0  # m between scene origins on the shared map
LIDAR_RANGE = 70.0  # m, boxes farther than this get no lidar points
LIDAR_TRANSLATION = [0.943713, 0.0, 1.84023]  # m, LIDAR_TOP in the ego frame (as nuScenes)
LIDAR_YAW = -math.pi / 2  # LIDAR_TOP x points right, y forward
CATEGORY_NAMES = ("vehicle.car", "vehicle.truck", "human.pedestrian.adult", "movable_object.trafficcone",
                  "movable_object.barrier", "movable_object.debris", "vehicle.bicycle")  # fmt: skip


def _token(*parts) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


# ----------------------------------------------------------------------------- nuScenes writer


class _MapWriter:
    """Accumulates map-expansion records (nodes, lines, polygons and layers)."""

    def __init__(self):
        self.layers = {k: [] for k in ("polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane",
                                        "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider",
                                        "lane_divider", "traffic_light", "lane_connector")}  # fmt: skip
        self.arcline = {}
        self.connectivity = {}

    def _nodes(self, pts, key):
        toks = []
        for i, (x, y) in enumerate(np.asarray(pts, np.float64)):
            tok = _token(key, "node", i)
            self.layers["node"].append({"token": tok, "x": float(x), "y": float(y)})
            toks.append(tok)
        return toks

    def polygon(self, pts, key) -> str:
        tok = _token(key, "polygon")
        self.layers["polygon"].append({"token": tok, "exterior_node_tokens": self._nodes(pts, key), "holes": []})
        return tok

    def line(self, pts, key) -> str:
        tok = _token(key, "line")
        self.layers["line"].append({"token": tok, "node_tokens": self._nodes(pts, key)})
        return tok

    def to_json(self, canvas) -> dict:
        out = {
            "version": "1.3",
            "canvas_edge": list(canvas),
            "arcline_path_3": self.arcline,
            "connectivity": self.connectivity,
        }
        out.update(self.layers)
        return out


def _rect(x0, y0, x1, y1):
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def _arcline_straight(a, b):
    yaw = math.atan2(b[1] - a[1], b[0] - a[0])
    return {"start_pose": [a[0], a[1], yaw], "end_pose": [b[0], b[1], yaw], "shape": "LSL", "radius": 999.0,
            "segment_length": [0.0, float(math.hypot(b[0] - a[0], b[1] - a[1])), 0.0]}  # fmt: skip


def _arcline_turn(pts, left: bool, r: float):
    d0, d1 = pts[1] - pts[0], pts[-1] - pts[-2]
    y0, y1 = math.atan2(d0[1], d0[0]), math.atan2(d1[1], d1[0])
    return {"start_pose": [float(pts[0][0]), float(pts[0][1]), y0], "end_pose": [float(pts[-1][0]), float(pts[-1][1]), y1],
            "shape": "LSL" if left else "RSR", "radius": float(r), "segment_length": [r * math.pi / 2, 0.0, 0.0]}  # fmt: skip


def write_scene_map(mw: _MapWriter, origin, key, crosswalks) -> None:
    """Lanes, connectors, dividers, drivable area and crossings of one scene's intersection."""
    ox, oy = origin
    sh = lambda p: np.asarray(p, np.float64) + np.array([ox, oy])
    g = approach_geometry()
    area = []
    area.append(mw.polygon(sh(_rect(-ARM, -ROAD_HALF, ARM, ROAD_HALF)), (key, "da", 0)))
    area.append(mw.polygon(sh(_rect(-ROAD_HALF, -ARM, ROAD_HALF, ARM)), (key, "da", 1)))
    area.append(mw.polygon(sh(_rect(-BOX, -BOX, BOX, BOX)), (key, "da", 2)))
    mw.layers["drivable_area"].append({"token": _token(key, "drivable"), "polygon_tokens": area})
    for k in range(4):
        for ln, y in (("inner", INNER), ("outer", OUTER)):
            for part, (xa, xb) in (("in", (-ARM, -BOX)), ("out", (BOX, ARM))):
                tok = _token(key, "lane", k, ln, part)
                poly = rotate_quarter(np.asarray(_rect(xa, y - LANE_WIDTH / 2, xb, y + LANE_WIDTH / 2)), k)
                mw.layers["lane"].append({"token": tok, "polygon_token": mw.polygon(sh(poly), (key, "lanepoly", k, ln, part)),
                                          "lane_type": "CAR", "from_edge_line_token": None, "to_edge_line_token": None,
                                          "left_lane_divider_segments": [], "right_lane_divider_segments": []})  # fmt: skip
                a, b = sh(rotate_quarter(np.array([[xa, y], [xb, y]]), k))
                mw.arcline[tok] = [_arcline_straight(a, b)]
                mw.connectivity[tok] = {"incoming": [], "outgoing": []}
            conn = [("straight", g[f"straight_{ln}"], None)]
            if ln == "inner":
                conn.append(("left", g["left"], (True, R_LEFT)))
            else:
                conn.append(("right", g["right"], (False, R_RIGHT)))
            for name, pts, turn in conn:
                tok = _token(key, "connector", k, ln, name)
                pts_w = sh(rotate_quarter(pts, k))
                mw.layers["lane_connector"].append(
                    {
                        "token": tok,
                        "polygon_token": mw.polygon(pts_w[[0, len(pts_w) // 2, -1]], (key, "connpoly", k, ln, name)),
                    }
                )
                mw.arcline[tok] = [
                    _arcline_straight(pts_w[0], pts_w[-1]) if turn is None else _arcline_turn(pts_w, *turn)
                ]
                mw.connectivity[tok] = {"incoming": [], "outgoing": []}
        # Dashed divider between the two lanes of a direction, on both arms; centre divider of the road.
        for part, (xa, xb) in (("in", (-ARM, -BOX)), ("out", (BOX, ARM))):
            line = sh(rotate_quarter(np.array([[xa, -LANE_WIDTH], [xb, -LANE_WIDTH]]), k))
            mw.layers["lane_divider"].append({"token": _token(key, "ld", k, part), "line_token": mw.line(line, (key, "ldl", k, part)),
                                              "lane_divider_segments": []})  # fmt: skip
        if k < 2:
            for part, (xa, xb) in (("w", (-ARM, -BOX)), ("e", (BOX, ARM))):
                line = sh(rotate_quarter(np.array([[xa, 0.0], [xb, 0.0]]), k))
                mw.layers["road_divider"].append({"token": _token(key, "rd", k, part), "line_token": mw.line(line, (key, "rdl", k, part)),
                                                  "road_segment_token": None})  # fmt: skip
    for j, cw in enumerate(crosswalks):
        (x0, y0), (x1, y1) = cw.min(0), cw.max(0)
        mw.layers["ped_crossing"].append({"token": _token(key, "pc", j), "polygon_token": mw.polygon(sh(_rect(x0, y0, x1, y1)), (key, "pcp", j)),
                                          "road_segment_token": None})  # fmt: skip


def _write_mask_png(path: pathlib.Path) -> None:
    """The semantic-prior raster the devkit insists exists (it only renders it; 1 px blank)."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    io.atomic_write(path, lambda f: Image.new("L", (1, 1), 0).save(f, format="PNG"))


def _lidar_points(dist, size) -> int:
    if dist > LIDAR_RANGE:
        return 0
    return int(max(1, 4000.0 * size[0] * size[2] / (dist * dist + 4.0)))


# Below this many scenes the simulations run in this process. A worker starts in ~0.25 s (spawn, then numpy and
# the simulator: nsjax.data imports no jax), but a pool pays only where a core is idle: `make train`'s 6 validation
# scenes are simulated while the train step compiles on the other core, its 48 training scenes on both cores.
PARALLEL_MIN_SCENES = 16


def _simulate(family: str, seed: int, j: int, seconds: float) -> tuple[Scene, int]:
    """Scene j of `seed`, run to the end: (scene, steps). Deterministic from (seed, j), in any process."""
    scene_class = longtail.LongTailScene if family in longtail.FAMILIES else Scene
    sim = scene_class(family, np.random.default_rng([seed, j]), seconds)
    return sim, sim.run()


def _simulations(families: tuple, seed: int, num_scenes: int, seconds: float, workers: int):
    """`_simulate` of scenes 0..num_scenes-1, in order; over `workers` spawned processes when that pays."""
    jobs = [(families[(j + seed) % len(families)], seed, j, seconds) for j in range(num_scenes)]
    if workers <= 1 or num_scenes < PARALLEL_MIN_SCENES:
        yield from (_simulate(*job) for job in jobs)
        return
    # spawn, not fork: the caller may hold JAX's threads, which a fork does not copy (a deadlock risk)
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        yield from pool.map(_simulate, *zip(*jobs))


def default_workers() -> int:
    """Processes for the scene simulations: the cores this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def generate(out_dir, *, num_scenes: int = 24, seed: int = 0, seconds: float = 20.0, val_every: int = 5,
             families: tuple = SCHEDULE, progress: bool = False, workers: int | None = None) -> pathlib.Path:  # fmt: skip
    """Writes a nuScenes-format synthetic dataset; returns `out_dir`.

    Scene j has family families[(j + seed) % len(families)] (with the default
    SCHEDULE and seed 0 every family appears once num_scenes >= 9); scenes j with j % val_every
    == val_every - 1 form the "val" split of `splits.json`, the rest "train".
    `workers` (default: the usable cores) processes simulate the scenes when there are at least
    PARALLEL_MIN_SCENES of them; the dataset is the same for any number.
    """
    from tqdm.auto import tqdm

    if num_scenes < 1:
        raise ValueError(f"num_scenes must be >= 1, got {num_scenes}")
    out = pathlib.Path(out_dir)
    table_dir = out / VERSION
    for d in (table_dir, out / "maps" / "expansion", out / "can_bus"):
        d.mkdir(parents=True, exist_ok=True)
    T = {k: [] for k in ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
                         "log", "scene", "sample", "sample_data", "sample_annotation", "map")}  # fmt: skip
    cat_tok = {}
    for name in CATEGORY_NAMES:
        cat_tok[name] = _token("category", name)
        T["category"].append({"token": cat_tok[name], "name": name, "description": f"synthetic {name}"})
    vis_tok = _token("visibility", 4)
    T["visibility"].append(
        {"token": vis_tok, "level": "v80-100", "description": "visibility of whole object is between 80 and 100%"}
    )
    sensor_tok = _token("sensor", "LIDAR_TOP")
    T["sensor"].append({"token": sensor_tok, "channel": "LIDAR_TOP", "modality": "lidar"})
    cs_tok = _token("calibrated_sensor", "LIDAR_TOP")
    T["calibrated_sensor"].append({"token": cs_tok, "sensor_token": sensor_tok, "translation": LIDAR_TRANSLATION,
                                   "rotation": geometry.quaternion_from_yaw(LIDAR_YAW), "camera_intrinsic": []})  # fmt: skip
    mw = _MapWriter()
    splits = {"train": [], "val": []}
    log_tokens = []
    simulations = _simulations(families, seed, num_scenes, seconds, default_workers() if workers is None else workers)
    for j, (sim, n_steps) in enumerate(
        tqdm(simulations, total=num_scenes, desc="synthetic scenes", disable=not progress)
    ):
        origin = (500.0 + j * SCENE_SPACING, 500.0)
        write_scene_map(mw, origin, ("scene", seed, j), sim.crosswalks)
        name = f"scene-{j:04d}"
        splits["val" if j % val_every == val_every - 1 else "train"].append(name)
        log_tok = _token(seed, j, "log")
        log_tokens.append(log_tok)
        T["log"].append({"token": log_tok, "logfile": f"synthetic-{seed}-{j}", "vehicle": "synthetic", "date_captured": "2026-01-01",
                         "location": LOCATION})  # fmt: skip
        scene_tok = _token(seed, j, "scene")
        keysteps = list(range(0, n_steps, KEYFRAME_EVERY))
        sample_toks = [_token(seed, j, "sample", i) for i in range(len(keysteps))]
        base_us = 1_600_000_000_000_000 + j * 100_000_000
        ts = [base_us + int(round(st * SIM_DT * 1e6)) for st in keysteps]
        T["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": len(keysteps), "first_sample_token": sample_toks[0],
                           "last_sample_token": sample_toks[-1], "name": name, "description": _describe(sim)})  # fmt: skip
        can = []
        for st, h in enumerate(sim.ego.history):
            x, y, yaw, v, a, yr = h
            can.append({"utime": base_us + int(round(st * SIM_DT * 1e6)), "pos": [x + origin[0], y + origin[1], 0.0],
                        "orientation": geometry.quaternion_from_yaw(yaw), "vel": [v, 0.0, 0.0], "accel": [a, 0.0, 9.81],
                        "rotation_rate": [0.0, 0.0, yr]})  # fmt: skip
        io.write_json(out / "can_bus" / f"{name}_pose.json", can, indent=None)
        inst_anns = {}
        for i, st in enumerate(keysteps):
            T["sample"].append({"token": sample_toks[i], "timestamp": ts[i], "prev": sample_toks[i - 1] if i else "",
                                "next": sample_toks[i + 1] if i + 1 < len(keysteps) else "", "scene_token": scene_tok})  # fmt: skip
            x, y, yaw = sim.ego.history[st][:3]
            pose_tok = _token(seed, j, "ego_pose", i)
            T["ego_pose"].append({"token": pose_tok, "timestamp": ts[i], "rotation": geometry.quaternion_from_yaw(yaw),
                                  "translation": [x + origin[0], y + origin[1], 0.0]})  # fmt: skip
            T["sample_data"].append({"token": _token(seed, j, "sd", i), "sample_token": sample_toks[i], "ego_pose_token": pose_tok,
                                     "calibrated_sensor_token": cs_tok, "timestamp": ts[i], "fileformat": "pcd", "is_key_frame": True,
                                     "height": 0, "width": 0, "filename": f"samples/LIDAR_TOP/{name}-{i:03d}.pcd.bin",
                                     "prev": _token(seed, j, "sd", i - 1) if i else "",
                                     "next": _token(seed, j, "sd", i + 1) if i + 1 < len(keysteps) else ""})  # fmt: skip
            lidar = np.array([x + math.cos(yaw) * LIDAR_TRANSLATION[0], y + math.sin(yaw) * LIDAR_TRANSLATION[0]])
            for q, actor in enumerate(sim.actors):
                if actor is sim.ego or actor.history[st] is None:
                    continue
                ax, ay, ayaw = actor.history[st][:3]
                l, w, h = actor.size
                inst_anns.setdefault(q, []).append(
                    {"token": _token(seed, j, "ann", q, i), "sample_token": sample_toks[i], "instance_token": _token(seed, j, "inst", q),
                     "visibility_token": vis_tok, "attribute_tokens": [], "translation": [ax + origin[0], ay + origin[1], h / 2],
                     "size": [w, l, h], "rotation": geometry.quaternion_from_yaw(ayaw),
                     "num_lidar_pts": _lidar_points(float(np.hypot(ax - lidar[0], ay - lidar[1])), actor.size), "num_radar_pts": 0}
                )  # fmt: skip
        for q, anns in inst_anns.items():
            for a_i, ann in enumerate(anns):
                ann["prev"] = anns[a_i - 1]["token"] if a_i else ""
                ann["next"] = anns[a_i + 1]["token"] if a_i + 1 < len(anns) else ""
            T["sample_annotation"].extend(anns)
            T["instance"].append({"token": _token(seed, j, "inst", q), "category_token": cat_tok[sim.actors[q].category],
                                  "nbr_annotations": len(anns), "first_annotation_token": anns[0]["token"],
                                  "last_annotation_token": anns[-1]["token"]})  # fmt: skip
    T["map"].append({"token": _token(seed, "map"), "log_tokens": log_tokens, "category": "semantic_prior",
                     "filename": f"maps/{LOCATION}.png"})  # fmt: skip
    _write_mask_png(out / "maps" / f"{LOCATION}.png")
    for name, rows in T.items():
        io.write_json(table_dir / f"{name}.json", rows, indent=None)
    io.write_json(table_dir / "splits.json", splits)
    io.write_json(
        out / "maps" / "expansion" / f"{LOCATION}.json",
        mw.to_json((1000.0 + num_scenes * SCENE_SPACING, 1000.0 + ARM * 2)),
        indent=None,
    )
    # Written last: a dataset without it is incomplete and is regenerated.
    io.write_json(
        table_dir / GENERATOR_FILE,
        generator_params(num_scenes=num_scenes, seed=seed, seconds=seconds, val_every=val_every, families=families),
    )
    print(f"wrote synthetic nuScenes-format dataset {out} ({num_scenes} scenes, version {VERSION})")
    return out


def _describe(sim: Scene) -> str:
    """The scene table's description: the family, and a long-tail variant's drawn parameters."""
    params = getattr(sim, "params", None)
    return f"synthetic family={sim.family}" + (
        f" params={json.dumps({k: round(v, 3) for k, v in params.items()})}" if params else ""
    )


def scene_families(generator: dict) -> dict[str, str]:
    """{scene token: family} of a dataset written with these generate() parameters (a store manifest's
    source.generator): scene j of seed has family families[(j + seed) % len(families)]."""
    try:
        seed, families, n = int(generator["seed"]), list(generator["families"]), int(generator["num_scenes"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"not a synthetic generator record (seed, families, num_scenes): {e}") from e
    return {_token(seed, j, "scene"): families[(j + seed) % len(families)] for j in range(n)}


def generator_params(**kw) -> dict:
    return {
        "generator": "nsjax.data.synthetic",
        # Bumped whenever the same parameters write different scenes, so finished datasets are made again
        # (3: barrier rows and cone groups cut at their kerb segment's end).
        "format": 3,
        **{k: list(v) if isinstance(v, tuple) else v for k, v in kw.items()},
    }


def is_complete(out_dir, **params) -> bool:
    """Whether `out_dir` holds a finished dataset written with exactly these generate() parameters."""
    path = pathlib.Path(out_dir) / VERSION / GENERATOR_FILE
    try:
        return json.loads(path.read_text()) == generator_params(**params)
    except (OSError, ValueError):
        return False
