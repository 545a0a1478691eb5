"""A slow, independent reference of the nuScenes planning metrics, and real-data loaders.

Written from the protocol text in docs/design.md and docs/metrics.md, not from `nsjax.metrics`: one
sample at a time in plain Python, box corners as shapely polygons
(`intersects`, so touching counts), frame changes as 3x3 homogeneous
matrices. Used by tests/test_metrics*.py and benchmarks/bench_metrics.py.
"""

from __future__ import annotations

import importlib
import json
import math
import pathlib
import pickle

import numpy as np
from shapely.geometry import Polygon

from nsjax import vocab

EGO_L, EGO_W, EGO_OFFSET, STILL = 4.084, 1.85, 0.5, 0.5  # m


# ----------------------------------------------------------------------------
# Reference metric.


def ref_headings(traj) -> list[float]:
    pts = [(0.0, 0.0)] + [(float(x), float(y)) for x, y in traj]
    first, last = pts[1], pts[-1]
    if math.hypot(last[0] - first[0], last[1] - first[1]) < STILL:
        return [0.0] * len(traj)
    yaws = []
    for k in range(1, len(pts)):
        behind = pts[k - 1]
        ahead = pts[k + 1] if k + 1 < len(pts) else pts[k]
        yaws.append(math.atan2(ahead[1] - behind[1], ahead[0] - behind[0]))
    return yaws


def box_polygon(x, y, length, width, yaw) -> Polygon:
    c, s = math.cos(yaw), math.sin(yaw)
    corners = []
    for dl, dw in ((0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5)):
        lx, ly = dl * length, dw * width
        corners.append((x + c * lx - s * ly, y + s * lx + c * ly))
    return Polygon(corners)


def ref_collisions(traj, boxes_per_step, valid_per_step, prefilter=True) -> list[bool]:
    """Per step: does the ego box touch any valid box of that step (prefilter: skip far boxes first)."""
    out = []
    for k, yaw in enumerate(ref_headings(traj)):
        x = traj[k][0] + EGO_OFFSET * math.cos(yaw)
        y = traj[k][1] + EGO_OFFSET * math.sin(yaw)
        ego = box_polygon(x, y, EGO_L, EGO_W, yaw)
        hit = False
        for box, ok in zip(boxes_per_step[k], valid_per_step[k]):
            bx, by, bl, bw, byaw = (float(v) for v in box)
            # Farther apart than the two circumscribed circles: cannot touch.
            far = math.hypot(bx - x, by - y) > 0.5 * (math.hypot(EGO_L, EGO_W) + math.hypot(bl, bw))
            if not ok or (prefilter and far):
                continue
            if ego.intersects(box_polygon(bx, by, bl, bw, byaw)):
                hit = True
                break
        out.append(hit)
    return out


def _pose_matrix(x, y, yaw) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def _hold_last(traj, valid):
    out, last = [], (0.0, 0.0)
    for p, ok in zip(traj, valid):
        if ok:
            last = (float(p[0]), float(p[1]))
        out.append(last)
    return out


def reference_evaluate(
    pred,
    gt,
    gt_valid,
    agent_boxes,
    agent_valid,
    scene_index,
    *,
    protocol="stp3",
    tpc_mode="momad",
    ego_pose=None,
    dt=0.5,
    prefilter=True,
) -> dict:
    n, t = len(pred), len(pred[0])
    k_tpc = t if tpc_mode == "momad" else t - 1
    l2, col, tpc = [0.0] * t, [0.0] * t, [0.0] * k_tpc
    count = tpc_count = 0
    prev_plan = [(0.0, 0.0)] * t
    for i in range(n):
        full = all(bool(v) for v in gt_valid[i])
        if protocol == "stp3" and not full:
            continue
        count += 1
        mask = [True] * t if protocol == "stp3" else [bool(v) for v in gt_valid[i]]
        gt_hit = ref_collisions(_hold_last(gt[i], gt_valid[i]), agent_boxes[i], agent_valid[i], prefilter)
        hit = ref_collisions(pred[i], agent_boxes[i], agent_valid[i], prefilter)
        for k in range(t):
            if mask[k]:
                l2[k] += math.dist(pred[i][k], gt[i][k])
                col[k] += 1.0 if (hit[k] and not gt_hit[k]) else 0.0
        if tpc_mode == "momad":
            tpc_count += 1
            for k in range(t):
                if mask[k]:
                    tpc[k] += math.dist(pred[i][k], prev_plan[k])
            prev_plan = [tuple(p) for p in pred[i]]
        elif i > 0 and scene_index[i] == scene_index[i - 1]:
            tpc_count += 1
            to_cur = np.linalg.inv(_pose_matrix(*ego_pose[i])) @ _pose_matrix(*ego_pose[i - 1])
            for k in range(t - 1):
                q = to_cur @ np.array([pred[i - 1][k + 1][0], pred[i - 1][k + 1][1], 1.0])
                if mask[k]:
                    tpc[k] += math.dist(pred[i][k], (q[0], q[1]))
    curves = {
        "l2": [v / count for v in l2],
        "col": [v / count for v in col],
        "tpc": [v / tpc_count if tpc_count else math.nan for v in tpc],
    }
    out = {}
    horizons = [h for h in range(1, 100) if h <= t * dt + 1e-9]
    for name, curve in curves.items():
        scale = 100.0 if name == "col" else 1.0
        for h in horizons:
            steps = int(round(h / dt))
            if protocol == "uniad":
                value = curve[steps - 1] if steps <= len(curve) else math.nan
            else:
                part = curve[: min(steps, len(curve))]
                value = sum(part) / len(part)
            out[f"{name}_{h}s"] = scale * value
        picked = [out[f"{name}_{h}s"] for h in (1, 2, 3) if h in horizons]
        out[f"{name}_avg"] = sum(picked) / len(picked)
    out["samples_evaluated"] = count
    out["tpc_samples"] = tpc_count
    return out


# ----------------------------------------------------------------------------
# Random inputs that exercise every rule.


def random_inputs(rng: np.random.Generator, *, n=60, t=6, a=8, scenes=6, spread=6.0) -> dict:
    """Plans, GT and agents with frequent collisions, stationary plans and partial GT."""
    speed = rng.uniform(0.0, 2.5, (n, 1, 1)) * (rng.random((n, 1, 1)) > 0.15)  # m per step; some stand still
    turn = rng.normal(0.0, 0.15, (n, 1))
    heading = np.cumsum(np.broadcast_to(turn, (n, t)), axis=1)
    steps = speed * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    gt = np.cumsum(steps + rng.normal(0.0, 0.05, (n, t, 2)), axis=1)
    pred = gt + np.cumsum(rng.normal(0.0, 0.4, (n, t, 2)), axis=1)
    pred[rng.random(n) < 0.1] *= 0.01  # near-stationary plans of moving GT
    gt_valid = np.ones((n, t), dtype=bool)
    cut = rng.random(n) < 0.2
    gt_valid[cut] = np.arange(t)[None, :] < rng.integers(0, t, cut.sum())[:, None]
    centre = gt[:, :, None, :] + rng.uniform(-spread, spread, (n, t, a, 2))
    size = np.stack([rng.uniform(0.5, 5.0, (n, t, a)), rng.uniform(0.4, 2.5, (n, t, a))], axis=-1)
    yaw = rng.uniform(-math.pi, math.pi, (n, t, a, 1))
    boxes = np.concatenate([centre, size, yaw], axis=-1)
    agent_valid = rng.random((n, t, a)) < 0.7
    scene_index = np.sort(rng.integers(0, scenes, n))
    ego_pose = np.concatenate([rng.uniform(-500, 500, (n, 2)), rng.uniform(-math.pi, math.pi, (n, 1))], axis=1)
    return dict(
        pred=pred,
        gt=gt,
        gt_valid=gt_valid,
        agent_boxes=boxes,
        agent_valid=agent_valid,
        scene_index=scene_index,
        ego_pose=ego_pose,
    )


# ----------------------------------------------------------------------------
# Real data from ../shared/data.


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """Allows numpy array reconstruction and builtin containers; rejects every other global."""

    _ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
    }

    def find_class(self, module, name):
        if (module, name) not in self._ALLOWED:
            raise pickle.UnpicklingError(f"global {module}.{name} is not allowed")
        if module.startswith("numpy.core"):
            module = module.replace("numpy.core", "numpy._core", 1)
        return getattr(importlib.import_module(module), name)


def motion_yaw(xy: np.ndarray) -> np.ndarray:
    """Heading of each point of a (K, 2) track from its neighbours (held where it stands still)."""
    ahead = np.concatenate([xy[1:], xy[-1:]])
    behind = np.concatenate([xy[:1], xy[:-1]])
    d = ahead - behind
    yaw = np.arctan2(d[:, 1], d[:, 0])
    moving = np.linalg.norm(d, axis=1) > 0.2
    for k in range(1, len(yaw)):  # hold the last heading while standing still
        if not moving[k]:
            yaw[k] = yaw[k - 1]
    return yaw


def to_local(xy: np.ndarray, pose) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = xy - np.asarray(pose[:2])
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def load_val_ego_samples(data_dir: pathlib.Path, t: int = 6) -> dict:
    """The 6,019 keyframes of the nuScenes val split: GT futures in each current ego frame."""
    with open(data_dir / "nuscenes-ego-trajectories" / "ego_trajectories_val.json") as f:
        doc = json.load(f)
    gts, valids, poses, scenes = [], [], [], []
    scene_id = 0
    for _, entries in sorted(doc["scenes"].items()):
        for entry in entries:
            xy = np.asarray(entry["trajectory"], dtype=np.float64)[:, :2]
            yaw = motion_yaw(xy)
            for i in range(len(xy)):
                pose = (xy[i, 0], xy[i, 1], yaw[i])
                fut = xy[i + 1 : i + 1 + t]
                local = np.zeros((t, 2))
                local[: len(fut)] = to_local(fut, pose)
                ok = np.arange(t) < len(fut)
                gts.append(local), valids.append(ok), poses.append(pose), scenes.append(scene_id)
            scene_id += 1
    return dict(
        gt=np.asarray(gts),
        gt_valid=np.asarray(valids),
        ego_pose=np.asarray(poses),
        scene_index=np.asarray(scenes, dtype=np.int64),
    )


def load_mini_scene_samples(path: pathlib.Path, t: int = 6) -> dict:
    """Keyframe samples of one nuScenes-mini ScenarioNet scene with its real agent boxes.

    Keyframes are every 5th 10 Hz step; future step k of keyframe i is step
    5 (i + k + 1). Boxes and GT are moved into each keyframe's ego frame.
    """
    with open(path, "rb") as f:
        scenario = _NumpyOnlyUnpickler(f).load()
    tracks = scenario["tracks"]
    sdc = scenario["metadata"].get("sdc_id") or "ego"
    ego = tracks[sdc]["state"]
    others = [tr for key, tr in tracks.items() if key != sdc]
    steps = len(ego["heading"])
    keys = list(range(0, steps, 5))
    kinds = {
        "VEHICLE": "vehicle",
        "PEDESTRIAN": "pedestrian",
        "CYCLIST": "cyclist",
        "TRAFFIC_BARRIER": "barrier",
        "TRAFFIC_CONE": "traffic_cone",
    }
    codes = [vocab.CATEGORIES.index(kinds.get(tr["type"], "other")) for tr in others]
    gts, valids, poses, boxes, bvalid, cats = [], [], [], [], [], []
    a = len(others)
    for i, step in enumerate(keys):
        pose = (ego["position"][step, 0], ego["position"][step, 1], ego["heading"][step])
        fut = [s for s in keys[i + 1 : i + 1 + t]]
        gt = np.zeros((t, 2))
        ok = np.zeros(t, dtype=bool)
        box = np.zeros((t, a, 5))
        box[..., 2:4] = 1.0
        bok = np.zeros((t, a), dtype=bool)
        for k, s in enumerate(fut):
            gt[k] = to_local(ego["position"][s, :2], pose)
            ok[k] = bool(ego["valid"][s])
            for j, tr in enumerate(others):
                st = tr["state"]
                if not st["valid"][s]:
                    continue
                box[k, j, 0:2] = to_local(st["position"][s, :2], pose)
                box[k, j, 2] = st["length"][s, 0]
                box[k, j, 3] = st["width"][s, 0]
                box[k, j, 4] = st["heading"][s] - pose[2]
                bok[k, j] = st["length"][s, 0] > 0 and st["width"][s, 0] > 0
        gts.append(gt), valids.append(ok), poses.append(pose), boxes.append(box), bvalid.append(bok)
        cats.append(np.broadcast_to(np.asarray(codes, dtype=np.int64), (t, a)))
    return dict(
        gt=np.asarray(gts),
        gt_valid=np.asarray(valids),
        ego_pose=np.asarray(poses),
        agent_boxes=np.asarray(boxes),
        agent_valid=np.asarray(bvalid),
        scene_index=np.zeros(len(keys), dtype=np.int64),
        agent_category=np.asarray(cats),
    )
