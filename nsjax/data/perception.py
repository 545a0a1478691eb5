"""nuScenes detection / tracking results files as the agents of a store (docs/perception.md).

A results file is the nuScenes submission JSON
  {"meta": {...}, "results": {sample_token: [box, ...]}}
with, per box, `translation` [x, y, z] (m, global), `size` [w, l, h] (m),
`rotation` [w, x, y, z] (global quaternion), `velocity` [vx, vy] (m/s,
global) and either `detection_name` / `detection_score` (a detection file)
or `tracking_name` / `tracking_score` / `tracking_id` (a tracking file).

`load_results` validates the whole file up front (one-line `PerceptionError`s
naming the file, sample token, box and field). `PerceptionAgents` is the
conversion hook of `nsjax.data.store.convert`: for every sample of a scene it
replaces the `agents.*` fields of the ground-truth record with the results
boxes of that sample token (score >= the threshold), in the keyframe's
planning frame with the converters' pose utilities (`nsjax.data.geometry`)
and selected exactly as annotations are (nearest first, within
`agent_range`, at most `max_agents`: `nsjax.data.scene`). Everything else in
the record, the future GT boxes of the collision metric included, stays
ground truth. Track ids go into the extra record field `agents.track_id`
(A,) int32: scene-local integers in order of first appearance, -1 for
detections (no id) and padding.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pathlib

import numpy as np

from nsjax import io, vocab
from nsjax.data import categories, geometry
from nsjax.data.scene import UNKNOWN_LIDAR_POINTS, SceneLog, Shapes, frame_slices
from nsjax.data.schema import DataError
from nsjax.data.store import RecordReader

# nuScenes detection / tracking class -> the annotation category it stands for (mapped by `categories.from_nuscenes`).
DETECTION_CLASSES = {
    "car": "vehicle.car",
    "truck": "vehicle.truck",
    "bus": "vehicle.bus.rigid",
    "trailer": "vehicle.trailer",
    "construction_vehicle": "vehicle.construction",
    "pedestrian": "human.pedestrian.adult",
    "motorcycle": "vehicle.motorcycle",
    "bicycle": "vehicle.bicycle",
    "traffic_cone": "movable_object.trafficcone",
    "barrier": "movable_object.barrier",
}
# A sensor sees a few tens of metres: a sample whose every box lies farther than this from the ego is in another frame.
FRAME_CHECK_RANGE = 150.0  # m
TRACK_ID_KEY = "agents.track_id"
KINDS = {"detection": ("detection_name", "detection_score"), "tracking": ("tracking_name", "tracking_score")}
# Physical bounds of a results box: beyond them a value is an error of the file, refused where it enters (a size of
# 1e30 converted and failed later in the simulator naming no file).
MAX_BOX_SIZE = 50.0  # m (the longest road trains are ~50 m)
MAX_BOX_SPEED = 100.0  # m/s


class PerceptionError(DataError):
    """A malformed results file, or one that does not fit the converted scenes."""


@dataclasses.dataclass
class SampleBoxes:
    """The results boxes of one sample (global frame).

    Attributes:
      xy: (n, 2) m centre; size: (n, 2) m (length, width); yaw: (n,) rad
      heading; velocity: (n, 2) m/s (0 where the file has NaN, as for
      annotations); category: (n,) int32 `vocab.CATEGORIES` code; score:
      (n,) float; track: n track id strings, or None in a detection file.
    """

    xy: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    category: np.ndarray
    score: np.ndarray
    track: list | None


@dataclasses.dataclass
class Results:
    """A validated results file: `kind` "detection" or "tracking", boxes by sample token."""

    path: str
    kind: str
    boxes: dict
    meta: dict
    sha256: str

    def describe(self, score_threshold: float) -> dict:
        """What the store manifest records about the perception it used."""
        return {"file": pathlib.Path(self.path).name, "sha256": self.sha256, "kind": self.kind,
                "score_threshold": float(score_threshold), "num_samples": len(self.boxes)}  # fmt: skip


def category_code(name, where: str) -> int:
    """nsjax category of a results class: a nuScenes detection class, a nuScenes category or an nsjax category name."""
    if not isinstance(name, str):
        raise PerceptionError(f"{where}: class name {name!r} is not a string")
    if name in DETECTION_CLASSES:
        return categories.from_nuscenes(DETECTION_CLASSES[name])
    if name in categories.NUSCENES_CATEGORIES:  # not any dotted name: a typo (pedestrain.adult) is no class
        return categories.from_nuscenes(name)
    if name in vocab.CATEGORIES:
        return vocab.code("category", name)
    raise PerceptionError(f"{where}: unknown class {name!r}; expected a nuScenes detection class {sorted(DETECTION_CLASSES)}, "
                          f"a nuScenes category (vehicle.car, ...) or an nsjax category {list(vocab.CATEGORIES)}")  # fmt: skip


def _numbers(box: dict, field: str, n: int, where: str, finite: bool = True) -> list[float]:
    if field not in box:
        raise PerceptionError(f"{where}: missing field {field!r}")
    v = box[field]
    if (
        not isinstance(v, (list, tuple))
        or len(v) != n
        or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
    ):
        raise PerceptionError(f"{where}: field {field!r} must be a list of {n} numbers, got {json.dumps(v)[:80]}")
    out = [float(x) for x in v]
    if finite and not all(math.isfinite(x) for x in out):
        raise PerceptionError(f"{where}: field {field!r} has non-finite values {out}")
    return out


def _sample_boxes(boxes, kind: str, where: str) -> SampleBoxes:
    name_key, score_key = KINDS[kind]
    if not isinstance(boxes, list):
        raise PerceptionError(f"{where}: expected a list of boxes, got {type(boxes).__name__}")
    xy, size, yaw, vel, cat, score, track = [], [], [], [], [], [], []
    for j, box in enumerate(boxes):
        at = f"{where} box {j}"
        if not isinstance(box, dict):
            raise PerceptionError(f"{at}: expected an object, got {type(box).__name__}")
        t = _numbers(box, "translation", 3, at)
        w, l, h = _numbers(box, "size", 3, at)
        if not (0 < w <= MAX_BOX_SIZE and 0 < l <= MAX_BOX_SIZE and 0 < h <= MAX_BOX_SIZE):
            raise PerceptionError(
                f"{at}: field 'size' must be positive [w, l, h], each at most {MAX_BOX_SIZE:g} m, got {box['size']}"
            )
        q = _numbers(box, "rotation", 4, at)
        if abs(math.sqrt(sum(x * x for x in q)) - 1.0) > 1e-2:
            raise PerceptionError(f"{at}: field 'rotation' is not a unit quaternion [w, x, y, z]: {q}")
        v = _numbers(box, "velocity", 2, at, finite=False)
        if any(math.isfinite(x) and abs(x) > MAX_BOX_SPEED for x in v):
            raise PerceptionError(f"{at}: field 'velocity' beyond {MAX_BOX_SPEED:g} m/s: {box['velocity']}")
        if name_key not in box:
            raise PerceptionError(f"{at}: missing field {name_key!r} (a {kind} file: {'/'.join(KINDS[kind])})")
        if score_key not in box:
            raise PerceptionError(f"{at}: missing field {score_key!r}")
        s = box[score_key]
        if not isinstance(s, (int, float)) or isinstance(s, bool) or not math.isfinite(s):
            raise PerceptionError(f"{at}: field {score_key!r} must be a finite number, got {s!r}")
        if kind == "tracking":
            if "tracking_id" not in box:
                raise PerceptionError(f"{at}: missing field 'tracking_id'")
            track.append(str(box["tracking_id"]))
        xy.append(t[:2])
        size.append((l, w))  # wlh -> (length, width), as for annotations
        yaw.append(geometry.yaw_from_quaternion(q))
        vel.append([x if math.isfinite(x) else 0.0 for x in v])  # NaN = unknown velocity, 0 as for annotations
        cat.append(category_code(box[name_key], f"{at}: field {name_key!r}"))
        score.append(float(s))
    arr = lambda v, shape, dt=np.float64: np.asarray(v, dt).reshape(shape)
    return SampleBoxes(arr(xy, (-1, 2)), arr(size, (-1, 2)), arr(yaw, (-1,)), arr(vel, (-1, 2)), arr(cat, (-1,), np.int32),
                       arr(score, (-1,)), track if kind == "tracking" else None)  # fmt: skip


def _file_kind(path, results: dict) -> str:
    for token, boxes in results.items():
        if isinstance(boxes, list) and boxes and isinstance(boxes[0], dict):
            first = boxes[0]
            if "tracking_name" in first or "tracking_id" in first:
                return "tracking"
            if "detection_name" in first:
                return "detection"
            raise PerceptionError(f"{path}: sample {token} box 0: missing field 'detection_name' or 'tracking_name'")
    return "detection"  # no box at all


def parse_results(obj, path: str, sha256: str = "") -> Results:
    """A Results from a parsed results JSON object (`path` names it in errors)."""
    if not isinstance(obj, dict):
        raise PerceptionError(f"{path}: expected an object with 'meta' and 'results', got {type(obj).__name__}")
    if "results" not in obj:
        raise PerceptionError(f"{path}: missing field 'results' (a nuScenes detection or tracking results file)")
    results = obj["results"]
    if not isinstance(results, dict):
        raise PerceptionError(
            f"{path}: field 'results' must map sample tokens to box lists, got {type(results).__name__}"
        )
    meta = obj.get("meta") or {}
    if not isinstance(meta, dict):
        raise PerceptionError(f"{path}: field 'meta' must be an object, got {type(meta).__name__}")
    kind = _file_kind(path, results)
    boxes = {str(tok): _sample_boxes(b, kind, f"{path}: sample {tok}") for tok, b in results.items()}
    return Results(path=str(path), kind=kind, boxes=boxes, meta=meta, sha256=sha256)


def load_results(path) -> Results:
    """Reads and validates a nuScenes detection or tracking results file."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise PerceptionError(f"perception results file not found: {path}")
    raw = path.read_bytes()
    try:
        obj = io.loads_json(raw)
    except io.DuplicateKeyError as e:
        raise PerceptionError(f"{path}: {e} in a JSON object (the results are ambiguous)") from None
    except ValueError as e:
        raise PerceptionError(f"{path}: malformed JSON ({e})") from None
    except RecursionError:
        raise PerceptionError(f"{path}: malformed JSON (nested too deeply)") from None
    return parse_results(obj, str(path), hashlib.sha256(raw).hexdigest()[:16])


def _token_hint(results: Results) -> str:
    example = next(iter(results.boxes), None)
    return f"; its tokens look like {example!r}" if example is not None else "; it has no samples"


def check_score_threshold(value, option: str = "--score-threshold") -> float:
    """The threshold as a float; PerceptionError unless it is a finite number in [0, 1] (NaN kept no box)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise PerceptionError(f"{option} {value!r}: expected a number in [0, 1]") from None
    if not math.isfinite(v) or not 0.0 <= v <= 1.0:
        raise PerceptionError(f"{option} {v}: expected a number in [0, 1]")
    return v


class PerceptionAgents:
    """Conversion hook: replaces the agents of each record of a scene by the results boxes of its sample token."""

    def __init__(self, results: Results, shapes: Shapes, score_threshold: float = 0.0):
        self.results, self.shapes, self.score_threshold = results, shapes, check_score_threshold(score_threshold)

    def scene_log(self, scene: SceneLog) -> tuple[SceneLog, list]:
        """The scene with its boxes replaced by the results boxes (score >= threshold), and each box's track id string."""
        frame, parts, tracks = [], [], []
        for j, token in enumerate(scene.sample_tokens):
            if token not in self.results.boxes:
                raise PerceptionError(f"{self.results.path}: no results for sample {token} (scene {scene.scene_name}, keyframe {j}); "
                                      f"a results file lists every sample ([] when nothing was detected){_token_hint(self.results)}")  # fmt: skip
            b = self.results.boxes[token]
            self._check_frame(b, scene, j, token)
            keep = np.nonzero(b.score >= self.score_threshold)[0]
            frame.append(np.full(len(keep), j, np.int64))
            parts.append([b.xy[keep], b.size[keep], b.yaw[keep], b.velocity[keep], b.category[keep]])
            tracks += [b.track[k] for k in keep] if b.track is not None else [None] * len(keep)
        cols = [np.concatenate([p[c] for p in parts]) for c in range(5)]
        n = len(tracks)
        log = dataclasses.replace(scene, box_frame=np.concatenate(frame), box_xy=cols[0], box_size=cols[1], box_yaw=cols[2],
                                  box_velocity=cols[3], box_category=cols[4].astype(np.int32),
                                  box_lidar_points=np.full(n, UNKNOWN_LIDAR_POINTS, np.int32), map=None)  # fmt: skip
        return log, tracks

    def _check_frame(self, b: SampleBoxes, scene: SceneLog, j: int, token: str) -> None:
        if not len(b.xy):
            return
        nearest = float(np.linalg.norm(b.xy - scene.ego_xy[j], axis=-1).min())
        if nearest > FRAME_CHECK_RANGE:
            x, y = scene.ego_xy[j]
            raise PerceptionError(f"{self.results.path}: sample {token}: every box lies over {FRAME_CHECK_RANGE:.0f} m from the ego "
                                  f"(nearest {nearest:.0f} m, ego at global ({x:.1f}, {y:.1f})): boxes must be in the global "
                                  "nuScenes frame")  # fmt: skip

    def __call__(self, scene: SceneLog, records: list[dict]) -> list[dict]:
        log, tracks = self.scene_log(scene)
        track_code = _track_codes(tracks)
        per_frame = frame_slices(log)
        for i, rec in enumerate(records):
            idx = per_frame[i]
            rec.update(
                agent_fields(
                    log.box_xy[idx],
                    log.box_size[idx],
                    log.box_yaw[idx],
                    log.box_velocity[idx],
                    log.box_category[idx],
                    track_code[idx],
                    (log.ego_xy[i], log.ego_yaw[i]),
                    self.shapes,
                )
            )
        return records


def _track_codes(tracks: list) -> np.ndarray:
    """Track id strings (None: a detection) -> int32 codes in order of first appearance, -1 for None."""
    ids: dict[str, int] = {}
    return np.asarray([-1 if t is None else ids.setdefault(t, len(ids)) for t in tracks], np.int32)


def agent_fields(xy, size, yaw, velocity, category, track_code, pose, shapes: Shapes) -> dict[str, np.ndarray]:
    """The `agents.*` record fields of one keyframe from its boxes in the global frame.

    `pose` is the ego's global (xy, yaw); boxes are taken nearest first within
    `shapes.agent_range`, at most `shapes.max_agents`, as annotations are
    (`nsjax.data.scene.pick_boxes`); `track_code` (n,) int32 goes into
    `agents.track_id` (-1: no id).
    """
    origin, ego_yaw = np.asarray(pose[0], np.float64), float(pose[1])
    A = shapes.max_agents
    local = geometry.to_local(np.asarray(xy, np.float64).reshape(-1, 2), origin, ego_yaw)
    dist = np.linalg.norm(local, axis=-1)
    near = np.flatnonzero(dist <= shapes.agent_range)
    keep = near[np.argsort(dist[near], kind="stable")][:A]
    n = len(keep)
    center, bsize, byaw, vel = (np.zeros((A, 2), np.float32), np.zeros((A, 2), np.float32), np.zeros(A, np.float32),
                                np.zeros((A, 2), np.float32))  # fmt: skip
    cat, tid, valid = np.zeros(A, np.int32), np.full(A, -1, np.int32), np.zeros(A, bool)
    center[:n], bsize[:n] = local[keep], np.asarray(size)[keep]
    byaw[:n] = geometry.wrap_angle(np.asarray(yaw)[keep] - ego_yaw)
    vel[:n] = geometry.rotate_to_local(np.asarray(velocity)[keep], ego_yaw)
    cat[:n], tid[:n], valid[:n] = np.asarray(category)[keep], np.asarray(track_code)[keep], True
    return {"agents.boxes.center": center, "agents.boxes.size": bsize, "agents.boxes.yaw": byaw, "agents.boxes.valid": valid,
            "agents.velocity": vel, "agents.category": cat, "agents.valid": valid.copy(), TRACK_ID_KEY: tid}  # fmt: skip


class PerceivedStore(RecordReader):
    """A sample store read with a results file's boxes as its agents (`--perception` of precompute and eval).

    The same replacement as a conversion with `--perception` (`PerceptionAgents`),
    done on read from each sample's global ego pose (`ego_pose`), so an existing
    store can be decided and evaluated on a detector's output without converting
    it again; everything else, the future GT boxes of the collision metric
    included, stays ground truth. Track ids are coded per scene in order of
    first appearance over the store's samples, as at conversion. Every sample
    token must have results (`[]` when nothing was detected).
    """

    def __init__(self, store, results: Results, score_threshold: float = 0.0):
        self.store, self.results, self.score_threshold = store, results, float(score_threshold)
        missing = [str(t) for t in store.tokens if str(t) not in results.boxes]
        if missing:
            raise PerceptionError(f"{results.path}: no results for {len(missing)} of {len(store)} samples of {store.path}, "
                                  f"e.g. {missing[0]!r}; a results file lists every sample ([] when nothing was detected)"
                                  f"{_token_hint(results)}")  # fmt: skip
        self.tokens, self.scene_tokens, self.shapes, self.path = (
            store.tokens,
            store.scene_tokens,
            store.shapes,
            store.path,
        )
        self.manifest = {**store.manifest, "perception": results.describe(score_threshold)}
        self.perception_id = f"{results.sha256[:16]}@{self.score_threshold:g}"
        self._codes = self._scene_track_codes()

    def _scene_track_codes(self) -> dict[str, dict[str, int]]:
        codes: dict[str, dict[str, int]] = {}
        for i in range(len(self.tokens)):  # store order: scene by scene, keyframes in time order
            b = self.results.boxes[str(self.tokens[i])]
            scene = codes.setdefault(str(self.scene_tokens[i]), {})
            for k in np.flatnonzero(b.score >= self.score_threshold):
                if b.track is not None:
                    scene.setdefault(b.track[k], len(scene))
        return codes

    def __len__(self) -> int:
        return len(self.store)

    def index_of(self, tokens) -> np.ndarray:
        return self.store.index_of(tokens)

    def _perceive(self, i: int, rec: dict) -> dict:
        b = self.results.boxes[str(self.tokens[i])]
        keep = np.flatnonzero(b.score >= self.score_threshold)
        scene = self._codes[str(self.scene_tokens[i])]
        track = np.asarray([-1 if b.track is None else scene[b.track[k]] for k in keep], np.int32)
        x, y, yaw = (float(v) for v in rec["ego_pose"])
        rec.update(
            agent_fields(
                b.xy[keep],
                b.size[keep],
                b.yaw[keep],
                b.velocity[keep],
                b.category[keep],
                track,
                ((x, y), yaw),
                self.shapes,
            )
        )
        return rec

    def record(self, i: int) -> dict[str, np.ndarray]:
        return self._perceive(int(i), self.store.record(i))

    def records(self, indices) -> list[dict[str, np.ndarray]]:
        return [self._perceive(int(i), r) for i, r in zip(indices, self.store.records(indices))]

    def __repr__(self) -> str:
        return f"PerceivedStore({self.store!r}, {self.results.path}, score >= {self.score_threshold:g})"


def perceived(store, perception, score_threshold: float = 0.0):
    """`store` (a SampleStore) as seen through the results file at `perception`; the store itself when None."""
    if perception is None:
        return store
    return PerceivedStore(store, load_results(perception), check_score_threshold(score_threshold))


def unmatched_tokens(results: Results, store_tokens) -> list[str]:
    """Results sample tokens that no sample of the store has (e.g. samples of other splits)."""
    have = set(str(t) for t in store_tokens)
    return [t for t in results.boxes if t not in have]
