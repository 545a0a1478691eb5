"""Data layer units: geometry, record encoding, the store, grain pipelines, bad input."""

from __future__ import annotations

import json
import math
import os
import pickle

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nsjax import types, vocab
from nsjax.data import config as data_config
from nsjax.data import ego_trajectories, geometry, pipeline, scenarionet, schema, store
from nsjax.data.scene import SceneLog, Shapes, scene_records
from nsjax.data.schema import DataError
from nsjax.data.decisions import write_decisions

SMALL = Shapes(num_future=6, num_history=4, max_agents=8, max_gt_boxes=8, max_polylines=4, points_per_polyline=5)


def _straight_scene(n=12, speed=5.0, name="scene-a", token_prefix="a", dt=0.5, yaw=math.pi / 2):
    """Ego driving north (global yaw pi/2) at constant speed, one parked car 10 m ahead-left."""
    t = np.arange(n) * dt
    xy = np.stack([np.full(n, 100.0), 50.0 + speed * t], -1)
    return SceneLog(
        scene_token=f"tok-{name}", scene_name=name, source=f"test:{name}", sample_tokens=[f"{token_prefix}{i:02d}" for i in range(n)],
        timestamps=t, ego_xy=xy, ego_yaw=np.full(n, yaw), ego_status=None,
        box_frame=np.arange(n), box_xy=np.tile([[98.0, 60.0]], (n, 1)), box_size=np.tile([[4.5, 1.9]], (n, 1)),
        box_yaw=np.full(n, math.pi / 2), box_velocity=np.zeros((n, 2)), box_category=np.zeros(n, np.int32),
        box_lidar_points=np.full(n, 10, np.int32),
    )  # fmt: skip


# ----------------------------------------------------------------------------- geometry


def test_to_local_by_hand():
    # Ego at (1, 1) facing north: a point 2 m north is 2 m ahead, a point 1 m east is 1 m to the right.
    p = geometry.to_local([[1.0, 3.0], [2.0, 1.0]], [1.0, 1.0], math.pi / 2)
    np.testing.assert_allclose(p, [[2.0, 0.0], [0.0, -1.0]], atol=1e-12)


def test_heading_from_motion_carries_over_when_stopped():
    xy = np.array([[0, 0], [1, 1], [2, 2], [2, 2], [2, 2], [2, 3]], float)
    yaw = geometry.heading_from_motion(xy, min_step=0.2)
    np.testing.assert_allclose(yaw[:3], math.pi / 4)
    assert yaw[3] == pytest.approx(math.pi / 4)  # central difference (2,2)-(2,2) = 0: carried over
    assert yaw[5] == pytest.approx(math.pi / 2)


def test_cut_and_resample():
    pieces = geometry.cut_polyline([[0, 0], [50, 0]], 20.0)
    assert len(pieces) == 3
    np.testing.assert_allclose([p[-1, 0] for p in pieces], [50 / 3, 100 / 3, 50])
    np.testing.assert_allclose(geometry.resample([[0, 0], [10, 0], [10, 10]], 3), [[0, 0], [10, 0], [10, 10]])
    line = np.array([[0, 0], [30, 0], [30, 25], [12, 25]], float)
    fast = geometry.cut_and_resample(line, 20.0, 7)
    slow = np.stack([geometry.resample(p, 7) for p in geometry.cut_polyline(line, 20.0)])
    np.testing.assert_allclose(fast, slow, atol=1e-9)
    assert fast.shape == (4, 7, 2)  # 73 m in pieces of <= 20 m


def test_quaternion_roundtrip():
    for yaw in (-3.0, -1.0, 0.0, 0.5, 2.9):
        assert geometry.yaw_from_quaternion(geometry.quaternion_from_yaw(yaw)) == pytest.approx(yaw)


# ----------------------------------------------------------------------------- samples from a scene log


def test_scene_records_by_hand():
    recs = scene_records(_straight_scene(), 3, SMALL)
    r = recs[4]
    # Speed 5 m/s, dt 0.5 s: the future is 2.5 m apart straight ahead; history behind.
    np.testing.assert_allclose(r["future.xy"], [[2.5 * (k + 1), 0.0] for k in range(6)], atol=1e-5)
    np.testing.assert_allclose(r["ego_history.xy"], [[-2.5 * (4 - k), 0.0] for k in range(4)], atol=1e-5)
    assert r["command"] == vocab.COMMANDS.index("straight")
    assert r["scene_index"] == 3 and r["frame_index"] == 4
    assert str(r["prev_token"]) == "a03" and str(r["next_token"]) == "a05"
    # Car at global (98, 60), ego at (100, 60) facing north: 0 m ahead, 2 m left; same heading.
    np.testing.assert_allclose(r["agents.boxes.center"][0], [0.0, 2.0], atol=1e-5)
    assert r["agents.boxes.yaw"][0] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(r["agents.boxes.size"][0], [4.5, 1.9])
    assert r["agents.valid"].sum() == 1
    # Future box of keyframe 5 in the current frame: the same parked car.
    np.testing.assert_allclose(r["future_boxes.center"][0, 0], [0.0, 2.0], atol=1e-5)
    assert r["ego_state.speed"] == pytest.approx(5.0) and bool(r["ego_state.valid"])
    # Near the scene end the future is masked: keyframe 9 of 12 has 2 valid steps.
    np.testing.assert_array_equal(recs[9]["future.valid"], [True, True, False, False, False, False])
    assert not recs[11]["future.valid"].any() and not recs[11]["future_boxes.valid"].any()
    assert not recs[0]["ego_history.valid"].any()


def test_command_left_right():
    n = 10
    sc = _straight_scene(n=n, yaw=0.0)
    sc.ego_xy = np.stack([np.arange(n) * 3.0, np.zeros(n)], -1)
    sc.ego_xy[7:, 1] = [2.5, 3.0, 3.0]  # drifts left at the end
    recs = scene_records(sc, 0, SMALL)
    assert recs[1]["command"] == vocab.COMMANDS.index("left")  # last future (frame 7) y = 2.5 >= 2
    sc.ego_xy[7:, 1] *= -1
    assert scene_records(sc, 0, SMALL)[1]["command"] == vocab.COMMANDS.index("right")


def test_nan_pose_and_box_rejected():
    sc = _straight_scene()
    sc.ego_xy[5, 0] = np.nan
    with pytest.raises(DataError, match=r"test:scene-a.*sample a05.*ego_xy"):
        scene_records(sc, 0, SMALL)
    sc = _straight_scene()
    sc.box_size[7, 1] = np.inf
    with pytest.raises(DataError, match=r"sample a07.*box_size"):
        scene_records(sc, 0, SMALL)


def test_empty_scene_rejected():
    sc = _straight_scene(n=0)
    with pytest.raises(DataError, match="scene-a.*no keyframes"):
        scene_records(sc, 0, SMALL)


def test_record_roundtrip_and_sample():
    r = scene_records(_straight_scene(), 0, SMALL)[2]
    back = schema.decode(schema.encode(r))
    assert set(back) == set(r)
    for k in r:
        assert back[k].shape == r[k].shape and back[k].dtype == r[k].dtype, k
        np.testing.assert_array_equal(back[k], r[k])
    s = schema.sample_from_arrays(back, 7)
    assert isinstance(s, types.Sample) and int(s.index) == 7
    s.validate()


# ----------------------------------------------------------------------------- store


def _scenes(n_scenes=3, bad=None):
    out = []
    for j in range(n_scenes):

        def load(j=j):
            sc = _straight_scene(name=f"scene-{j}", token_prefix=f"s{j}-")
            if j == bad:
                sc.box_xy[3, 0] = np.nan
            return sc

        out.append((f"scene-{j}", load))
    return out


def test_store_roundtrip(tmp_path):
    m = store.convert(
        tmp_path / "st", _scenes(), shapes=SMALL, source={"name": "test"}, scenes_per_shard=2, progress=False
    )
    assert m["count"] == 36 and m["num_units"] == 2
    st = store.open_store(tmp_path / "st")
    assert len(st) == 36 and st.tokens[13] == "s1-01" and st.scene_tokens[13] == "tok-scene-1"
    np.testing.assert_array_equal(st.index_of(["s2-05", "s0-00"]), [29, 0])
    b = st.samples([0, 13, 29])
    b.validate()
    np.testing.assert_array_equal(b.index, [0, 13, 29])
    np.testing.assert_array_equal(b.scene_index, [0, 1, 2])
    assert b.future.xy.shape == (3, 6, 2)
    assert float(st.sample(13).future.xy[0, 0]) == pytest.approx(2.5)
    with pytest.raises(store.StoreError, match="unknown sample token"):
        st.index_of(["nope"])


def test_store_failure_keeps_written_units_and_resumes(tmp_path):
    out = tmp_path / "st"
    with pytest.raises(DataError, match=r"sample s2-03.*box_xy"):
        store.convert(out, _scenes(bad=2), shapes=SMALL, source={"name": "test"}, scenes_per_shard=1, progress=False)
    assert (out / "part-00000.json").exists() and (out / "part-00001.json").exists()
    assert not (out / "part-00002.json").exists() and not (out / "manifest.json").exists()
    assert not list(out.glob(".*tmp*"))
    with pytest.raises(store.StoreError, match="incomplete"):
        store.open_store(out)
    before = (out / "part-00000.array_record").stat().st_mtime_ns
    m = store.convert(out, _scenes(), shapes=SMALL, source={"name": "test"}, scenes_per_shard=1, progress=False)
    assert m["count"] == 36
    assert (out / "part-00000.array_record").stat().st_mtime_ns == before  # resumed, not rewritten


def test_store_refuses_to_clobber_a_different_store(tmp_path):
    out = tmp_path / "st"
    store.convert(out, _scenes(2), shapes=SMALL, source={"name": "test"}, progress=False)
    with pytest.raises(store.StoreError, match="different complete store"):
        store.convert(out, _scenes(3), shapes=SMALL, source={"name": "test"}, progress=False)
    assert len(store.open_store(out)) == 24  # the old store is intact


def test_sharded_conversion(tmp_path):
    out = tmp_path / "st"
    kw = dict(shapes=SMALL, source={"name": "test"}, scenes_per_shard=1, progress=False)
    assert store.convert(out, _scenes(), shard=(1, 2), **kw) is None  # unit 1 only; 0 and 2 pending
    m = store.convert(out, _scenes(), shard=(0, 2), **kw)
    assert m["count"] == 36
    ref = store.convert(tmp_path / "ref", _scenes(), **kw)
    np.testing.assert_array_equal(store.open_store(out).tokens, store.open_store(tmp_path / "ref").tokens)
    assert ref["count"] == 36


# ----------------------------------------------------------------------------- pipeline


@pytest.fixture()
def small_store(tmp_path):
    store.convert(tmp_path / "st", _scenes(), shapes=SMALL, source={"name": "test"}, progress=False)
    return tmp_path / "st"


def test_pipeline_shuffle_repeat_and_shapes(small_store):
    ds = pipeline.make_dataset(small_store, batch_size=5, seed=3)
    it = iter(ds)
    idx = [next(it).sample.index for _ in range(14)]  # 7 batches per epoch (36 // 5)
    for b in idx:
        assert b.shape == (5,)
    e1, e2 = np.concatenate(idx[:7]), np.concatenate(idx[7:])
    assert len(set(e1)) == 35 and len(set(e2)) == 35  # no repeats within an epoch
    assert not np.array_equal(e1, e2)  # reshuffled each epoch
    again = iter(pipeline.make_dataset(small_store, batch_size=5, seed=3))
    np.testing.assert_array_equal(next(again).sample.index, idx[0])
    other = iter(pipeline.make_dataset(small_store, batch_size=5, seed=4))
    assert not np.array_equal(next(other).sample.index, idx[0])


def test_pipeline_decisions_join(small_store, tmp_path):
    st = store.open_store(small_store)
    tokens = st.tokens[::2]
    write_decisions(
        tmp_path / "dec", tokens, np.arange(len(tokens)) % 9, np.full(len(tokens), 4), np.full(len(tokens), 2)
    )
    ds = pipeline.make_dataset(
        small_store, decisions_dir=tmp_path / "dec", batch_size=4, seed=0, shuffle=False, repeat=False
    )
    with pytest.raises(pipeline.MissingDecisionError, match=r"no decision for sample token 's0-01'"):
        next(iter(ds))
    ds = pipeline.make_dataset(small_store, decisions_dir=tmp_path / "dec", batch_size=4, seed=0, shuffle=False, repeat=False,
                               allow_missing_decisions=True)  # fmt: skip
    b = next(iter(ds))
    np.testing.assert_array_equal(b.decision.valid, [True, False, True, False])
    np.testing.assert_array_equal(b.decision.action, [0, 0, 1, 0])
    np.testing.assert_array_equal(b.decision.speed, [4, 0, 4, 0])
    assert len(list(ds)) == 9


def test_batch_is_a_jit_pytree(small_store):
    b = next(iter(pipeline.make_dataset(small_store, batch_size=4, seed=0)))

    @jax.jit
    def forward_extent(batch):
        m = batch.sample.future.valid
        return jnp.sum(jnp.where(m, batch.sample.future.xy[..., 0], 0.0), axis=-1), batch.decision.valid.sum()

    ext, nvalid = forward_extent(b)
    want = np.where(b.sample.future.valid, b.sample.future.xy[..., 0], 0).sum(-1)
    np.testing.assert_allclose(np.asarray(ext), want, rtol=1e-6)
    assert int(nvalid) == 0


def test_iterator_checkpoint_with_orbax(small_store, tmp_path):
    import grain
    import orbax.checkpoint as ocp

    ds = pipeline.make_dataset(small_store, batch_size=4, seed=1)
    it = iter(ds)
    for _ in range(3):
        next(it)
    mngr = ocp.CheckpointManager(tmp_path / "ckpt", item_names=("data",))
    mngr.save(3, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(it)))
    mngr.wait_until_finished()
    want = [next(it).sample.index for _ in range(2)]
    fresh = iter(pipeline.make_dataset(small_store, batch_size=4, seed=1))
    mngr.restore(3, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(fresh)))
    got = [next(fresh).sample.index for _ in range(2)]
    np.testing.assert_array_equal(got, want)


# ----------------------------------------------------------------------------- bad input


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch evil-was-run",))


def test_pickle_with_disallowed_global_rejected(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "sd_evil.pkl"
    path.write_bytes(pickle.dumps({"tracks": {}, "metadata": {}, "length": 0, "map_features": {}, "x": _Evil()}))
    with pytest.raises(scenarionet.UnsafePickleError, match=r"sd_evil\.pkl.*disallowed global (posix|nt)\.system"):
        scenarionet.load_pickle(path)
    assert not (tmp_path / "evil-was-run").exists()
    assert isinstance(scenarionet.UnsafePickleError("x"), ValueError)


def test_truncated_pickle_rejected(tmp_path):
    path = tmp_path / "sd_cut.pkl"
    path.write_bytes(pickle.dumps({"a": np.zeros(10)})[:20])
    with pytest.raises(DataError, match=r"sd_cut\.pkl: not a readable"):
        scenarionet.load_pickle(path)


def test_ego_trajectories_bad_json_and_empty_scene(tmp_path):
    bad = tmp_path / "ego.json"
    bad.write_text('{"scenes": {"boston-seaport": [')
    with pytest.raises(DataError, match=r"ego\.json: malformed JSON"):
        ego_trajectories.load_json(bad)
    empty = tmp_path / "ego_empty.json"
    empty.write_text(
        json.dumps(
            {"scenes": {"m": [{"scene_token": "t", "scene_name": "scene-9999", "timestamps": [], "trajectory": []}]}}
        )
    )
    ((key, load),) = ego_trajectories.iter_scenes(empty)
    with pytest.raises(DataError, match=r"ego_empty\.json: scene scene-9999 \(t\) has no keyframes"):
        load()
    with pytest.raises(DataError, match="not found"):
        ego_trajectories.load_json(tmp_path / "missing.json")


def test_config_section_defaults():
    c = data_config.get_section()
    assert (c.num_future, c.num_history, c.max_agents, c.dt) == (6, 4, 64, 0.5)
    assert Shapes.from_config(c).max_gt_boxes == c.max_gt_boxes


def test_history_and_future_carry_the_real_timestamps():
    # Uneven keyframe gaps (nuScenes: 0.40-0.65 s): times relative to the current keyframe, 0 where invalid.
    scene = _straight_scene(n=8)
    scene.timestamps = np.array([0.0, 0.45, 1.0, 1.4, 2.05, 2.5, 3.1, 3.5])
    recs = scene_records(scene, 0, SMALL)
    np.testing.assert_allclose(recs[4]["ego_history.time"], [-2.05, -1.6, -1.05, -0.65], atol=1e-6)
    np.testing.assert_allclose(recs[4]["future.time"], [0.45, 1.05, 1.45, 0, 0, 0], atol=1e-6)
    np.testing.assert_array_equal(recs[4]["future.valid"], [True, True, True, False, False, False])
    np.testing.assert_allclose(recs[1]["ego_history.time"], [0, 0, 0, -0.45], atol=1e-6)
    # The derived ego status divides by the real gaps too: 5 m/s poses at uneven times are not 5 m/s.
    xy_gap = scene.ego_xy[4, 1] - scene.ego_xy[3, 1]  # 2.5 m (the poses were laid out at 0.5 s)
    assert recs[4]["ego_state.speed"] == pytest.approx(xy_gap / 0.65, rel=1e-5)


def test_old_schema_store_gives_a_clear_error(tmp_path):
    store.convert(tmp_path / "st", _scenes()[:1], shapes=SMALL, source={"name": "test"}, progress=False)
    manifest = tmp_path / "st" / store.MANIFEST_FILE
    m = json.loads(manifest.read_text())
    m["schema"] = 1
    manifest.write_text(json.dumps(m))
    with pytest.raises(store.StoreError, match=r"manifest\.json: store schema 1 != supported 2 .*convert it again"):
        store.open_store(tmp_path / "st")


def test_ego_only_store_has_no_agent_box_or_map_padding(tmp_path):
    from nsjax.data import config as data_config, convert

    path = tmp_path / "ego.json"
    t_us = (1_000_000 * np.array([0.0, 0.5, 0.95, 1.5, 2.0, 2.55, 3.0])).astype(int).tolist()
    traj = [[0.0, 8.0 * t / 1e6, 0.0] for t in t_us]
    path.write_text(
        json.dumps(
            {
                "scenes": {
                    "m": [{"scene_token": "t", "scene_name": "scene-0001", "timestamps": t_us, "trajectory": traj}]
                }
            }
        )
    )
    cfg = data_config.get_section()
    cfg.split = "val"
    m = convert.convert_source("ego-trajectories", tmp_path / "st", config=cfg, input_path=path, progress=False)
    assert (m["shapes"]["max_agents"], m["shapes"]["max_gt_boxes"], m["shapes"]["max_polylines"]) == (0, 0, 0)
    s = store.open_store(tmp_path / "st").samples(np.arange(7))
    s.validate()
    assert (
        s.agents.valid.shape == (7, 0)
        and s.future_boxes.valid.shape == (7, 6, 0)
        and s.map.points.shape == (7, 0, 20, 2)
    )
    np.testing.assert_allclose(s.ego_history.time[3], [0, -1.5, -1.0, -0.55], atol=1e-6)
    assert not s.ego_history.valid[3, 0]
