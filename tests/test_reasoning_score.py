"""The decision-quality score: driver labels and the decision mapping on hand-derived trajectories."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from nsjax import cli, vocab
from nsjax.data.convert import convert_source
from nsjax.reasoning import config as rconfig
from nsjax.reasoning import score as S
from nsjax.reasoning.precompute import precompute

CFG = rconfig.get_section()
T = 6  # 3 s at 0.5 s
TIMES = 0.5 * np.arange(1, T + 1)


def straight(speeds_at_poses):
    """Future poses driving straight ahead: positions are the cumulative sums of v_k * 0.5 s."""
    x = np.cumsum(np.asarray(speeds_at_poses, float) * 0.5)
    return np.stack([x, np.zeros(T)], axis=1), np.zeros(T)


def label(xy, yaw, v0, valid=None):
    valid = np.ones(T, bool) if valid is None else valid
    lon, lat, ok = S.label_driver(xy[None], yaw[None], valid[None], np.array([v0]), np.array([True]), TIMES[None])
    return S.LON_LABELS[lon[0]], S.LAT_LABELS[lat[0]], bool(ok[0])


def test_longitudinal_labels_hand_derived():
    # constant 8 m/s: slowest 8, acceleration 0 -> keep
    assert label(*straight([8] * 6), 8.0) == ("keep", "straight", True)
    # 8 m/s braking 1.5 m/s^2: segment speeds 7.6, 6.9, ...; v(2 s) = mean of the segments around 2 s
    # (5.6 + 4.9) / 2 = 5.25 -> (5.25 - 8) / 2 = -1.375 m/s^2 < -1 -> decelerate
    segs = [8 - 1.5 * (k - 0.5) * 0.5 for k in range(1, 7)]
    assert label(*straight(segs), 8.0)[0] == "decelerate"
    # the same braking at 0.8 m/s^2: -0.8 > -1: keep
    segs = [8 - 0.8 * (k - 0.5) * 0.5 for k in range(1, 7)]
    assert label(*straight(segs), 8.0)[0] == "keep"
    # moving off from 2 m/s at 1 m/s^2: +1 > 0.7 -> accelerate
    segs = [2 + 1.0 * (k - 0.5) * 0.5 for k in range(1, 7)]
    assert label(*straight(segs), 2.0)[0] == "accelerate"
    # standing now (0.2 m/s): the slowest speed over 2 s is below 0.5 -> stop, whatever follows
    segs = [0.3, 1.0, 2.0, 3.0, 4.0, 5.0]
    assert label(*straight(segs), 0.2)[0] == "stop"
    # rolling to a stop: a 0.4 m/s segment within the first 2 s -> stop
    assert label(*straight([4, 2, 0.4, 0.0, 0.0, 0.0]), 5.0)[0] == "stop"
    # the slow segment only after 2 s (from 2.0 to 2.5 s) does not make a stop
    assert label(*straight([6, 6, 6, 6, 0.4, 0.4]), 6.0)[0] != "stop"


def test_lateral_labels_and_unlabelled_frames():
    xy, yaw = straight([8] * 6)
    # heading +20 deg at 3 s -> left, even with no offset; -16 deg -> right
    yaw20 = yaw.copy()
    yaw20[-1] = math.radians(20)
    assert label(xy, yaw20, 8.0)[1] == "left"
    yaw20[-1] = math.radians(-16)
    assert label(xy, yaw20, 8.0)[1] == "right"
    # lateral offset 1.6 m at 3 s with 10 deg heading -> left (offset); 1.4 m -> straight
    off = xy.copy()
    off[-1, 1] = 1.6
    yaw10 = yaw.copy()
    yaw10[-1] = math.radians(10)
    assert label(off, yaw10, 8.0)[1] == "left"
    off[-1, 1] = -1.4
    assert label(off, yaw10, 8.0)[1] == "straight"
    # a future cut short before 3 s is not labelled
    valid = np.ones(T, bool)
    valid[-1] = False
    assert label(xy, yaw, 8.0, valid)[2] is False


def test_labelled_frames_need_a_measured_speed_and_a_future_near_3_s():
    xy, yaw = straight([8] * 6)
    ones = np.ones((1, T), bool)
    # nuScenes keyframes 0.45 s apart: the 6th lies 2.7 s ahead (more than dt / 2 = 0.25 s short of 3 s) ...
    short = 0.45 * np.arange(1, T + 1)[None]
    assert not S.label_driver(xy[None], yaw[None], ones, np.array([8.0]), np.array([True]), short)[2][0]
    # ... at 0.46 s the 6th lies 2.76 s ahead: it is the pose at 3 s
    near = 0.46 * np.arange(1, T + 1)[None]
    assert S.label_driver(xy[None], yaw[None], ones, np.array([8.0]), np.array([True]), near)[2][0]
    # without a measured current speed (a scene's first frame without ego status) the frame is not labelled:
    # the future's first step is no measurement of the present
    assert not S.label_driver(xy[None], yaw[None], ones, np.array([0.0]), np.array([False]), TIMES[None])[2][0]


def test_decision_mapping_hand_derived():
    a = lambda n: vocab.ACTIONS.index(n)
    s = lambda n: vocab.SPEEDS.index(n)
    cases = [  # (action, speed, ego speed) -> (lon, lat)
        (("emergency_stop", "zero", 10.0), ("stop", "straight")),
        (("yield", "zero", 3.0), ("stop", "straight")),
        (("keep_lane", "current", 0.3), ("stop", "straight")),  # standing and keeping it: stop
        (("keep_lane", "current", 6.0), ("keep", "straight")),
        (("turn_left", "slow", 7.0), ("decelerate", "left")),  # 4.0 - 7.0 = -3 m/s
        (("turn_right", "slow", 5.0), ("keep", "right")),  # 4.0 - 5.0 = -1 m/s: within 2 m/s
        (("keep_lane", "normal", 4.0), ("accelerate", "straight")),  # 8.3 - 4.0 = 4.3 m/s
        (("change_lane_left", "normal", 8.0), ("keep", "left")),
        (("nudge_right", "slow", 4.0), ("keep", "straight")),
        (("yield", "creep", 0.0), ("keep", "straight")),  # creep 1.5 m/s from standing: within the band
    ]
    codes = np.array([(a(x), s(y), v) for (x, y, v), _ in cases])
    lon, lat = S.map_decision(codes[:, 0].astype(int), codes[:, 1].astype(int), codes[:, 2], CFG)
    got = [(S.LON_LABELS[i], S.LAT_LABELS[j]) for i, j in zip(lon, lat)]
    assert got == [e for _, e in cases]


def test_report_counts_and_references():
    # 4 frames: driver stop / keep / keep / accelerate; engine stop (emergency) / stop / keep / keep
    lon, lat = np.array([0, 2, 2, 3]), np.array([1, 1, 0, 1])
    action = np.array([vocab.ACTIONS.index(x) for x in ("emergency_stop", "yield", "turn_left", "keep_lane")])
    speed = np.array([vocab.SPEEDS.index(x) for x in ("zero", "zero", "current", "current")])
    ego = np.array([5.0, 5.0, 5.0, 0.2])
    command = np.array([vocab.COMMANDS.index(c) for c in ("straight", "straight", "left", "right")])
    r = S.score_frames(
        lon=lon,
        lat=lat,
        labelled=np.ones(4, bool),
        action=action,
        speed=speed,
        tier=np.zeros(4, int),
        ego_speed=ego,
        command=command,
        reasoning_config=CFG,
        winners=["a", "b", "a", "c"],
    )
    e = r["engine"]
    # engine lon: stop, stop, keep, stop (current at 0.2 m/s): right on frames 0 and 2
    assert e["lon"]["accuracy"] == 0.5
    assert e["lon"]["recall"] == {"stop": 1.0, "decelerate": None, "keep": 0.5, "accelerate": 0.0}
    assert e["lon"]["macro_recall"] == pytest.approx(0.5)
    assert e["false_stops"] == 2 and e["misses"] == 0  # frames 1 (keep) and 3 (accelerate) got stop
    assert e["emergency_stops"] == 1 and e["emergency_stops_driver_kept_or_accelerated"] == 0
    assert e["lon"]["confusion"]["rows_driver_cols_predicted"] == [
        [1, 0, 0, 0],
        [0, 0, 0, 0],
        [1, 0, 1, 0],
        [1, 0, 0, 0],
    ]
    assert e["lat"]["accuracy"] == 1.0
    keep = r["references"]["keep_speed"]["lon"]  # keep / keep / keep / stop (0.2 m/s): right on frames 1 and 2
    assert keep["accuracy"] == 0.5
    assert (
        r["references"]["follow_command"]["lat"]["accuracy"] == 0.75
    )  # straight, straight, left, right vs the driver's straight, straight, left, straight
    assert r["per_winner"]["a"] == {
        "frames": 2,
        "lon_accuracy": 1.0,
        "lat_accuracy": 1.0,
        "false_stops": 0,
        "misses": 0,
    }


def test_future_times_use_real_timestamps_within_a_scene():
    ts = np.array([0.0, 0.5, 1.05, 1.5, 10.0])
    scene = np.array(["a", "a", "a", "a", "b"])
    fi = np.array([0, 1, 2, 3, 0])
    t = S.future_times(ts, scene, fi, 3, 0.5)
    np.testing.assert_allclose(t[0], [0.5, 1.05, 1.5])  # the next keyframes' real stamps
    np.testing.assert_allclose(t[2], [0.45, 1.0, 1.5])  # past the scene end: k * dt
    np.testing.assert_allclose(t[4], [0.5, 1.0, 1.5])


def test_label_settings_are_checked():
    assert S.LabelConfig.from_overrides(["stop_speed=1.0"]).stop_speed == 1.0
    with pytest.raises(S.ScoreError, match="stop_sped"):
        S.LabelConfig.from_overrides(["stop_sped=1.0"])
    with pytest.raises(S.ScoreError, match="stop_speed"):
        S.LabelConfig.from_overrides(["stop_speed=fast"])


def test_cli_score_on_real_mini_scenes(tmp_path, capsys, shared_data):
    store = tmp_path / "store"
    convert_source("scenarionet", store, input_path=shared_data / "nuscenes-mini-scenarionet", progress=False)
    dec = tmp_path / "dec"
    precompute(store, dec, progress=False)
    assert cli.main(["reason", "score", "--store", str(store), "--decisions", str(dec)]) == 0
    out = capsys.readouterr().out
    report = json.loads((dec / "score.json").read_text())
    assert f"wrote {dec / 'score.json'}" in out and "keep the current speed" in out
    # 10 scenes of 20 s: every frame but the last 6 of each scene (no complete 3 s future) is labelled
    assert report["frames"] == 404 and report["labelled_frames"] == 404 - 10 * 6
    assert sum(report["driver"]["lon"].values()) == report["labelled_frames"]
    assert sum(g["frames"] for g in report["per_winner"].values()) == report["labelled_frames"]
    # the references on the real scenes (labels by hand would differ only by a threshold's rounding)
    assert report["references"]["follow_command"]["lat"]["accuracy"] > 0.9
    assert report["references"]["keep_speed"]["false_stops"] == 0  # standing egos are always labelled stop
    assert cli.main(["reason", "score", "--store", str(store), "--decisions", str(tmp_path / "none")]) == 2
    assert "decisions store not found" in capsys.readouterr().err
