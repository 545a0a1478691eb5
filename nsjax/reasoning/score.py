"""Decision quality: how often the engine's decisions agree with what the human driver did.

The driver's behaviour is labelled from each frame's ground-truth future
(`label_driver`, thresholds in `LabelConfig`, defaults below):

  longitudinal  stop        slowest speed over the next `stop_horizon` (2 s) below `stop_speed` (0.5 m/s);
                decelerate  else mean acceleration over `accel_horizon` (2 s) below `decel_threshold` (-1.0 m/s^2);
                accelerate  else above `accel_threshold` (+0.7 m/s^2);
                keep        otherwise.
  lateral       left/right  heading change at `lateral_horizon` (3 s) of at least `turn_heading_deg` (15 deg)
                            or lateral offset there of at least `turn_offset` (1.5 m) (the heading decides the
                            side when it passes its threshold, else the offset);
                straight    otherwise.

Speeds: v(0) is the ego's measured current speed, the one the engine and
"keep the current speed" take (`scene.ego_speed`: the ego status, else the
last past pose over its real time; never the future), the speed between
consecutive future poses is |p_k - p_{k-1}| / (t_k - t_{k-1}), and v(2 s) is
the central difference around the 2 s pose. Pose times are the real
keyframe timestamps where the store has the following keyframes of the
scene, else k * `dt`. "At h s" is the future pose nearest to h s. A frame is
labelled only when its current speed is measured (a scene's first frame
without ego status has none) and its future is valid up to a pose within
half a nominal step (`dt` / 2) of `lateral_horizon`: nuScenes keyframes
come every 0.4-0.6 s, so the 6th one can be 2.7 s ahead and still be
"3 s".

Engine decisions map onto the same labels (`map_decision`), at the ego speed
the engine itself takes (`scene.ego_speed`): `emergency_stop`
or speed `zero` -> stop; `current` -> stop below `stop_speed`, else keep;
another speed class compares its nominal speed (the reasoning config's
`speed_<class>`) with the current speed: more than `speed_band` (2 m/s)
faster -> accelerate, slower -> decelerate, else keep. `turn_*` /
`change_lane_*` -> left / right; every other action -> straight.

Two trivial references are scored beside the engine: "keep the current
speed" (longitudinal: the mapping of speed `current`) and "follow the
navigation command" (lateral: the command). The report (`score`) gives
accuracy, macro recall (mean recall over the labels the driver shows),
confusion matrices (rows: driver, columns: predictor), false stops (stop
decisions where the driver kept speed or accelerated), misses (the driver
stopped or braked, the engine kept going or accelerated) and the same per
winning rule and per tier.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from nsjax import vocab
from nsjax.errors import UserError
from nsjax.reasoning.scene import ego_speed, ego_speed_known

LON_LABELS = ("stop", "decelerate", "keep", "accelerate")
LAT_LABELS = ("left", "straight", "right")
SPEED_NOMINAL_KEYS = {"creep": "speed_creep", "slow": "speed_slow", "normal": "speed_normal", "fast": "speed_fast"}


class ScoreError(UserError, ValueError):
    """Inputs of the decision score disagree; the message names the field or token."""


@dataclasses.dataclass(frozen=True)
class LabelConfig:
    """Thresholds of the driver labels and the decision mapping (the defaults of the decisions study, RESULTS.md)."""

    stop_speed: float = 0.5  # m/s
    stop_horizon: float = 2.0  # s
    accel_horizon: float = 2.0  # s
    decel_threshold: float = -1.0  # m/s^2
    accel_threshold: float = 0.7  # m/s^2
    lateral_horizon: float = 3.0  # s
    turn_heading_deg: float = 15.0  # deg
    turn_offset: float = 1.5  # m
    speed_band: float = 2.0  # m/s: a target speed this far from the current one is a change
    dt: float = 0.5  # s between future poses where the store has no timestamps

    @classmethod
    def from_overrides(cls, pairs) -> LabelConfig:
        """`KEY=VALUE` strings -> a LabelConfig; ScoreError naming an unknown key or a bad value."""
        known = {f.name for f in dataclasses.fields(cls)}
        values = {}
        for p in pairs or ():
            key, sep, val = str(p).partition("=")
            if not sep or key not in known:
                raise ScoreError(f"label setting {p!r}: expected KEY=VALUE with KEY one of {sorted(known)}")
            try:
                values[key] = float(val)
            except ValueError:
                raise ScoreError(f"label setting {key}: {val!r} is not a number") from None
            if not math.isfinite(values[key]):
                raise ScoreError(f"label setting {key}: {val!r} is not a finite number")
        return cls(**values)


# --- driver labels -------------------------------------------------------------------------------


def future_times(timestamps, scene_tokens, frame_index, steps: int, dt: float) -> np.ndarray:
    """(N, T) s: time of each future pose after its frame (real keyframe timestamps where the scene has them)."""
    ts = np.asarray(timestamps, np.float64)
    n = len(ts)
    scene = np.asarray(scene_tokens)
    fi = np.asarray(frame_index, np.int64)
    out = np.tile(dt * np.arange(1, steps + 1, dtype=np.float64), (n, 1))
    for k in range(1, steps + 1):
        j = np.arange(n) + k
        ok = j < n
        jj = np.minimum(j, n - 1)
        ok &= (scene[jj] == scene) & (fi[jj] == fi + k)
        dtk = ts[jj] - ts
        ok &= np.isfinite(dtk) & (dtk > 0.5 * k * dt) & (dtk < 2.0 * k * dt)  # implausible stamps: fall back
        out[:, k - 1] = np.where(ok, dtk, out[:, k - 1])
    return out


def _index_at(times: np.ndarray, horizon: float) -> np.ndarray:
    """(N,) index of the future pose nearest to `horizon` s."""
    return np.argmin(np.abs(times - horizon), axis=1)


def label_driver(future_xy, future_yaw, future_valid, speed, speed_valid, times, cfg: LabelConfig = LabelConfig()):
    """(lon (N,), lat (N,), labelled (N,)): label indices of LON_LABELS / LAT_LABELS and the mask of labelled frames.

    future_xy (N, T, 2) m, future_yaw (N, T) rad and future_valid (N, T) in
    the current ego frame; speed (N,) m/s, the measured current speed, with
    speed_valid (N,) (frames without one are not labelled); times (N, T) s.
    """
    xy = np.asarray(future_xy, np.float64)
    yaw = np.asarray(future_yaw, np.float64)
    valid = np.asarray(future_valid, bool)
    t = np.asarray(times, np.float64)
    n, steps = valid.shape
    i_lat = _index_at(t, cfg.lateral_horizon)
    rows = np.arange(n)
    covered = t[rows, i_lat] >= cfg.lateral_horizon - 0.5 * cfg.dt - 1e-6
    known = np.asarray(speed_valid, bool) & np.isfinite(np.asarray(speed, np.float64))
    labelled = covered & known & np.array([valid[r, : i_lat[r] + 1].all() for r in range(n)], bool)
    pts = np.concatenate([np.zeros((n, 1, 2)), xy], axis=1)  # pose 0 is the current origin
    tt = np.concatenate([np.zeros((n, 1)), t], axis=1)
    seg = np.linalg.norm(np.diff(pts, axis=1), axis=-1) / np.maximum(np.diff(tt, axis=1), 1e-3)  # (N, T) m/s
    v0 = np.where(known, np.maximum(np.asarray(speed, np.float64), 0.0), 0.0)
    # slowest speed over the stop horizon: the measured speed and every segment that starts before it
    in_stop = tt[:, :-1] < cfg.stop_horizon - 1e-6
    vmin = np.minimum(v0, np.where(in_stop, seg, np.inf).min(axis=1))
    # v at the accel horizon: central difference around the pose nearest to it (backward at the end)
    k = _index_at(t, cfg.accel_horizon) + 1  # index into pts
    k_next = np.minimum(k + 1, steps)
    has_next = (k_next > k) & valid[rows, k_next - 1]
    v_h = np.where(
        has_next,
        (seg[rows, k - 1] * (tt[rows, k] - tt[rows, k - 1]) + seg[rows, k_next - 1] * (tt[rows, k_next] - tt[rows, k]))
        / np.maximum(tt[rows, k_next] - tt[rows, k - 1], 1e-3),
        seg[rows, k - 1],
    )
    accel = (v_h - v0) / np.maximum(tt[rows, k], 1e-3)
    lon = np.where(
        vmin < cfg.stop_speed, 0, np.where(accel < cfg.decel_threshold, 1, np.where(accel > cfg.accel_threshold, 3, 2))
    )
    dyaw = np.degrees(np.arctan2(np.sin(yaw[rows, i_lat]), np.cos(yaw[rows, i_lat])))
    dy = xy[rows, i_lat, 1]
    by_heading = np.abs(dyaw) >= cfg.turn_heading_deg
    by_offset = np.abs(dy) >= cfg.turn_offset
    side = np.where(by_heading, np.sign(dyaw), np.where(by_offset, np.sign(dy), 0.0))
    lat = np.where(side > 0, 0, np.where(side < 0, 2, 1))
    return lon.astype(np.int64), lat.astype(np.int64), labelled


# --- decisions -> labels -------------------------------------------------------------------------


def _nominal(reasoning_config) -> dict[str, float]:
    out = {"zero": 0.0}
    for name, key in SPEED_NOMINAL_KEYS.items():
        out[name] = float(reasoning_config[key])
    return out


def map_decision(action, speed, ego_speed, reasoning_config, cfg: LabelConfig = LabelConfig()):
    """(lon (N,), lat (N,)) label indices of engine decisions given as `vocab` codes (N,) and ego speed (N,) m/s."""
    action = np.asarray(action, np.int64)
    speed = np.asarray(speed, np.int64)
    v = np.asarray(ego_speed, np.float64)
    nominal = _nominal(reasoning_config)
    target = np.array([nominal.get(s, np.nan) for s in vocab.SPEEDS])[speed]
    diff = target - v
    change = np.where(diff > cfg.speed_band, 3, np.where(diff < -cfg.speed_band, 1, 2))
    is_current = speed == vocab.SPEEDS.index("current")
    current = np.where(v < cfg.stop_speed, 0, 2)
    stop = (action == vocab.ACTIONS.index("emergency_stop")) | (speed == vocab.SPEEDS.index("zero"))
    lon = np.where(stop, 0, np.where(is_current, current, change))
    names = np.array(vocab.ACTIONS)[action]
    lat = np.array(
        [
            0 if a in ("turn_left", "change_lane_left") else 2 if a in ("turn_right", "change_lane_right") else 1
            for a in names
        ],
        np.int64,
    ).reshape(action.shape)
    return lon.astype(np.int64), lat


def keep_speed_reference(ego_speed, cfg: LabelConfig = LabelConfig()) -> np.ndarray:
    """Longitudinal labels of "keep the current speed": stop when standing, else keep."""
    return np.where(np.asarray(ego_speed, np.float64) < cfg.stop_speed, 0, 2).astype(np.int64)


def follow_command_reference(command) -> np.ndarray:
    """Lateral labels of "follow the navigation command" (left / right / straight)."""
    names = np.array(vocab.COMMANDS)[np.asarray(command, np.int64)]
    return np.array([LAT_LABELS.index(c) for c in names], np.int64).reshape(names.shape)


# --- metrics -------------------------------------------------------------------------------------


def confusion(truth, pred, n: int) -> np.ndarray:
    """(n, n) counts, rows truth, columns prediction."""
    m = np.zeros((n, n), np.int64)
    np.add.at(m, (np.asarray(truth, np.int64), np.asarray(pred, np.int64)), 1)
    return m


def summary(truth, pred, labels) -> dict:
    """Accuracy, macro recall (over the labels present in `truth`), per-label recall and the confusion matrix."""
    truth, pred = np.asarray(truth, np.int64), np.asarray(pred, np.int64)
    m = confusion(truth, pred, len(labels))
    support = m.sum(axis=1)
    recall = {lab: (float(m[i, i] / support[i]) if support[i] else None) for i, lab in enumerate(labels)}
    present = [r for r in recall.values() if r is not None]
    return {
        "frames": int(len(truth)),
        "accuracy": float((truth == pred).mean()) if len(truth) else float("nan"),
        "macro_recall": float(np.mean(present)) if present else float("nan"),
        "recall": recall,
        "support": {lab: int(s) for lab, s in zip(labels, support)},
        "confusion": {"labels": list(labels), "rows_driver_cols_predicted": m.tolist()},
    }


def _false_stops(truth, pred) -> int:
    return int(((pred == 0) & (truth >= 2)).sum())


def _misses(truth, pred) -> int:
    return int(((truth <= 1) & (pred >= 2)).sum())


def _groups(names, truth_lon, pred_lon, truth_lat, pred_lat) -> dict:
    out = {}
    for name in sorted(set(names)):
        sel = np.asarray([x == name for x in names], bool)
        out[name] = {
            "frames": int(sel.sum()),
            "lon_accuracy": float((truth_lon[sel] == pred_lon[sel]).mean()),
            "lat_accuracy": float((truth_lat[sel] == pred_lat[sel]).mean()),
            "false_stops": _false_stops(truth_lon[sel], pred_lon[sel]),
            "misses": _misses(truth_lon[sel], pred_lon[sel]),
        }
    return out


def score_frames(
    *,
    lon,
    lat,
    labelled,
    action,
    speed,
    tier,
    ego_speed,
    command,
    reasoning_config,
    winners=None,
    cfg: LabelConfig = LabelConfig(),
) -> dict:
    """The decision-quality report of N frames (arrays (N,); `winners` the winning rule name per frame, or None)."""
    sel = np.asarray(labelled, bool)
    e_lon, e_lat = map_decision(action, speed, ego_speed, reasoning_config, cfg)
    k_lon = keep_speed_reference(ego_speed, cfg)
    c_lat = follow_command_reference(command)
    tl, ta = np.asarray(lon)[sel], np.asarray(lat)[sel]
    el, ea = e_lon[sel], e_lat[sel]
    act = np.asarray(action, np.int64)[sel]
    estop = act == vocab.ACTIONS.index("emergency_stop")
    engine = {
        "lon": summary(tl, el, LON_LABELS),
        "lat": summary(ta, ea, LAT_LABELS),
        "false_stops": _false_stops(tl, el),
        "misses": _misses(tl, el),
        "emergency_stops": int(estop.sum()),
        "emergency_stops_driver_kept_or_accelerated": int((estop & (tl >= 2)).sum()),
    }
    tiers = [vocab.RULE_TYPES[int(t)] for t in np.asarray(tier, np.int64)[sel]]
    report = {
        "frames": int(len(sel)),
        "labelled_frames": int(sel.sum()),
        "labels": dataclasses.asdict(cfg),
        "driver": {
            "lon": {lab: int((tl == i).sum()) for i, lab in enumerate(LON_LABELS)},
            "lat": {lab: int((ta == i).sum()) for i, lab in enumerate(LAT_LABELS)},
        },
        "engine": engine,
        "references": {
            "keep_speed": {
                "lon": summary(tl, k_lon[sel], LON_LABELS),
                "false_stops": _false_stops(tl, k_lon[sel]),
                "misses": _misses(tl, k_lon[sel]),
            },
            "follow_command": {"lat": summary(ta, c_lat[sel], LAT_LABELS)},
        },
        "per_tier": _groups(tiers, tl, el, ta, ea),
    }
    if winners is not None:
        report["per_winner"] = _groups([str(w) for w in np.asarray(winners, object)[sel]], tl, el, ta, ea)
    return report


def winner_names(tokens, traces: dict | None):
    """The winning rule per token ("axiom:cruise", "rule:r2" ...) from traces, or None without traces."""
    if traces is None:
        return None
    out = []
    for t in tokens:
        tr = traces.get(str(t))
        out.append(tr["winner"]["source"] if tr and "winner" in tr else "unknown")
    return out


FIELDS = (
    "future.xy",
    "future.yaw",
    "future.valid",
    "ego_state.speed",
    "ego_state.valid",
    "ego_history.xy",
    "ego_history.valid",
    "ego_history.time",
    "command",
    "timestamp",
    "frame_index",
)


def store_arrays(store, indices=None) -> dict:
    """The fields the labels need, stacked over store records (an open `nsjax.data.store.SampleStore`)."""
    idx = np.arange(len(store)) if indices is None else np.asarray(indices, np.int64)
    recs = store.records(idx) if len(idx) else []
    out = {}
    for key in FIELDS:
        try:
            out[key] = np.stack([np.asarray(r[key]) for r in recs]) if recs else np.zeros((0,))
        except KeyError:
            raise ScoreError(f"{store.path}: store record lacks field {key!r}") from None
    out["token"] = np.asarray(store.tokens, str)[idx]
    out["scene_token"] = np.asarray(store.scene_tokens, str)[idx]
    return out


def sample_arrays(samples, tokens, scene_tokens) -> dict:
    """The fields of `store_arrays` from stacked samples (`nsjax.types.Sample` (N,), numpy leaves)."""
    return {
        "future.xy": np.asarray(samples.future.xy),
        "future.yaw": np.asarray(samples.future.yaw),
        "future.valid": np.asarray(samples.future.valid),
        "ego_state.speed": np.asarray(samples.ego_state.speed),
        "ego_state.valid": np.asarray(samples.ego_state.valid),
        "ego_history.xy": np.asarray(samples.ego_history.xy),
        "ego_history.valid": np.asarray(samples.ego_history.valid),
        "ego_history.time": np.asarray(samples.ego_history.time),
        "command": np.asarray(samples.command),
        "timestamp": np.asarray(samples.timestamp),
        "frame_index": np.asarray(samples.frame_index),
        "token": np.asarray(tokens, str),
        "scene_token": np.asarray(scene_tokens, str),
    }


def lookup_codes(decisions, tokens) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(action, speed, tier) codes of each token from a `store.DecisionTable`; ScoreError naming a missing token."""
    action, speed, tier, found = decisions.lookup(np.asarray(tokens, str))
    if not found.all():
        missing = np.asarray(tokens, str)[~found]
        raise ScoreError(
            f"no decision for sample token {str(missing[0])!r} ({len(missing)} of {len(found)}); "
            "run nsjax reason precompute for this store"
        )
    return action, speed, tier


def score_arrays(
    arr: dict, codes, reasoning_config, *, traces=None, cfg: LabelConfig = LabelConfig(), select=None
) -> dict:
    """Report for the frames of `arr` (`store_arrays` / `sample_arrays`) decided as `codes` = (action, speed, tier) (N,).

    `select` (N,) bool restricts the scored frames (the labels still use the whole scene's timestamps).
    """
    action, speed, tier = (np.asarray(c, np.int64) for c in codes)
    steps = arr["future.valid"].shape[1]
    times = future_times(arr["timestamp"], arr["scene_token"], arr["frame_index"], steps, cfg.dt)
    # the engine's own view of the ego speed (scene_from_sample), for the mapping and the keep-speed reference
    speed_now = ego_speed(
        arr["ego_state.speed"],
        arr["ego_state.valid"],
        arr["ego_history.xy"],
        arr["ego_history.valid"],
        arr.get("ego_history.time"),
    )
    known = ego_speed_known(arr["ego_state.valid"], arr["ego_history.valid"])
    lon, lat, labelled = label_driver(
        arr["future.xy"], arr["future.yaw"], arr["future.valid"], speed_now, known, times, cfg
    )
    sel = labelled if select is None else labelled & np.asarray(select, bool)
    return score_frames(
        lon=lon,
        lat=lat,
        labelled=sel,
        action=action,
        speed=speed,
        tier=tier,
        ego_speed=speed_now,
        command=arr["command"],
        reasoning_config=reasoning_config,
        winners=winner_names(arr["token"], traces),
        cfg=cfg,
    )


def table(report: dict, title: str = "") -> str:
    """Plain-text table: engine and references, accuracy / macro recall, false stops and misses."""
    e, r = report["engine"], report["references"]
    lines = [
        f"{title}{report['labelled_frames']} labelled of {report['frames']} frames",
        f"{'predictor':32}{'lon acc':>9}{'lon mR':>8}{'lat acc':>9}{'lat mR':>8}{'false stops':>13}{'misses':>8}",
        f"{'engine':32}{e['lon']['accuracy']:9.3f}{e['lon']['macro_recall']:8.3f}{e['lat']['accuracy']:9.3f}"
        f"{e['lat']['macro_recall']:8.3f}{e['false_stops']:13d}{e['misses']:8d}",
        f"{'keep the current speed':32}{r['keep_speed']['lon']['accuracy']:9.3f}{r['keep_speed']['lon']['macro_recall']:8.3f}"
        f"{'-':>9}{'-':>8}{r['keep_speed']['false_stops']:13d}{r['keep_speed']['misses']:8d}",
        f"{'follow the navigation command':32}{'-':>9}{'-':>8}{r['follow_command']['lat']['accuracy']:9.3f}"
        f"{r['follow_command']['lat']['macro_recall']:8.3f}{'-':>13}{'-':>8}",
        f"emergency stops: {e['emergency_stops']} ({e['emergency_stops_driver_kept_or_accelerated']} where the driver "
        "kept speed or accelerated)",
    ]
    for dim, labels in (("lon", LON_LABELS), ("lat", LAT_LABELS)):
        m = e[dim]["confusion"]["rows_driver_cols_predicted"]
        lines.append(
            f"{dim} confusion (rows driver, columns engine): "
            + "  ".join(f"{lab}: {row}" for lab, row in zip(labels, m))
        )
    if "per_winner" in report:
        lines.append(f"{'winning rule':40}{'frames':>7}{'lon acc':>9}{'lat acc':>9}{'false stops':>13}{'misses':>8}")
        for name, g in sorted(report["per_winner"].items(), key=lambda kv: -kv[1]["frames"]):
            lines.append(
                f"{name[:40]:40}{g['frames']:7d}{g['lon_accuracy']:9.3f}{g['lat_accuracy']:9.3f}"
                f"{g['false_stops']:13d}{g['misses']:8d}"
            )
    return "\n".join(lines)
