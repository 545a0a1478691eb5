"""Perception-noise generator: a nuScenes results file from a store's ground truth (docs/perception.md).

`nsjax data perturb --store DIR --out RESULTS.json --preset light|medium|heavy`
reads the GT agents of every sample of a store (ego frame), applies the
seeded error models of `NoiseModel` (position / velocity noise growing with
range, heading noise, missed detections per class growing with range and
under an occlusion proxy, false positives, track switches, score
calibration) and writes the boxes in the global frame as a nuScenes
tracking (or detection) results file, keyed by the store's sample tokens.
`--preset none` writes the ground truth itself: converting the same source
with `--perception` of that file reproduces the GT store's agents.

The store keeps no instance tokens, so GT identities are recovered by
associating each sample's agents with the next sample's: constant-velocity
prediction over the keyframe interval, greedy nearest match of the same
category within `ASSOCIATION_GATE`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib

import numpy as np

from nsjax import vocab
from nsjax.data import geometry
from nsjax.data.perception import PerceptionError
from nsjax.data.store import open_store

ASSOCIATION_GATE = 2.0  # m between a constant-velocity prediction and the next keyframe's box
# nsjax category -> results class written (a nuScenes detection class where one exists) and a box height (m).
RESULT_CLASS = {"vehicle": "car", "pedestrian": "pedestrian", "cyclist": "bicycle", "barrier": "barrier",
                "traffic_cone": "traffic_cone", "other": "other"}  # fmt: skip
HEIGHT = {"vehicle": 1.7, "pedestrian": 1.75, "cyclist": 1.5, "barrier": 1.0, "traffic_cone": 1.0, "other": 1.0}
# Typical (length, width) of false positives per class (m).
FP_SIZE = {"vehicle": (4.6, 1.9), "pedestrian": (0.7, 0.7), "cyclist": (1.8, 0.6), "barrier": (2.0, 0.5),
           "traffic_cone": (0.4, 0.4), "other": (1.0, 1.0)}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """Error models, each independent and seeded (docs/perception.md has the formulas).

    Attributes:
      pos_std, pos_std_per_m: position noise std per axis (m) = pos_std + pos_std_per_m * range.
      vel_std, vel_std_per_m: velocity noise std per axis (m/s) = vel_std + vel_std_per_m * range.
      heading_std: heading noise std (rad).
      miss_vehicle ... miss_other: miss probability at range 0 per class.
      miss_per_m: added miss probability per metre of range.
      miss_occluded: added miss probability when the occlusion proxy holds.
      fp_rate: mean false positives per sample (Poisson), uniform over the disc of radius fp_range (m).
      switch_rate: probability per detected track and sample that it continues under a fresh id.
      tp_score_a, tp_score_b / fp_score_a, fp_score_b: Beta scores of true / false positives (a = 0: score 1).
    """

    pos_std: float = 0.0
    pos_std_per_m: float = 0.0
    vel_std: float = 0.0
    vel_std_per_m: float = 0.0
    heading_std: float = 0.0
    miss_vehicle: float = 0.0
    miss_pedestrian: float = 0.0
    miss_cyclist: float = 0.0
    miss_barrier: float = 0.0
    miss_traffic_cone: float = 0.0
    miss_other: float = 0.0
    miss_per_m: float = 0.0
    miss_occluded: float = 0.0
    fp_rate: float = 0.0
    fp_range: float = 50.0
    switch_rate: float = 0.0
    tp_score_a: float = 0.0
    tp_score_b: float = 1.0
    fp_score_a: float = 2.0
    fp_score_b: float = 5.0

    def miss_base(self) -> np.ndarray:
        """(NUM_CATEGORIES,) miss probability at range 0 by category code."""
        return np.asarray([getattr(self, f"miss_{c}") for c in vocab.CATEGORIES])


PRESETS = {
    "none": NoiseModel(),
    "light": NoiseModel(pos_std=0.1, pos_std_per_m=0.005, vel_std=0.1, vel_std_per_m=0.005, heading_std=0.03,
                        miss_vehicle=0.02, miss_pedestrian=0.05, miss_cyclist=0.05, miss_barrier=0.05, miss_traffic_cone=0.05,
                        miss_other=0.10, miss_per_m=0.002, miss_occluded=0.10, fp_rate=0.2, switch_rate=0.01,
                        tp_score_a=8.0, tp_score_b=2.0, fp_score_a=2.0, fp_score_b=5.0),
    "medium": NoiseModel(pos_std=0.2, pos_std_per_m=0.01, vel_std=0.3, vel_std_per_m=0.01, heading_std=0.08,
                         miss_vehicle=0.05, miss_pedestrian=0.10, miss_cyclist=0.10, miss_barrier=0.10, miss_traffic_cone=0.10,
                         miss_other=0.20, miss_per_m=0.005, miss_occluded=0.25, fp_rate=1.0, switch_rate=0.03,
                         tp_score_a=5.0, tp_score_b=2.0, fp_score_a=2.0, fp_score_b=3.0),
    "heavy": NoiseModel(pos_std=0.4, pos_std_per_m=0.02, vel_std=0.6, vel_std_per_m=0.02, heading_std=0.2,
                        miss_vehicle=0.10, miss_pedestrian=0.20, miss_cyclist=0.20, miss_barrier=0.20, miss_traffic_cone=0.20,
                        miss_other=0.30, miss_per_m=0.01, miss_occluded=0.40, fp_rate=3.0, switch_rate=0.08,
                        tp_score_a=3.0, tp_score_b=2.0, fp_score_a=2.0, fp_score_b=2.0),
}  # fmt: skip
FP_CLASSES = (("vehicle", 0.5), ("pedestrian", 0.3), ("traffic_cone", 0.1), ("barrier", 0.1))
# Bounds on overrides: beyond them a value is a typo, not a noise level (fp_rate=1e12 asked for 7 TiB).
MAX_FP_RATE = 100.0  # false positives per sample
MAX_FP_RANGE = 500.0  # m


def noise_model(preset: str = "medium", overrides=()) -> NoiseModel:
    """A preset with `key=value` overrides of its fields."""
    if preset not in PRESETS:
        raise PerceptionError(f"unknown --preset {preset!r}; expected one of {sorted(PRESETS)}")
    model = PRESETS[preset]
    fields = {f.name for f in dataclasses.fields(NoiseModel)}
    changes = {}
    for pair in overrides:
        key, sep, value = pair.partition("=")
        if not sep or key not in fields:
            raise PerceptionError(f"--set {pair!r}: expected KEY=VALUE with KEY one of {sorted(fields)}")
        try:
            changes[key] = float(value)
        except ValueError:
            raise PerceptionError(f"--set {pair!r}: value must be a number") from None
        if not math.isfinite(changes[key]) or changes[key] < 0:
            raise PerceptionError(f"--set {pair!r}: value must be a finite number >= 0")
        if (key.startswith("miss_") or key == "switch_rate") and changes[key] > 1:
            raise PerceptionError(f"--set {pair!r}: a probability, at most 1")
        if key == "fp_rate" and changes[key] > MAX_FP_RATE:
            raise PerceptionError(f"--set {pair!r}: at most {MAX_FP_RATE:g} false positives per sample")
        if key == "fp_range" and changes[key] > MAX_FP_RANGE:
            raise PerceptionError(f"--set {pair!r}: at most {MAX_FP_RANGE:g} m (a sensor's range)")
    return dataclasses.replace(model, **changes)


@dataclasses.dataclass
class GTFrame:
    """The GT agents of one sample, in its ego frame (float64).

    Attributes:
      token, scene_token: identifiers; ego_pose: (3,) global x, y, yaw; timestamp: s.
      xy: (n, 2) m; size: (n, 2) m (length, width); yaw: (n,) rad; velocity: (n, 2) m/s;
      category: (n,) int32; track: (n,) int64 GT identity (scene-unique, from association).
    """

    token: str
    scene_token: str
    ego_pose: np.ndarray
    timestamp: float
    xy: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    category: np.ndarray
    track: np.ndarray


def _to_global(frame_pose, xy):
    c, s = np.cos(frame_pose[2]), np.sin(frame_pose[2])
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1) + frame_pose[:2]


def _rotate_global(frame_pose, v):
    return _to_global(np.array([0.0, 0.0, frame_pose[2]]), v)


def associate(prev: GTFrame, cur: GTFrame, next_id: int) -> int:
    """Gives `cur` the track ids of `prev`'s agents it continues (greedy nearest, same category); returns the next free id."""
    dt = cur.timestamp - prev.timestamp
    pred = _to_global(prev.ego_pose, prev.xy) + _rotate_global(prev.ego_pose, prev.velocity) * dt
    here = _to_global(cur.ego_pose, cur.xy)
    d = (
        np.linalg.norm(pred[:, None] - here[None], axis=-1)
        if len(pred) and len(here)
        else np.zeros((len(pred), len(here)))
    )
    d = np.where(prev.category[:, None] == cur.category[None], d, np.inf)
    cur.track = np.full(len(here), -1, np.int64)
    used = np.zeros(len(pred), bool)
    for flat in np.argsort(d, axis=None, kind="stable"):
        i, j = divmod(int(flat), len(here))
        if d[i, j] > ASSOCIATION_GATE:
            break
        if not used[i] and cur.track[j] < 0:
            used[i], cur.track[j] = True, prev.track[i]
    fresh = cur.track < 0
    cur.track[fresh] = np.arange(next_id, next_id + fresh.sum())
    return next_id + int(fresh.sum())


def gt_frames(store) -> list[GTFrame]:
    """Every sample's GT agents in store order, with associated track ids per scene."""
    frames, prev, next_id = [], None, 0
    for i in range(len(store)):
        r = store.record(i)
        v = np.asarray(r["agents.valid"], bool)
        f = GTFrame(token=str(r["token"]), scene_token=str(r["scene_token"]), ego_pose=np.asarray(r["ego_pose"], np.float64),
                    timestamp=float(r["timestamp"]), xy=np.asarray(r["agents.boxes.center"], np.float64)[v],
                    size=np.asarray(r["agents.boxes.size"], np.float64)[v], yaw=np.asarray(r["agents.boxes.yaw"], np.float64)[v],
                    velocity=np.asarray(r["agents.velocity"], np.float64)[v], category=np.asarray(r["agents.category"], np.int32)[v],
                    track=np.zeros(0, np.int64))  # fmt: skip
        if prev is not None and prev.scene_token == f.scene_token and str(r["prev_token"]) == prev.token:
            next_id = associate(prev, f, next_id)
        else:
            next_id = 0
            f.track = np.arange(len(f.xy), dtype=np.int64)
            next_id = len(f.xy)
        frames.append(f)
        prev = f
    return frames


def occluded(xy, size) -> np.ndarray:
    """(n,) occlusion proxy: a nearer agent's angular extent, seen from the ego, covers this agent's bearing."""
    r = np.linalg.norm(xy, axis=-1)
    bearing = np.arctan2(xy[:, 1], xy[:, 0])
    half = np.arctan2(0.5 * size.max(axis=-1), np.maximum(r, 1e-6))
    diff = np.abs(geometry.wrap_angle(bearing[:, None] - bearing[None]))  # [target, occluder]
    cover = (r[None] < r[:, None]) & (diff < half[None])
    return cover.any(axis=1)


def _scores(rng, n, a, b):
    return np.ones(n) if a <= 0 else rng.beta(a, max(b, 1e-6), n)


@dataclasses.dataclass
class PerturbedFrame:
    """One sample's perturbed boxes (ego frame) and what was done, for the statistical tests.

    Attributes: xy, size, yaw, velocity, category, score, track (str) of the
    output boxes; gt_index: (m,) index of the GT agent of each box (-1: false
    positive); missed: (n,) bool per GT agent.
    """

    frame: GTFrame
    xy: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    category: np.ndarray
    score: np.ndarray
    track: list
    gt_index: np.ndarray
    missed: np.ndarray


def perturb_frame(
    f: GTFrame, model: NoiseModel, rng: np.random.Generator, ids: dict, first_fp: int = 0
) -> PerturbedFrame:
    """Applies every error model to one frame's GT agents (the one implementation of the error models).

    `ids` maps a GT track to the (id string, switch count) it was last detected
    under and is updated in place: track switches carry over between the
    frames of a scene that share it. False positives are named
    `fp-{first_fp}`, `fp-{first_fp + 1}`, ... Draws from `rng` in a fixed order,
    so a generator seeded alike gives the same frame.
    """
    miss_base = model.miss_base()
    fp_cats = np.asarray([vocab.code("category", c) for c, _ in FP_CLASSES])
    fp_p = np.asarray([p for _, p in FP_CLASSES])
    n = len(f.xy)
    r = np.linalg.norm(f.xy, axis=-1)
    p_miss = (
        miss_base[f.category] + model.miss_per_m * r + model.miss_occluded * occluded(f.xy, f.size)
        if n
        else np.zeros(0)
    )
    missed = rng.random(n) < np.clip(p_miss, 0.0, 1.0)
    sp = (model.pos_std + model.pos_std_per_m * r)[:, None]
    sv = (model.vel_std + model.vel_std_per_m * r)[:, None]
    xy = f.xy + rng.normal(size=(n, 2)) * sp
    vel = f.velocity + rng.normal(size=(n, 2)) * sv
    yaw = geometry.wrap_angle(f.yaw + rng.normal(size=n) * model.heading_std)
    score = _scores(rng, n, model.tp_score_a, model.tp_score_b)
    switch = rng.random(n) < model.switch_rate
    tracks = []
    for j in range(n):
        gt = int(f.track[j])
        name, k = ids.get(gt, (f"{f.scene_token}-{gt}", 0))
        if switch[j] and not missed[j] and gt in ids:
            k += 1
            name = f"{f.scene_token}-{gt}-s{k}"
        if not missed[j]:
            ids[gt] = (name, k)
        tracks.append(name)
    keep = ~missed
    m = rng.poisson(model.fp_rate) if model.fp_rate > 0 else 0
    rad = model.fp_range * np.sqrt(rng.random(m))
    ang = rng.uniform(-np.pi, np.pi, m)
    fcat = fp_cats[rng.choice(len(fp_cats), m, p=fp_p)] if m else np.zeros(0, np.int32)
    fsize = np.asarray([FP_SIZE[vocab.CATEGORIES[c]] for c in fcat]).reshape(-1, 2)
    fyaw = rng.uniform(-np.pi, np.pi, m)
    fscore = _scores(rng, m, model.fp_score_a, model.fp_score_b)
    return PerturbedFrame(
        frame=f,
        xy=np.concatenate([xy[keep], np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)]),
        size=np.concatenate([f.size[keep], fsize]),
        yaw=np.concatenate([yaw[keep], fyaw]),
        velocity=np.concatenate([vel[keep], np.zeros((m, 2))]),
        category=np.concatenate([f.category[keep], fcat]).astype(np.int32),
        score=np.concatenate([score[keep], fscore]),
        track=[t for t, k in zip(tracks, keep) if k] + [f"fp-{first_fp + q}" for q in range(m)],
        gt_index=np.concatenate([np.nonzero(keep)[0], np.full(m, -1)]),
        missed=missed,
    )  # fmt: skip


def perturb_frames(frames: list[GTFrame], model: NoiseModel, seed: int = 0) -> list[PerturbedFrame]:
    """Applies the error models to every frame, in order, from one generator (track switches carry over within a scene)."""
    rng = np.random.default_rng(seed)
    out, ids, n_fp, scene = [], {}, 0, None
    for f in frames:
        if f.scene_token != scene:
            scene, ids = f.scene_token, {}
        out.append(perturb_frame(f, model, rng, ids, n_fp))
        n_fp += int((out[-1].gt_index < 0).sum())
    return out


def results_json(frames: list[PerturbedFrame], kind: str = "tracking", meta: dict | None = None) -> dict:
    """The nuScenes results object of perturbed frames (global frame, boxes at z = 0)."""
    results = {}
    for p in frames:
        pose = p.frame.ego_pose
        xy, vel = _to_global(pose, p.xy), _rotate_global(pose, p.velocity)
        yaw = geometry.wrap_angle(p.yaw + pose[2])
        boxes = []
        for j in range(len(xy)):
            cat = vocab.CATEGORIES[int(p.category[j])]
            box = {"sample_token": p.frame.token, "translation": [float(xy[j, 0]), float(xy[j, 1]), 0.0],
                   "size": [float(p.size[j, 1]), float(p.size[j, 0]), HEIGHT[cat]],
                   "rotation": geometry.quaternion_from_yaw(float(yaw[j])), "velocity": [float(vel[j, 0]), float(vel[j, 1])]}  # fmt: skip
            if kind == "tracking":
                box.update(tracking_name=RESULT_CLASS[cat], tracking_score=float(p.score[j]), tracking_id=p.track[j])
            else:
                box.update(detection_name=RESULT_CLASS[cat], detection_score=float(p.score[j]), attribute_name="")
            boxes.append(box)
        results[p.frame.token] = boxes
    meta = dict(meta or {})
    meta.setdefault("use_camera", False)
    meta.setdefault("use_lidar", False)
    return {"meta": meta, "results": results}


def write_results(path, obj) -> pathlib.Path:
    path = pathlib.Path(path)
    if path.is_dir():
        raise PerceptionError(f"--out {path} is a directory; give a .json file")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(obj, separators=(",", ":")))
        os.replace(tmp, path)
    except OSError as e:
        raise PerceptionError(f"--out {path}: cannot write ({e.strerror or e})") from None
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def perturb_store(
    store_dir, out, *, preset: str = "medium", seed: int = 0, kind: str = "tracking", overrides=()
) -> dict:
    """Writes the perturbed results file of a store; returns a summary."""
    model = noise_model(preset, overrides)
    store = open_store(store_dir)
    frames = perturb_frames(gt_frames(store), model, seed)
    meta = {"generator": "nsjax data perturb", "store": pathlib.Path(store_dir).name, "store_fingerprint": store.manifest.get("fingerprint"),
            "preset": preset, "seed": seed, "model": dataclasses.asdict(model)}  # fmt: skip
    write_results(out, results_json(frames, kind, meta))
    n_gt = sum(len(p.missed) for p in frames)
    summary = {"samples": len(frames), "gt_agents": n_gt, "missed": int(sum(p.missed.sum() for p in frames)),
               "false_positives": int(sum((p.gt_index < 0).sum() for p in frames)), "boxes": int(sum(len(p.xy) for p in frames))}  # fmt: skip
    return summary


def run_command(args) -> None:
    s = perturb_store(args.store, args.out, preset=args.preset, seed=args.seed, kind=args.kind, overrides=args.set)
    print(f"wrote {args.out}: {args.kind} results for {s['samples']} samples, {s['boxes']} boxes "
          f"({s['gt_agents']} GT agents, {s['missed']} missed, {s['false_positives']} false positives; "
          f"preset {args.preset}, seed {args.seed})")  # fmt: skip
