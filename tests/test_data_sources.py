"""Sources end to end: synthetic nuScenes-format data through the real devkit,
the real ScenarioNet mini scenes and the real ego trajectories, values checked
by hand against the raw files on chosen frames."""

from __future__ import annotations

import concurrent.futures
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from nsjax import vocab
from nsjax.data import config as data_config
from nsjax.data import convert, ego_trajectories, geometry, nuscenes_source, scenarionet, store, synthetic
from nsjax.data.scene import Shapes, scene_records
from nsjax.data.schema import DataError

CAR, PED = vocab.code("category", "vehicle"), vocab.code("category", "pedestrian")
LANE, BOUNDARY, CROSSING = (vocab.code("map_kind", k) for k in ("lane_centerline", "road_boundary", "crossing"))
STRAIGHT, LEFT, RIGHT = (vocab.COMMANDS.index(c) for c in ("straight", "left", "right"))


# Every category the generator writes, mapped by hand (nsjax.data.categories documents the same table).
SYNTH_CLASS = {"vehicle.car": CAR, "vehicle.truck": CAR, "human.pedestrian.adult": PED, "vehicle.bicycle": vocab.code("category", "cyclist"),
               "movable_object.barrier": vocab.code("category", "barrier"), "movable_object.trafficcone": vocab.code("category", "traffic_cone"),
               "movable_object.debris": vocab.code("category", "other")}  # fmt: skip


def _rot(v, yaw):
    """Global vector(s) into a frame with heading yaw, written out by hand."""
    v = np.asarray(v, float)
    return np.stack(
        [math.cos(yaw) * v[..., 0] + math.sin(yaw) * v[..., 1], -math.sin(yaw) * v[..., 0] + math.cos(yaw) * v[..., 1]],
        -1,
    )


def _quat_yaw(q):
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


# ----------------------------------------------------------------------------- synthetic through the devkit


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    raw = synthetic.generate(root / "nuscenes", num_scenes=9, seed=0, seconds=12.0)
    cfg = data_config.get_section()
    cfg.version = synthetic.VERSION
    m = convert.convert_source("synthetic", root / "store", config=cfg, input_path=raw, progress=False)
    tables = {n: json.loads((raw / synthetic.VERSION / f"{n}.json").read_text())
              for n in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sample_annotation", "instance", "category")}  # fmt: skip
    return raw, store.open_store(root / "store"), m, tables


def _scene_samples(tables, scene_name):
    scene = next(s for s in tables["scene"] if s["name"] == scene_name)
    by_tok = {s["token"]: s for s in tables["sample"]}
    out, tok = [], scene["first_sample_token"]
    while tok:
        out.append(by_tok[tok])
        tok = by_tok[tok]["next"]
    return out


def _lidar_frame(tables, sample):
    sd = next(d for d in tables["sample_data"] if d["sample_token"] == sample["token"])
    pose = next(p for p in tables["ego_pose"] if p["token"] == sd["ego_pose_token"])
    cs = tables["calibrated_sensor"][0]
    yaw_e = _quat_yaw(pose["rotation"])
    # LIDAR_TOP sits 0.94 m ahead of the ego origin; its +y axis (forward) = ego +x.
    assert _quat_yaw(cs["rotation"]) == pytest.approx(-math.pi / 2)
    origin = np.asarray(pose["translation"][:2]) + cs["translation"][0] * np.array([math.cos(yaw_e), math.sin(yaw_e)])
    return origin, yaw_e


def test_synthetic_counts_and_families(synth):
    raw, st, m, tables = synth
    assert m["count"] == len(st) == 9 * 25  # 12 s at 2 Hz -> 25 keyframes per scene
    assert m["source"]["map"] and m["source"]["can_bus"]
    assert [s["description"] for s in tables["scene"]] == [f"synthetic family={f}" for f in synthetic.FAMILIES]


def test_synthetic_future_and_pose_by_hand(synth):
    raw, st, _, tables = synth
    samples = _scene_samples(tables, "scene-0001")
    i = 6
    o, yaw = zip(*[_lidar_frame(tables, s) for s in samples[i : i + 7]])
    r = st.record(st.index_of([samples[i]["token"]])[0])
    np.testing.assert_allclose(r["ego_pose"], [o[0][0], o[0][1], yaw[0]], atol=1e-6)
    want = np.stack([_rot(o[k] - o[0], yaw[0]) for k in range(1, 7)])
    np.testing.assert_allclose(r["future.xy"], want, atol=1e-4)
    np.testing.assert_allclose(
        r["future.yaw"], [math.remainder(yaw[k] - yaw[0], 2 * math.pi) for k in range(1, 7)], atol=1e-5
    )
    assert r["future.valid"].all()
    assert str(r["prev_token"]) == samples[i - 1]["token"] and str(r["next_token"]) == samples[i + 1]["token"]
    # Past the scene end: keyframe 22 of 25 has two valid future steps.
    r_end = st.record(st.index_of([samples[22]["token"]])[0])
    np.testing.assert_array_equal(r_end["future.valid"], [True, True, False, False, False, False])


def test_synthetic_boxes_by_hand(synth):
    raw, st, _, tables = synth
    samples = _scene_samples(tables, "scene-0004")  # pedestrian crossing
    cats = {c["token"]: c["name"] for c in tables["category"]}
    inst_cat = {i["token"]: cats[i["category_token"]] for i in tables["instance"]}
    i = 8
    o, yaw = _lidar_frame(tables, samples[i])
    r = st.record(st.index_of([samples[i]["token"]])[0])
    anns = [
        a for a in tables["sample_annotation"] if a["sample_token"] == samples[i]["token"] and a["num_lidar_pts"] >= 1
    ]
    near = [a for a in anns if np.hypot(*(np.asarray(a["translation"][:2]) - o)) <= 60.0]
    assert r["agents.valid"].sum() == len(near) > 0
    for a in near:
        c = _rot(np.asarray(a["translation"][:2]) - o, yaw)
        j = int(np.argmin(np.linalg.norm(r["agents.boxes.center"] - c, axis=1)))
        np.testing.assert_allclose(r["agents.boxes.center"][j], c, atol=1e-4)
        np.testing.assert_allclose(r["agents.boxes.size"][j], [a["size"][1], a["size"][0]], atol=1e-5)  # wlh -> (l, w)
        assert math.remainder(
            r["agents.boxes.yaw"][j] - (_quat_yaw(a["rotation"]) - yaw), 2 * math.pi
        ) == pytest.approx(0, abs=1e-5)
        name = inst_cat[a["instance_token"]]
        assert r["agents.category"][j] == SYNTH_CLASS[name], name
    # Future GT boxes at step t: annotations of keyframe i+t+1 with >= 1 lidar point near the GT ego then.
    for t in range(6):
        nxt = samples[i + t + 1]["token"]
        ego_t = r["future.xy"][t]
        cnt = sum(
            1
            for a in tables["sample_annotation"]
            if a["sample_token"] == nxt
            and a["num_lidar_pts"] >= 1
            and np.linalg.norm(_rot(np.asarray(a["translation"][:2]) - o, yaw) - ego_t) <= 60.0
        )
        assert r["future_boxes.valid"][t].sum() == cnt


def _devkit_velocity(nusc, token):
    v = nusc.box_velocity(token)[:2]
    return np.where(np.isfinite(v), v, 0.0)


def test_box_velocities_and_yaws_equal_the_devkit_on_every_annotation(synth):
    """scene_log's array pass gives what NuScenes.box_velocity and the per-quaternion yaw give, to the bit."""
    raw, *_ = synth
    nusc = nuscenes_source.load_nuscenes(raw, synthetic.VERSION)
    checked = 0
    for scene in nusc.scene:
        log = nuscenes_source.scene_log(nusc, scene, chunks=None)
        anns = [nusc.get("sample_annotation", a) for tok in log.sample_tokens for a in nusc.get("sample", tok)["anns"]]
        assert len(anns) == len(log.box_velocity) > 0
        want = np.array([_devkit_velocity(nusc, a["token"]) for a in anns])
        np.testing.assert_array_equal(log.box_velocity, want)
        np.testing.assert_array_equal(log.box_yaw, [geometry.yaw_from_quaternion(a["rotation"]) for a in anns])
        checked += len(anns)
    # Both ends of an instance's track difference one-sided; a lone annotation has none (0, the devkit's NaN).
    ends = sum(1 for a in nusc.sample_annotation if bool(a["prev"]) != bool(a["next"]))
    assert checked == len(nusc.sample_annotation) and ends > 0


def test_box_velocities_past_the_time_bound_and_beyond_the_scene(synth):
    """Neighbours further apart than the devkit's bound give 0 (its NaN); neighbours outside the annotations given
    are looked up in the devkit: both as NuScenes.box_velocity."""
    raw, *_ = synth
    nusc = nuscenes_source.load_nuscenes(raw, synthetic.VERSION)
    scene = nusc.scene[0]
    tokens = []
    tok = scene["first_sample_token"]
    while tok:
        tokens.append(tok)
        tok = nusc.get("sample", tok)["next"]
    # Keyframe 5 comes 1.2 s late: one-sided differences across it (0.5 + 1.2 s apart) pass the 1.5 s bound no
    # longer, centred ones over 2.2 s stay under their 3 s; from keyframe 9 on every sample is 4 s later still.
    frames = range(3, 12)
    anns = [nusc.get("sample_annotation", a) for j in frames for a in nusc.get("sample", tokens[j])["anns"]]
    before = np.array([_devkit_velocity(nusc, a["token"]) for a in anns])
    late = {t: 1_200_000 for t in tokens[5:6]} | {t: 5_200_000 for t in tokens[9:]}
    for t, shift in late.items():
        nusc.get("sample", t)["timestamp"] += shift
    stamps = np.array(
        [nusc.get("sample", tokens[j])["timestamp"] for j in frames for _ in nusc.get("sample", tokens[j])["anns"]]
    )
    got = nuscenes_source.box_velocities(nusc, anns, stamps)
    want = np.array([_devkit_velocity(nusc, a["token"]) for a in anns])
    np.testing.assert_array_equal(got, want)
    moved, now = np.any(before != 0.0, axis=1), np.any(want != 0.0, axis=1)
    assert (moved & ~now).any()  # the bound cut some velocities
    assert (now & np.any(want != before, axis=1)).any()  # others span the late keyframe, slower but kept
    assert any(
        a["prev"] and a["token"] and nusc.get("sample_annotation", a["prev"])["sample_token"] == tokens[2] for a in anns
    )  # a neighbour outside the annotations given (keyframe 2)
    assert nuscenes_source.box_velocities(nusc, [], np.zeros(0, np.int64)).shape == (0, 2)


def test_synthetic_can_bus_and_emergency(synth):
    raw, st, _, tables = synth
    samples = _scene_samples(tables, "scene-0008")  # emergency obstacle
    can = json.loads((raw / "can_bus" / "scene-0008_pose.json").read_text())
    by_time = {m["utime"]: m for m in can}
    recs = [st.record(k) for k in st.index_of([s["token"] for s in samples])]
    for s, r in zip(samples, recs):
        assert r["ego_state.speed"] == pytest.approx(by_time[s["timestamp"]]["vel"][0], abs=1e-5)
        assert bool(r["ego_state.valid"])
    acc = np.array([m["accel"][0] for m in can])
    assert acc.min() <= -6.0  # an emergency stop happened
    speeds = np.array([r["ego_state.speed"] for r in recs])
    assert speeds[-1] < 0.5 * speeds.max()  # and the ego is (nearly) stopped by the end


def test_synthetic_commands_match_turns(synth):
    raw, st, _, tables = synth

    def commands(name):
        toks = [s["token"] for s in _scene_samples(tables, name)]
        return [(int(st.record(k)["command"]), st.record(k)) for k in st.index_of(toks)]

    left = commands("scene-0006")
    assert any(c == LEFT for c, _ in left) and not any(c == RIGHT for c, _ in left)
    for c, r in left:
        if c == LEFT:
            assert r["future.xy"][r["future.valid"]][-1, 1] >= 2.0
    right = commands("scene-0007")
    assert any(c == RIGHT for c, _ in right) and not any(c == LEFT for c, _ in right)
    assert all(
        c == STRAIGHT for c, _ in commands("scene-0004")
    )  # pedestrian crossing: straight on (cruise may change lane)


def test_synthetic_map_through_devkit(synth):
    raw, st, _, tables = synth
    samples = _scene_samples(tables, "scene-0000")  # cruise: the ego keeps its lane
    r = st.record(st.index_of([samples[4]["token"]])[0])
    pts, kind, valid = r["map.points"], r["map.kind"], r["map.valid"]
    lane = pts[(kind == LANE)[:, None] & valid & (np.abs(pts[..., 0]) < 5)]
    assert np.abs(lane[:, 1]).min() < 0.05  # a lane centre line runs through the ego (0.94 m lidar offset is along x)
    bnd = pts[(kind == BOUNDARY)[:, None] & valid & (np.abs(pts[..., 0]) < 5)]
    right = bnd[bnd[:, 1] < 0, 1].max()
    assert min(abs(right + 5.25), abs(right + 1.75)) < 0.05  # road edge 7 m from the centre line, lanes 3.5 m wide
    ped = st.record(st.index_of([_scene_samples(tables, "scene-0004")[8]["token"]])[0])
    assert (ped["map.kind"][ped["map.valid"].any(1)] == CROSSING).any()


def test_synthetic_split_and_determinism(synth, tmp_path):
    raw, st, _, tables = synth
    cfg = data_config.get_section()
    cfg.version, cfg.split = synthetic.VERSION, "val"
    m = convert.convert_source("synthetic", tmp_path / "val", config=cfg, input_path=raw, progress=False)
    assert m["count"] == 25 and set(store.open_store(tmp_path / "val").scene_tokens) == {tables["scene"][4]["token"]}
    again = synthetic.generate(tmp_path / "again", num_scenes=2, seed=0, seconds=12.0)
    a = json.loads((again / synthetic.VERSION / "ego_pose.json").read_text())
    b = [p for p in tables["ego_pose"] if p["token"] in {x["token"] for x in a}]
    assert a == b  # same seed, same scenes


def test_synthetic_scenes_simulated_in_worker_processes_write_the_same_dataset(synth, tmp_path, monkeypatch):
    raw, _, _, _ = synth
    monkeypatch.setattr(synthetic, "PARALLEL_MIN_SCENES", 2)  # the workers' path for a few scenes
    spawned = []
    real_pool = concurrent.futures.ProcessPoolExecutor
    monkeypatch.setattr(
        concurrent.futures, "ProcessPoolExecutor", lambda *a, **k: spawned.append(a) or real_pool(*a, **k)
    )
    parallel = synthetic.generate(tmp_path / "parallel", num_scenes=3, seed=0, seconds=12.0, workers=2)
    assert spawned == [(2,)]  # two processes simulated the scenes
    serial = synthetic.generate(tmp_path / "serial", num_scenes=3, seed=0, seconds=12.0, workers=1)
    for table in sorted((serial / synthetic.VERSION).glob("*.json")):
        assert (parallel / synthetic.VERSION / table.name).read_bytes() == table.read_bytes(), table.name
    # and both equal the first scenes of the 9-scene fixture generated in this process
    poses = json.loads((parallel / synthetic.VERSION / "ego_pose.json").read_text())
    fixture = {p["token"]: p for p in json.loads((raw / synthetic.VERSION / "ego_pose.json").read_text())}
    assert poses and all(fixture[p["token"]] == p for p in poses)


def test_a_simulation_worker_starts_without_jax():
    """What a spawned simulation worker imports (the `nsjax` script's module, then `synthetic` to unpickle its
    job) leaves jax unloaded: its import was ~2 s of each worker's start-up, beside the planner's compile."""
    probe = "import sys, nsjax.cli, nsjax.data.synthetic; print(sorted({'jax', 'flax', 'optax'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.fixture()
def tiny(tmp_path):
    return synthetic.generate(tmp_path / "tiny", num_scenes=2, seed=1, seconds=3.0)


def _convert_tiny(raw, out, **kw):
    cfg = data_config.get_section()
    cfg.version, cfg.scenes_per_shard = synthetic.VERSION, 1
    return convert.convert_source("nuscenes", out, config=cfg, input_path=raw, progress=False, **kw)


def test_devkit_missing_table(tiny, tmp_path):
    (tiny / synthetic.VERSION / "sample_annotation.json").unlink()
    with pytest.raises(DataError, match=r"nuScenes table missing: .*sample_annotation\.json"):
        _convert_tiny(tiny, tmp_path / "st")


def test_devkit_malformed_json(tiny, tmp_path):
    path = tiny / synthetic.VERSION / "ego_pose.json"
    path.write_text(path.read_text()[:-40])
    with pytest.raises(DataError, match=r"ego_pose\.json: malformed JSON"):
        _convert_tiny(tiny, tmp_path / "st")
    mp = tiny / "maps" / "expansion" / f"{synthetic.LOCATION}.json"
    mp.write_text("{")
    with pytest.raises(DataError, match=r"singapore-onenorth\.json: malformed JSON"):
        nuscenes_source.map_chunks(tiny, synthetic.LOCATION, points_per_polyline=5, chunk_length=20.0)


def test_devkit_loads_only_when_a_scene_converts(tiny, tmp_path, monkeypatch):
    first = _convert_tiny(tiny, tmp_path / "st")
    opened = []
    real = nuscenes_source.load_nuscenes
    monkeypatch.setattr(nuscenes_source, "load_nuscenes", lambda *a: opened.append(a) or real(*a))
    again = _convert_tiny(tiny, tmp_path / "st")  # the same conversion: found complete from scene.json alone
    assert again["fingerprint"] == first["fingerprint"] and opened == []
    other = _convert_tiny(tiny, tmp_path / "st2", shard=(0, 1))
    assert other["count"] == first["count"] and len(opened) == 1  # a conversion that runs opens the devkit once


def test_devkit_error_on_reconversion_keeps_the_complete_store(tiny, tmp_path):
    first = _convert_tiny(tiny, tmp_path / "st")
    manifest = (tmp_path / "st" / "manifest.json").read_bytes()
    path = tiny / synthetic.VERSION / "ego_pose.json"
    path.write_text(path.read_text()[:-40])  # the devkit cannot load the tables now
    cfg = data_config.get_section()
    cfg.version, cfg.scenes_per_shard, cfg.points_per_polyline = synthetic.VERSION, 1, 7  # other settings: reconvert
    with pytest.raises(DataError, match=r"ego_pose\.json: malformed JSON"):
        convert.convert_source("nuscenes", tmp_path / "st", config=cfg, input_path=tiny, progress=False, overwrite=True)
    assert (tmp_path / "st" / "manifest.json").read_bytes() == manifest  # the old store is still complete
    assert len(store.open_store(tmp_path / "st")) == first["count"]


def test_scene_names_without_the_devkit_name_a_bad_scene_table(tiny):
    names = nuscenes_source.scene_table_names(tiny, synthetic.VERSION)
    assert names == [s["name"] for s in json.loads((tiny / synthetic.VERSION / "scene.json").read_text())]
    (tiny / synthetic.VERSION / "scene.json").write_text(json.dumps([{"token": "t"}]))
    with pytest.raises(DataError, match=r"scene\.json: every scene record needs a 'name'"):
        nuscenes_source.scene_table_names(tiny, synthetic.VERSION)


def test_devkit_nan_pose_keeps_written_units(tiny, tmp_path):
    tables = tiny / synthetic.VERSION
    scenes = json.loads((tables / "scene.json").read_text())
    poses = json.loads((tables / "ego_pose.json").read_text())
    sd = json.loads((tables / "sample_data.json").read_text())
    bad_sample = scenes[1]["first_sample_token"]
    bad_pose = next(d["ego_pose_token"] for d in sd if d["sample_token"] == bad_sample)
    for p in poses:
        if p["token"] == bad_pose:
            p["translation"][0] = float("nan")
    (tables / "ego_pose.json").write_text(json.dumps(poses))
    with pytest.raises(DataError, match=rf"sample {bad_sample}: non-finite ego pose field ego_xy"):
        _convert_tiny(tiny, tmp_path / "st")
    assert (tmp_path / "st" / "part-00000.json").exists() and not (tmp_path / "st" / "manifest.json").exists()


def test_devkit_nan_box(tiny, tmp_path):
    path = tiny / synthetic.VERSION / "sample_annotation.json"
    anns = json.loads(path.read_text())
    anns[3]["size"][1] = float("inf")
    path.write_text(json.dumps(anns))
    with pytest.raises(DataError, match=rf"sample {anns[3]['sample_token']}: non-finite box field box_size"):
        _convert_tiny(tiny, tmp_path / "st")


# ----------------------------------------------------------------------------- real ScenarioNet mini scenes


@pytest.fixture(scope="module")
def sn_store(shared_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("sn") / "store"
    m = convert.convert_source("scenarionet", out, input_path=shared_data / "nuscenes-mini-scenarionet", progress=False)
    return store.open_store(out), m


def test_scenarionet_counts(sn_store):
    st, m = sn_store
    assert m["count"] == len(st) == 404 and m["num_scenes"] == 10
    cmds = np.bincount([int(st.record(i)["command"]) for i in range(len(st))], minlength=3)
    assert cmds[STRAIGHT] > 0 and cmds[LEFT] + cmds[RIGHT] > 0


def test_scenarionet_frame_by_hand(sn_store, shared_data):
    st, _ = sn_store
    path = shared_data / "nuscenes-mini-scenarionet" / "sd_nuscenes_v1.0-mini_scene-0061.pkl"
    sc = scenarionet.load_pickle(path)
    ego = sc["tracks"]["ego"]["state"]
    j, step = 10, 50  # keyframe 10 = 10 Hz step 50
    r = st.record(st.index_of([f"{sc['metadata']['scenario_token']}-{j:03d}"])[0])
    h = ego["heading"]
    p = ego["position"][:, :2] + 0.943713 * np.stack(
        [np.cos(h), np.sin(h)], -1
    )  # LIDAR_TOP, 0.94 m ahead of the ego pose
    want = np.stack([_rot(p[step + 5 * k] - p[step], h[step]) for k in range(1, 7)])
    np.testing.assert_allclose(r["ego_pose"][:2], p[step], atol=1e-6)
    np.testing.assert_allclose(r["future.xy"], want, atol=1e-4)
    speed = np.linalg.norm(ego["velocity"][step])
    assert r["ego_state.speed"] == pytest.approx(speed, rel=1e-3)
    assert np.linalg.norm(r["future.xy"][0]) == pytest.approx(speed * 0.5, rel=0.2)  # moving forward along +x
    assert r["future.xy"][0, 0] > 0
    want_cmd = LEFT if want[-1, 1] >= 2 else RIGHT if want[-1, 1] <= -2 else STRAIGHT
    assert r["command"] == want_cmd
    # The nearest vehicle at this keyframe, transformed by hand.
    best = None
    for tid, tr in sc["tracks"].items():
        if tid == "ego" or tr["type"] != "VEHICLE" or not tr["state"]["valid"][step]:
            continue
        c = _rot(tr["state"]["position"][step, :2] - p[step], h[step])
        if best is None or np.linalg.norm(c) < np.linalg.norm(best[0]):
            best = (c, tr)
    c, tr = best
    k = int(np.argmin(np.linalg.norm(r["agents.boxes.center"] - c, axis=1)))
    np.testing.assert_allclose(r["agents.boxes.center"][k], c, atol=1e-4)
    np.testing.assert_allclose(
        r["agents.boxes.size"][k], [tr["state"]["length"][step, 0], tr["state"]["width"][step, 0]], atol=1e-5
    )
    assert math.remainder(
        r["agents.boxes.yaw"][k] - (tr["state"]["heading"][step] - h[step]), 2 * math.pi
    ) == pytest.approx(0, abs=1e-5)
    np.testing.assert_allclose(r["agents.velocity"][k], _rot(tr["state"]["velocity"][step], h[step]), atol=1e-4)
    assert r["agents.category"][k] == CAR
    # The ego drives in a lane: a lane centre line passes within 1.5 m beside it.
    lane = r["map.points"][(r["map.kind"] == LANE)[:, None] & r["map.valid"] & (np.abs(r["map.points"][..., 0]) < 3)]
    assert np.abs(lane[:, 1]).min() < 1.5


def test_scenarionet_future_boxes_by_hand(shared_data):
    path = shared_data / "nuscenes-mini-scenarionet" / "sd_nuscenes_v1.0-mini_scene-0757.pkl"
    sc = scenarionet.load_pickle(path)
    log = scenarionet.scene_from_scenario(sc, where=str(path), use_map=False)
    shapes = Shapes(max_polylines=1)
    r = scene_records(log, 0, shapes)[12]
    h = sc["tracks"]["ego"]["state"]["heading"]
    p = sc["tracks"]["ego"]["state"]["position"][:, :2] + 0.943713 * np.stack([np.cos(h), np.sin(h)], -1)
    for t in range(6):
        step = 5 * (12 + t + 1)
        ego_t = _rot(p[step] - p[60], h[60])
        cnt = sum(
            1
            for tid, tr in sc["tracks"].items()
            if tid != "ego"
            and tr["state"]["valid"][step]
            and np.linalg.norm(_rot(tr["state"]["position"][step, :2] - p[60], h[60]) - ego_t) <= 60
        )
        assert r["future_boxes.valid"][t].sum() == min(cnt, shapes.max_gt_boxes)


# ----------------------------------------------------------------------------- real ego trajectories


def test_ego_trajectories_counts_and_heading(shared_data, tmp_path):
    root = shared_data / "nuscenes-ego-trajectories"
    val = ego_trajectories.iter_scenes(root / "ego_trajectories_val.json")
    train = ego_trajectories.iter_scenes(root / "ego_trajectories_train.json")
    assert (len(val), len(train)) == (150, 700)
    logs = [load() for _, load in val]
    assert sum(len(s) for s in logs) == 6019
    assert sum(len(load()) for _, load in train) == 28130
    s = logs[0]
    k = 10
    d = s.ego_xy[k + 1] - s.ego_xy[k - 1]
    assert s.ego_yaw[k] == pytest.approx(math.atan2(d[1], d[0]))
    cfg = data_config.get_section()
    cfg.split = "val"
    sub = root / "ego_trajectories_val.json"
    data = json.loads(sub.read_text())
    first = {m: lst[:2] for m, lst in list(data["scenes"].items())[:1]}
    small = tmp_path / "ego_small.json"
    small.write_text(json.dumps({"split": "val", "num_scenes": 2, "scenes": first}))
    m = convert.convert_source("ego-trajectories", tmp_path / "st", config=cfg, input_path=small, progress=False)
    st = store.open_store(tmp_path / "st")
    entry = sorted(first[next(iter(first))], key=lambda e: e["scene_name"])[0]
    r = st.record(st.index_of([f"{entry['scene_token']}-{k:03d}"])[0])
    xy = np.asarray(entry["trajectory"])[:, :2]
    want = np.stack(
        [
            _rot(xy[k + i] - xy[k], s_yaw)
            for i, s_yaw in zip(range(1, 7), [ego_trajectories.geometry.heading_from_motion(xy)[k]] * 6)
        ]
    )
    np.testing.assert_allclose(r["future.xy"], want, atol=1e-4)
    assert not r["agents.valid"].any() and not r["map.valid"].any()
    assert m["count"] == sum(len(e["timestamps"]) for e in first[next(iter(first))])


def test_synthetic_expert_never_collides(synth):
    """The expert's GT boxes never overlap any GT box (checked with shapely at every future keyframe)."""
    from shapely.geometry import Polygon

    def rect(x, y, yaw, length, width):
        c, s = math.cos(yaw), math.sin(yaw)
        return Polygon([(x + c * dx - s * dy, y + s * dx + c * dy) for dx, dy in ((length / 2, width / 2), (length / 2, -width / 2),
                                                                                 (-length / 2, -width / 2), (-length / 2, width / 2))])  # fmt: skip

    raw, st, _, _ = synth
    b = st.samples(np.arange(len(st)))
    checked = 0
    for i in range(len(st)):
        for t in np.nonzero(b.future.valid[i])[0]:
            (x, y), yaw = b.future.xy[i, t], b.future.yaw[i, t]
            back = synthetic.LIDAR_TRANSLATION[0]  # the frame origin is the lidar, ahead of the ego centre
            ego = rect(x - back * math.cos(yaw), y - back * math.sin(yaw), yaw, *synthetic.EGO_SIZE)
            for g in np.nonzero(b.future_boxes.valid[i, t])[0]:
                box = rect(*b.future_boxes.center[i, t, g], b.future_boxes.yaw[i, t, g], *b.future_boxes.size[i, t, g])
                assert not ego.intersects(box), (str(st.tokens[i]), t, g)
                checked += 1
        # Nor do the other road users overlap one another (IDM gaps, spaced spawns, crosswalk yielding).
        agents = [
            rect(*b.agents.boxes.center[i, a], b.agents.boxes.yaw[i, a], *b.agents.boxes.size[i, a])
            for a in np.nonzero(b.agents.valid[i])[0]
        ]
        for a in range(len(agents)):
            for c in range(a + 1, len(agents)):
                assert not agents[a].intersects(agents[c]), (str(st.tokens[i]), a, c)
    assert checked > 1000


def test_synthetic_store_helper_and_cli(tmp_path, capsys, shared_data):
    from nsjax.cli import main

    path = convert.synthetic_store(tmp_path / "auto", num_scenes=2, seed=3, seconds=3.0, progress=False)
    st = store.open_store(path)
    assert len(st) == 2 * 7 and st.manifest["source"]["generator"]["seed"] == 3
    mtime = (path / "manifest.json").stat().st_mtime_ns
    convert.synthetic_store(tmp_path / "auto", num_scenes=2, seed=3, seconds=3.0, progress=False)
    assert (path / "manifest.json").stat().st_mtime_ns == mtime  # nothing redone
    src = shared_data / "nuscenes-mini-scenarionet" / "sd_nuscenes_v1.0-mini_scene-0757.pkl"
    assert main(["data", "convert", "--source", "scenarionet", "--input", str(src), "--out", str(tmp_path / "cli"), "--no-progress",
                 "--set", "max_agents=16", "num_future=12"]) == 0  # fmt: skip
    cli = store.open_store(tmp_path / "cli")
    assert len(cli) == 41 and cli.sample(0).agents.valid.shape == (16,) and cli.sample(0).future.valid.shape == (12,)
    assert "41 samples" in capsys.readouterr().out
    assert (
        main(
            [
                "data",
                "convert",
                "--source",
                "scenarionet",
                "--input",
                str(tmp_path / "nope"),
                "--out",
                str(tmp_path / "x"),
            ]
        )
        == 2
    )
    assert "ScenarioNet input not found" in capsys.readouterr().err
    assert main(["data", "info", str(tmp_path / "cli")]) == 0


def test_devkit_empty_scene(tiny, tmp_path):
    path = tiny / synthetic.VERSION / "scene.json"
    scenes = json.loads(path.read_text())
    scenes[1]["first_sample_token"], scenes[1]["nbr_samples"] = "", 0
    path.write_text(json.dumps(scenes))
    with pytest.raises(DataError, match=r"scene scene-0001 \(\w+\) has no samples"):
        _convert_tiny(tiny, tmp_path / "st")
    assert (tmp_path / "st" / "part-00000.json").exists()  # the good scene's unit is kept


def test_synthetic_expert_limits_and_family_events(synth):
    """From the CAN bus the dataset ships: kinematic limits hold, and each family's event happens."""
    raw, st, _, tables = synth
    for j, fam in enumerate(synthetic.FAMILIES):
        can = json.loads((raw / "can_bus" / f"scene-{j:04d}_pose.json").read_text())
        v = np.array([m["vel"][0] for m in can])
        a = np.array([m["accel"][0] for m in can])
        yr = np.array([m["rotation_rate"][2] for m in can])
        xy = np.array([m["pos"][:2] for m in can])
        yaw = np.array([_quat_yaw(m["orientation"]) for m in can])
        assert (
            v.max() <= synthetic.SPEED_LIMIT + 1e-6
            and a.min() >= -synthetic.A_EMERGENCY - 1e-6
            and a.max() <= synthetic.A_MAX + 1e-6
        ), fam
        assert np.abs(v * yr).max() <= synthetic.A_LAT_MAX + 0.3, fam  # lateral acceleration budget (10 Hz differences)
        lateral = _rot(xy[-1] - xy[0], yaw[0])[1]
        turn = math.remainder(yaw[-1] - yaw[0], 2 * math.pi)
        if fam == "stopped_lane_change":
            assert lateral == pytest.approx(synthetic.LANE_WIDTH, abs=0.1)  # one lane to the left
        elif fam == "turn_left":
            assert turn == pytest.approx(math.pi / 2, abs=0.2)
        elif fam == "turn_right":
            assert turn == pytest.approx(-math.pi / 2, abs=0.2)
        elif fam in (
            "follow_brake",
            "cut_in",
        ):  # reacts to the braking / cutting-in vehicle, or departs from a red-light queue
            assert a.min() < -1.0 or (fam == "follow_brake" and v[0] == 0.0 and v.max() > 2.0)
        elif fam == "pedestrian_crossing":
            assert v.min() < 0.5 * v.max()  # slows to let the pedestrian cross
        elif fam == "cruise":  # straight on, or one lane change of its own choosing
            assert min(abs(lateral), abs(abs(lateral) - synthetic.LANE_WIDTH)) < 0.1
        else:
            assert abs(lateral) < 0.1 or fam == "stopped_nudge"
