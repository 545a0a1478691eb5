"""Perception results as agents (nsjax.data.perception) and the noise generator (nsjax.data.perturb)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nsjax import cli, vocab
from nsjax.data import config as data_config
from nsjax.data import convert, geometry, perception, perturb, scenarionet, store, synthetic
from nsjax.data.perception import PerceptionError
from nsjax.data.schema import DataError
from nsjax.reasoning import precompute
from nsjax.data.decisions import load_decisions

VEHICLE, PEDESTRIAN, CYCLIST = (vocab.code("category", c) for c in ("vehicle", "pedestrian", "cyclist"))


@pytest.fixture(scope="module")
def sn_input(shared_data):
    return shared_data / "nuscenes-mini-scenarionet"


@pytest.fixture(scope="module")
def gt(sn_input, tmp_path_factory):
    out = tmp_path_factory.mktemp("gt") / "store"
    convert.convert_source("scenarionet", out, input_path=sn_input, progress=False)
    return store.open_store(out)


@pytest.fixture(scope="module")
def gt_results(gt, tmp_path_factory):
    path = tmp_path_factory.mktemp("res") / "gt.json"
    perturb.perturb_store(gt.path, path, preset="none", kind="tracking")
    return path


def _agent_keys(rec):
    return [k for k in rec if k.startswith("agents.") and k != perception.TRACK_ID_KEY]


def test_gt_results_reproduce_store_and_decisions(gt, gt_results, sn_input, tmp_path):
    out = tmp_path / "p0"
    m = convert.convert_source("scenarionet", out, input_path=sn_input, progress=False, perception=gt_results)
    assert m["source"]["perception"]["kind"] == "tracking" and m["source"]["perception"]["file"] == "gt.json"
    p0 = store.open_store(out)
    assert list(p0.tokens) == list(gt.tokens)
    n_agents = 0
    for i in range(len(gt)):
        a, b = gt.record(i), p0.record(i)
        assert set(b) == set(a) | {perception.TRACK_ID_KEY}
        for k in a:  # every field identical: agents to the bit, future GT boxes untouched
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"sample {i} field {k}")
        tid = b[perception.TRACK_ID_KEY]
        n_agents += int(a["agents.valid"].sum())
        assert ((tid >= 0) == a["agents.valid"]).all()
    assert n_agents > 10000
    d_gt, d_p0 = tmp_path / "d-gt", tmp_path / "d-p0"
    precompute.precompute(gt, d_gt, traces=False, progress=False)
    precompute.precompute(p0, d_p0, traces=False, progress=False)
    x, y = load_decisions(d_gt), load_decisions(d_p0)
    np.testing.assert_array_equal(x.tokens, y.tokens)
    for field in ("action", "speed", "tier"):
        np.testing.assert_array_equal(getattr(x, field), getattr(y, field))


def test_track_ids_follow_the_agents(gt, sn_input, gt_results, tmp_path):
    """Consecutive samples: an agent keeps its id and its global position moves by about velocity * dt."""
    convert.convert_source("scenarionet", tmp_path / "p", input_path=sn_input, progress=False, perception=gt_results)
    p = store.open_store(tmp_path / "p")
    a, b = p.record(10), p.record(11)
    assert str(b["prev_token"]) == str(a["token"])
    dt = float(b["timestamp"] - a["timestamp"])
    ga = perturb._to_global(a["ego_pose"], a["agents.boxes.center"].astype(float))
    gb = perturb._to_global(b["ego_pose"], b["agents.boxes.center"].astype(float))
    va = perturb._rotate_global(a["ego_pose"], a["agents.velocity"].astype(float))
    common = set(a[perception.TRACK_ID_KEY][a["agents.valid"]]) & set(b[perception.TRACK_ID_KEY][b["agents.valid"]])
    assert len(common) > 20
    err = []
    for t in common:
        i, j = int(np.argmax(a[perception.TRACK_ID_KEY] == t)), int(np.argmax(b[perception.TRACK_ID_KEY] == t))
        err.append(np.linalg.norm(ga[i] + va[i] * dt - gb[j]))
    assert np.median(err) < 0.3


def _results_for(st, boxes_by_index: dict) -> dict:
    """A detection results object with [] for every sample but those given."""
    res = {str(t): [] for t in st.tokens}
    for i, boxes in boxes_by_index.items():
        res[str(st.tokens[i])] = boxes
    return {"meta": {"use_lidar": True}, "results": res}


def _box(xy, yaw, vel, name="car", score=0.9, size=(2.0, 4.5, 1.6)):
    return {"translation": [float(xy[0]), float(xy[1]), 1.0], "size": list(size), "rotation": geometry.quaternion_from_yaw(yaw),
            "velocity": [float(vel[0]), float(vel[1])], "detection_name": name, "detection_score": score, "attribute_name": ""}  # fmt: skip


def test_box_into_the_ego_frame_by_hand(gt, sn_input, tmp_path):
    i = 7
    x, y, h = gt.record(i)["ego_pose"]
    fwd, left = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
    boxes = [
        _box(
            np.array([x, y]) + 10 * fwd + 2 * left, h + 0.3, 3 * fwd, "truck", 0.8, (2.5, 8.0, 3.0)
        ),  # local (10, 2), yaw 0.3
        _box(np.array([x, y]) - 5 * fwd, h - 1.0, -1 * left, "bicycle", 0.6),  # local (-5, 0), nearer: slot 0
        _box(np.array([x, y]) + 30 * left, h, [np.nan, np.nan], "pedestrian", 0.2),  # below the threshold
        _box(np.array([x, y]) + 70 * fwd, h, [0, 0], "barrier", 0.9),  # beyond agent_range (60 m)
    ]
    path = tmp_path / "det.json"
    path.write_text(json.dumps(_results_for(gt, {i: boxes})))
    out = tmp_path / "st"
    m = convert.convert_source(
        "scenarionet", out, input_path=sn_input, progress=False, perception=path, score_threshold=0.5
    )
    assert m["source"]["perception"] == {"file": "det.json", "sha256": m["source"]["perception"]["sha256"], "kind": "detection",
                                         "score_threshold": 0.5, "num_samples": len(gt)}  # fmt: skip
    r = store.open_store(out).record(i)
    assert r["agents.valid"].sum() == 2
    np.testing.assert_allclose(r["agents.boxes.center"][:2], [[-5, 0], [10, 2]], atol=1e-4)
    np.testing.assert_allclose(r["agents.boxes.yaw"][:2], [-1.0, 0.3], atol=1e-5)
    np.testing.assert_allclose(r["agents.boxes.size"][:2], [[4.5, 2.0], [8.0, 2.5]])  # (length, width) from wlh
    np.testing.assert_allclose(r["agents.velocity"][:2], [[0, -1], [3, 0]], atol=1e-5)
    assert list(r["agents.category"][:2]) == [CYCLIST, VEHICLE]
    assert list(r[perception.TRACK_ID_KEY][:3]) == [-1, -1, -1]  # a detection file: no ids, no history
    gt_rec = gt.record(i)
    np.testing.assert_array_equal(
        r["future_boxes.center"], gt_rec["future_boxes.center"]
    )  # collisions still against GT
    assert store.open_store(out).record(0)["agents.valid"].sum() == 0


def test_devkit_source_matches_sample_tokens(tmp_path):
    raw = synthetic.generate(tmp_path / "tiny", num_scenes=2, seed=1, seconds=3.0)
    cfg = data_config.get_section()
    cfg.version, cfg.scenes_per_shard = synthetic.VERSION, 1
    convert.convert_source("nuscenes", tmp_path / "gt", config=cfg, input_path=raw, progress=False)
    gt = store.open_store(tmp_path / "gt")
    tables = json.loads((raw / synthetic.VERSION / "sample.json").read_text())
    assert set(gt.tokens) == {s["token"] for s in tables}  # the devkit store's tokens are nuScenes sample tokens
    perturb.perturb_store(tmp_path / "gt", tmp_path / "det.json", preset="none", kind="detection")
    convert.convert_source(
        "nuscenes", tmp_path / "p", config=cfg, input_path=raw, progress=False, perception=tmp_path / "det.json"
    )
    p = store.open_store(tmp_path / "p")
    assert sum(int(gt.record(i)["agents.valid"].sum()) for i in range(len(gt))) > 0
    for i in range(len(gt)):
        a, b = gt.record(i), p.record(i)
        for k in _agent_keys(a):
            if k == "agents.boxes.yaw":  # a heading at +-pi may come back as -+pi: equal modulo 2 pi
                np.testing.assert_allclose(geometry.wrap_angle(a[k].astype(float) - b[k]), 0.0, atol=1e-6)
            else:
                np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        assert (b[perception.TRACK_ID_KEY] == -1).all()


# ----------------------------------------------------------------------------- malformed results files


def _bad(obj, tmp_path, name="bad.json"):
    path = tmp_path / name
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return path


@pytest.mark.parametrize(
    "edit, pattern",
    [
        (lambda b: b.pop("size"), r"bad\.json: sample TOKEN box 0: missing field 'size'"),
        (lambda b: b.update(size=[1, 2]), r"bad\.json: sample TOKEN box 0: field 'size' must be a list of 3 numbers"),
        (lambda b: b.update(translation=[1, "x", 0]), r"box 0: field 'translation' must be a list of 3 numbers"),
        (lambda b: b.update(rotation=[1, 1, 0, 0]), r"box 0: field 'rotation' is not a unit quaternion"),
        (lambda b: b.update(detection_name="spaceship"), r"box 0: field 'detection_name': unknown class 'spaceship'"),
        (lambda b: b.pop("detection_score"), r"box 0: missing field 'detection_score'"),
        (lambda b: b.update(translation=[1, float("inf"), 0]), r"field 'translation' has non-finite values"),
    ],
)
def test_malformed_box_one_line(edit, pattern, tmp_path):
    box = _box([0, 0], 0.0, [0, 0])
    edit(box)
    path = _bad({"meta": {}, "results": {"TOKEN": [box]}}, tmp_path)
    with pytest.raises(PerceptionError, match=pattern) as e:
        perception.load_results(path)
    assert "\n" not in str(e.value) and isinstance(e.value, DataError)


def test_malformed_files_one_line(tmp_path):
    for obj, pattern in [
        ("{not json", r"bad\.json: malformed JSON"),
        ({"meta": {}}, r"bad\.json: missing field 'results'"),
        ({"results": {"T": {"a": 1}}}, r"bad\.json: sample T: expected a list of boxes"),
        ({"results": {"T": [{"translation": [0, 0, 0], "tracking_name": "car", "tracking_score": 1.0, "size": [1, 1, 1],
                             "rotation": [1, 0, 0, 0], "velocity": [0, 0]}]}}, r"sample T box 0: missing field 'tracking_id'"),
    ]:  # fmt: skip
        with pytest.raises(PerceptionError, match=pattern) as e:
            perception.load_results(_bad(obj, tmp_path))
        assert "\n" not in str(e.value)
    with pytest.raises(PerceptionError, match="perception results file not found"):
        perception.load_results(tmp_path / "missing.json")
    # a typo in a dotted class name is no class (it became `other`), and a sample listed twice is refused
    box = {
        "translation": [0, 0, 0],
        "detection_name": "pedestrain.adult",
        "detection_score": 1.0,
        "size": [1, 1, 1],
        "rotation": [1, 0, 0, 0],
        "velocity": [0, 0],
    }
    with pytest.raises(
        PerceptionError, match=r"sample T box 0: field 'detection_name': unknown class 'pedestrain.adult'"
    ):
        perception.load_results(_bad({"results": {"T": [box]}}, tmp_path))
    assert perception.category_code("human.pedestrian.adult", "x") == perception.vocab.code("category", "pedestrian")
    for field, value, pattern in [
        ("size", [1e30, 1, 1], "field 'size' must be positive"),
        ("size", [1, 1, 0], "field 'size'"),
        ("size", [1, 1, -1], "field 'size'"),
        ("velocity", [1e308, 0], "field 'velocity' beyond"),
    ]:
        bad = dict(box, detection_name="pedestrian", **{field: value})
        with pytest.raises(PerceptionError, match=rf"bad\.json: sample T box 0: {pattern}"):
            perception.load_results(_bad({"results": {"T": [bad]}}, tmp_path))
    dup = tmp_path / "dup.json"
    dup.write_text('{"meta": {}, "results": {"T": [], "T": []}}')
    with pytest.raises(PerceptionError, match=r"dup\.json: duplicate key 'T'"):
        perception.load_results(dup)


def test_unknown_tokens_and_wrong_frame(gt, sn_input, tmp_path, capsys):
    other = {"meta": {}, "results": {"0123abcd": [_box([0, 0], 0, [0, 0])]}}
    with pytest.raises(PerceptionError, match=r"other\.json: no results for sample cc8c0bf57f984915a77078b10eb33198-000 "
                                              r"\(scene scene-0061, keyframe 0\).*tokens look like '0123abcd'"):  # fmt: skip
        convert.convert_source(
            "scenarionet",
            tmp_path / "a",
            input_path=sn_input,
            progress=False,
            perception=_bad(other, tmp_path, "other.json"),
        )
    # Boxes written in the ego frame (near the global origin) instead of the global frame.
    local = _results_for(gt, {0: [_box([10.0, 2.0], 0.0, [0, 0])]})
    with pytest.raises(PerceptionError, match=r"local\.json: sample cc8c0bf57f984915a77078b10eb33198-000: every box lies over "
                                              r"150 m from the ego .* must be in the global nuScenes frame"):  # fmt: skip
        convert.convert_source(
            "scenarionet",
            tmp_path / "b",
            input_path=sn_input,
            progress=False,
            perception=_bad(local, tmp_path, "local.json"),
        )
    # The command line: one line on stderr, status 1.
    rc = cli.main(["data", "convert", "--source", "scenarionet", "--input", str(sn_input), "--out", str(tmp_path / "c"),
                   "--no-progress", "--perception", str(tmp_path / "local.json")])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "local.json: sample" in err
    # Extra tokens (other splits) are reported, not an error.
    extra = _results_for(gt, {})
    extra["results"]["not-in-this-store"] = []
    convert.convert_source(
        "scenarionet",
        tmp_path / "d",
        input_path=sn_input,
        progress=False,
        perception=_bad(extra, tmp_path, "extra.json"),
    )
    assert "1 of 405 sample tokens" in capsys.readouterr().out


# ----------------------------------------------------------------------------- the error models, statistically


def _ring_frames(n_frames: int, ranges=(10.0, 40.0), per_ring: int = 12, category=VEHICLE) -> list[perturb.GTFrame]:
    """Frames with agents on rings around the ego, spread in bearing (no occlusion), tracks constant over frames."""
    ang = np.linspace(-np.pi, np.pi, per_ring, endpoint=False)
    xy = np.concatenate(
        [np.stack([r * np.cos(ang + 0.1 * k), r * np.sin(ang + 0.1 * k)], -1) for k, r in enumerate(ranges)]
    )
    n = len(xy)
    cat = np.full(n, category, np.int32) if np.isscalar(category) else np.resize(np.asarray(category, np.int32), n)
    return [perturb.GTFrame(token=f"t{i}", scene_token="s", ego_pose=np.array([100.0, 200.0, 0.4]), timestamp=0.5 * i, xy=xy,
                            size=np.tile([0.5, 0.5], (n, 1)), yaw=np.zeros(n), velocity=np.tile([2.0, 0.0], (n, 1)), category=cat,
                            track=np.arange(n)) for i in range(n_frames)]  # fmt: skip


def test_position_velocity_heading_noise_grow_with_range():
    model = perturb.NoiseModel(pos_std=0.2, pos_std_per_m=0.01, vel_std=0.3, vel_std_per_m=0.02, heading_std=0.1)
    frames = _ring_frames(400)
    out = perturb.perturb_frames(frames, model, seed=3)
    r = np.linalg.norm(frames[0].xy, axis=-1)
    dxy = np.stack([p.xy - p.frame.xy for p in out])  # (F, n, 2): nothing missed
    dv = np.stack([p.velocity - p.frame.velocity for p in out])
    dyaw = np.stack([geometry.wrap_angle(p.yaw - p.frame.yaw) for p in out])
    for ring in (10.0, 40.0):
        sel = np.isclose(r, ring)
        n = dxy[:, sel].size  # 400 frames * 12 agents * 2 axes = 9600 draws: std within ~1.5 % (1 sigma)
        assert n == 9600
        np.testing.assert_allclose(dxy[:, sel].std(), 0.2 + 0.01 * ring, rtol=0.05)
        np.testing.assert_allclose(dv[:, sel].std(), 0.3 + 0.02 * ring, rtol=0.05)
        assert abs(dxy[:, sel].mean()) < 0.05 * (0.2 + 0.01 * ring)  # unbiased
    np.testing.assert_allclose(dyaw.std(), 0.1, rtol=0.05)


def test_miss_rate_per_class_and_range():
    model = perturb.NoiseModel(miss_vehicle=0.05, miss_pedestrian=0.2, miss_cyclist=0.1, miss_per_m=0.005)
    cats = [VEHICLE, PEDESTRIAN, CYCLIST]
    frames = _ring_frames(600, category=cats)
    assert not perturb.occluded(frames[0].xy, frames[0].size).any()
    out = perturb.perturb_frames(frames, model, seed=5)
    missed = np.stack([p.missed for p in out])
    r = np.linalg.norm(frames[0].xy, axis=-1)
    for c, base in zip(cats, (0.05, 0.2, 0.1)):
        for ring in (10.0, 40.0):
            sel = (frames[0].category == c) & np.isclose(r, ring)
            p = base + 0.005 * ring
            n = missed[:, sel].size
            assert abs(missed[:, sel].mean() - p) < 4 * np.sqrt(p * (1 - p) / n), (c, ring)
    # The kept boxes are exactly the GT agents not missed.
    assert all(len(p.xy) == (~p.missed).sum() for p in out)


def test_occlusion_proxy_adds_misses():
    # An agent right behind a truck (same bearing, farther) is occluded; one beside it is not.
    xy = np.array([[10.0, 0.0], [25.0, 0.3], [10.0, 15.0]])
    size = np.array([[8.0, 2.5], [4.5, 1.9], [4.5, 1.9]])
    np.testing.assert_array_equal(perturb.occluded(xy, size), [False, True, False])
    f = [
        perturb.GTFrame(
            "t", "s", np.zeros(3), 0.0, xy, size, np.zeros(3), np.zeros((3, 2)), np.zeros(3, np.int32), np.arange(3)
        )
    ]
    out = perturb.perturb_frames(f * 4000, perturb.NoiseModel(miss_occluded=0.3), seed=1)
    rate = np.stack([p.missed for p in out]).mean(axis=0)
    assert rate[0] == 0 and rate[2] == 0 and abs(rate[1] - 0.3) < 4 * np.sqrt(0.21 / 4000)


def test_false_positives_count_placement_and_scores():
    model = perturb.NoiseModel(
        fp_rate=2.0, fp_range=50.0, fp_score_a=2.0, fp_score_b=5.0, tp_score_a=8.0, tp_score_b=2.0
    )
    out = perturb.perturb_frames(_ring_frames(2000, per_ring=2), model, seed=7)
    counts = np.array([(p.gt_index < 0).sum() for p in out])
    assert (
        abs(counts.mean() - 2.0) < 4 * np.sqrt(2.0 / 2000) and abs(counts.var() - 2.0) < 0.25
    )  # Poisson: mean = variance
    fp_xy = np.concatenate([p.xy[p.gt_index < 0] for p in out])
    r = np.linalg.norm(fp_xy, axis=-1)
    assert r.max() <= 50.0 and abs(r.mean() - 2 / 3 * 50.0) < 0.6  # uniform over the disc: E[r] = 2R/3
    fp_s = np.concatenate([p.score[p.gt_index < 0] for p in out])
    tp_s = np.concatenate([p.score[p.gt_index >= 0] for p in out])
    assert abs(fp_s.mean() - 2 / 7) < 0.01 and abs(tp_s.mean() - 0.8) < 0.005  # Beta means a / (a + b)
    cats = np.concatenate([p.category[p.gt_index < 0] for p in out])
    assert abs((cats == VEHICLE).mean() - 0.5) < 0.03 and abs((cats == PEDESTRIAN).mean() - 0.3) < 0.03


def test_track_switch_rate():
    out = perturb.perturb_frames(_ring_frames(500), perturb.NoiseModel(switch_rate=0.05), seed=2)
    ids = np.array([p.track for p in out])  # (F, n): nothing missed, so slots are GT agents
    changed = ids[1:] != ids[:-1]
    assert abs(changed.mean() - 0.05) < 4 * np.sqrt(0.05 * 0.95 / changed.size)
    assert len(set(ids[0])) == ids.shape[1]  # distinct agents never share an id
    none = perturb.perturb_frames(_ring_frames(20), perturb.NoiseModel(), seed=2)
    assert all(p.track == none[0].track for p in none) and all((p.score == 1).all() for p in none)


def test_association_recovers_identities():
    # Two agents crossing paths, listed in a different order in the second frame.
    a = perturb.GTFrame("a", "s", np.array([0.0, 0.0, 0.0]), 0.0, np.array([[10.0, 0.0], [12.0, 3.0]]), np.ones((2, 2)), np.zeros(2),
                        np.array([[4.0, 0.0], [-4.0, 0.0]]), np.zeros(2, np.int32), np.array([0, 1]))  # fmt: skip
    # Second frame: the ego moved 1 m forward; agent 0 is now at global (12, 0), agent 1 at (10, 3), listed swapped.
    b = perturb.GTFrame("b", "s", np.array([1.0, 0.0, 0.0]), 0.5, np.array([[9.0, 3.0], [11.0, 0.0], [30.0, 0.0]]), np.ones((3, 2)),
                        np.zeros(3), np.zeros((3, 2)), np.zeros(3, np.int32), np.zeros(0))  # fmt: skip
    assert perturb.associate(a, b, 2) == 3
    np.testing.assert_array_equal(b.track, [1, 0, 2])


def test_perturb_cli_and_presets(gt, tmp_path, capsys):
    out = tmp_path / "heavy.json"
    assert (
        cli.main(["data", "perturb", "--store", str(gt.path), "--out", str(out), "--preset", "heavy", "--seed", "1"])
        == 0
    )
    assert f"wrote {out}: tracking results for {len(gt)} samples" in capsys.readouterr().out
    res = perception.load_results(out)
    assert res.kind == "tracking" and set(res.boxes) == set(gt.tokens)
    assert json.loads(out.read_text())["meta"]["preset"] == "heavy"
    again = tmp_path / "again.json"
    perturb.perturb_store(gt.path, again, preset="heavy", seed=1)
    assert again.read_text() == out.read_text()  # seeded
    assert cli.main(["data", "perturb", "--store", str(gt.path), "--out", str(out), "--preset", "wild"]) == 2
    assert "unknown --preset 'wild'" in capsys.readouterr().err
    assert cli.main(["data", "perturb", "--store", str(gt.path), "--out", str(out), "--set", "pos_sd=1"]) == 2
    assert "--set 'pos_sd=1'" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert cli.main(["data", "perturb", "--store", str(gt.path), "--out", str(tmp_path / "file" / "x.json")]) == 2
    assert "cannot write" in capsys.readouterr().err
    # Presets get worse in order: fewer GT agents kept, more false positives.
    kept = []
    frames = perturb.gt_frames(gt)
    for name in ("light", "medium", "heavy"):
        o = perturb.perturb_frames(frames, perturb.PRESETS[name], seed=0)
        kept.append((np.mean(np.concatenate([~p.missed for p in o])), sum((p.gt_index < 0).sum() for p in o)))
    assert kept[0][0] > kept[1][0] > kept[2][0] and kept[0][1] < kept[1][1] < kept[2][1]


def test_association_against_nuscenes_instances(gt, sn_input):
    """On scene-0061 the recovered GT identities agree with the nuScenes instance tokens the ScenarioNet pickle keeps."""
    scenario = scenarionet.load_pickle(sn_input / "sd_nuscenes_v1.0-mini_scene-0061.pkl")
    steps = np.arange(0, int(scenario["length"]), 5)
    inst_xy, inst_id = [], []  # per keyframe: global centres and instance tokens
    for s in steps:
        xy, ids = [], []
        for tid, track in scenario["tracks"].items():
            if tid != "ego" and track["state"]["valid"][s] > 0:
                xy.append(track["state"]["position"][s, :2])
                ids.append(tid)
        inst_xy.append(np.asarray(xy))
        inst_id.append(ids)
    frames = [f for f in perturb.gt_frames(gt) if f.scene_token == scenario["metadata"]["scenario_token"]]
    assert len(frames) == len(steps)
    names = []
    for k, f in enumerate(frames):
        g = perturb._to_global(f.ego_pose, f.xy)
        d = np.linalg.norm(g[:, None] - inst_xy[k][None], axis=-1)
        assert (d.min(axis=1) < 1e-3).all()  # every store agent is one pickle box
        names.append([inst_id[k][j] for j in d.argmin(axis=1)])
    agree = total = 0
    for k in range(1, len(frames)):
        prev = dict(zip(names[k - 1], frames[k - 1].track))
        for name, track in zip(names[k], frames[k].track):
            if name in prev:
                total += 1
                agree += int(prev[name] == track)
        assert len(set(frames[k].track)) == len(frames[k].track)
    assert total > 500 and agree / total > 0.99, (agree, total)


def test_ego_only_source_refuses_perception(shared_data, gt_results, tmp_path):
    with pytest.raises(PerceptionError, match=r"gt\.json: the ego-trajectories source is ego-only"):
        convert.convert_source("ego-trajectories", tmp_path / "e", input_path=shared_data / "nuscenes-ego-trajectories",
                               progress=False, perception=gt_results)  # fmt: skip
    assert not (tmp_path / "e").exists()


@pytest.fixture(scope="module")
def light_results(gt, tmp_path_factory):
    path = tmp_path_factory.mktemp("light") / "light.json"
    perturb.perturb_store(gt.path, path, preset="light", kind="tracking", seed=0)
    return path


def test_perceived_store_reads_what_a_perception_conversion_writes(gt, sn_input, light_results, tmp_path):
    """The read-time view (precompute / eval --perception) and the conversion give the same records, ids included."""
    convert.convert_source(
        "scenarionet",
        tmp_path / "conv",
        input_path=sn_input,
        progress=False,
        perception=light_results,
        score_threshold=0.3,
    )
    conv = store.open_store(tmp_path / "conv")
    view = perception.perceived(gt, light_results, score_threshold=0.3)
    assert isinstance(view, perception.PerceivedStore) and len(view) == len(conv) == len(gt)
    assert view.manifest["perception"] == conv.manifest["source"]["perception"]
    changed = 0
    for i in range(len(gt)):
        a, b = view.record(i), conv.record(i)
        assert set(a) == set(b)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"sample {i} field {k}")
        changed += not np.array_equal(a["agents.boxes.center"], gt.record(i)["agents.boxes.center"])
    assert changed > len(gt) // 2  # light noise moves the agents of most frames
    s = view.samples(np.arange(4))
    np.testing.assert_array_equal(
        np.asarray(s.agents.boxes.center), np.stack([conv.record(i)["agents.boxes.center"] for i in range(4)])
    )
    assert perception.perceived(gt, None) is gt


def test_precompute_and_eval_take_perception_directly(gt, sn_input, light_results, tmp_path):
    from nsjax.evaluate import run as run_lib

    convert.convert_source(
        "scenarionet", tmp_path / "conv", input_path=sn_input, progress=False, perception=light_results
    )
    d_conv, d_view, d_gt = tmp_path / "d-conv", tmp_path / "d-view", tmp_path / "d-gt"
    precompute.precompute(tmp_path / "conv", d_conv, traces=False, progress=False)
    assert (
        cli.main(
            [
                "reason",
                "precompute",
                "--store",
                str(gt.path),
                "--out",
                str(d_view),
                "--perception",
                str(light_results),
                "--no-traces",
                "--no-progress",
            ]
        )
        == 0
    )
    precompute.precompute(gt, d_gt, traces=False, progress=False)
    x, y, z = load_decisions(d_conv), load_decisions(d_view), load_decisions(d_gt)
    for field in ("action", "speed", "tier"):
        np.testing.assert_array_equal(getattr(x, field), getattr(y, field))
    assert any(not np.array_equal(getattr(y, f), getattr(z, f)) for f in ("action", "speed"))  # noise changes decisions
    decided = json.loads((d_view / "manifest.json").read_text())
    assert decided["perception"]["file"] == "light.json" and decided["perception"]["score_threshold"] == 0.0
    with pytest.raises(precompute.PrecomputeError, match="--overwrite"):  # other agents: another fingerprint
        precompute.precompute(gt, d_view, traces=False, progress=False)
    view = perception.perceived(gt, light_results)
    run_lib._check_decided_on(view, d_view)  # the same file and threshold: fine
    with pytest.raises(
        run_lib.EvaluationError, match=r"decided on the store's own agents but planning from light.json \(score >= 0\)"
    ):
        run_lib._check_decided_on(view, d_gt)
    with pytest.raises(
        run_lib.EvaluationError, match=r"decided on light.json \(score >= 0\) but planning from the store's own"
    ):
        run_lib._check_decided_on(gt, d_view)
    with pytest.raises(run_lib.EvaluationError, match="decided on light.json"):
        run_lib._check_decided_on(perception.perceived(gt, light_results, score_threshold=0.5), d_view)


def test_perceived_store_needs_every_token(gt, light_results, tmp_path):
    obj = json.loads(light_results.read_text())
    dropped = str(gt.tokens[7])
    del obj["results"][dropped]
    path = tmp_path / "holes.json"
    path.write_text(json.dumps(obj))
    with pytest.raises(
        PerceptionError, match=rf"holes.json: no results for 1 of {len(gt)} samples .* e.g. '{dropped}'"
    ):
        perception.perceived(gt, path)
