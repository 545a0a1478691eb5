"""Precompute over a real store (the 10 nuScenes-mini scenes): decisions, traces, resume, shards, cache, dual rate."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nsjax import cli, vocab
from nsjax.reasoning import Reasoner, SceneError, extractors, scene_from_sample, validate_scene
from nsjax.reasoning import config as rconfig
from nsjax.reasoning.extractors.base import Extraction
from nsjax.reasoning.precompute import ExtractionCache, plan_units, precompute
from nsjax.data.decisions import load_decisions

CFG = rconfig.get_section()


@pytest.fixture(scope="module")
def mini_store(tmp_path_factory, shared_data):
    from nsjax.data.convert import convert_source
    from nsjax.data.store import open_store

    out = tmp_path_factory.mktemp("sn_mini") / "store"
    convert_source("scenarionet", out, input_path=shared_data / "nuscenes-mini-scenarionet", progress=False)
    return open_store(out)


class Head:
    """The first scenes of a store (up to n samples, whole scenes), same interface as the store."""

    def __init__(self, store, n):
        st = np.asarray(store.scene_tokens)
        cut = (
            int(np.flatnonzero(np.r_[st[1:] != st[:-1], True])[np.flatnonzero(np.r_[st[1:] != st[:-1], True]) < n][-1])
            + 1
        )
        self.store, self.tokens, self.scene_tokens = store, store.tokens[:cut], store.scene_tokens[:cut]
        self.path = f"{store.path}#head{cut}"

    def __len__(self):
        return len(self.tokens)

    def sample(self, i):
        return self.store.sample(i)


@pytest.fixture(scope="module")
def head(mini_store):
    return Head(mini_store, 130)


@pytest.fixture(scope="module")
def full_run(mini_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("dec") / "full"
    manifest = precompute(mini_store, out, config=CFG, progress=False, unit_frames=128)
    return out, manifest


def test_plan_units_never_splits_a_scene():
    st = np.array(["a"] * 5 + ["b"] * 3 + ["c"] * 4)
    assert plan_units(st, 4) == [(0, 5), (5, 12)]
    assert plan_units(st, 100) == [(0, 12)]


def test_scene_from_sample_is_a_valid_scene(mini_store):
    s = mini_store.sample(10)
    sc = scene_from_sample(s)
    assert validate_scene(sc) == sc  # already in the contract's normalised form
    assert len(sc["objects"]) == int(np.asarray(s.agents.valid).sum())
    assert sc["ego"]["command"] == vocab.COMMANDS[int(s.command)]
    assert sc["ego"]["speed"] == pytest.approx(float(s.ego_state.speed))
    o, j = sc["objects"][0], int(sc["objects"][0]["id"])
    assert (o["x"], o["y"]) == pytest.approx(tuple(np.asarray(s.agents.boxes.center)[j]))
    # the store's raw record (the precompute's fast path) gives the same scene
    assert scene_from_sample(mini_store.record(10)) == sc
    with pytest.raises(SceneError, match="agents.valid"):
        scene_from_sample({"command": np.int32(0)})


def test_precompute_writes_every_sample(full_run, mini_store):
    out, manifest = full_run
    table = load_decisions(out)
    assert len(table) == len(mini_store) == manifest["count"]
    # spot-check against deciding the same samples directly
    r = Reasoner(CFG)
    for i in (0, 57, 200, len(mini_store) - 1):
        d = r.decide(scene_from_sample(mini_store.sample(i)), validated=True)
        a, s, t, found = table.lookup([mini_store.tokens[i]])
        assert found[0] and (a[0], s[0], t[0]) == d.codes
    lines = (out / "traces.jsonl").read_text().splitlines()
    assert len(lines) == len(mini_store)
    first = json.loads(lines[0])
    assert first["token"] == str(mini_store.tokens[0]) and "fired_axioms" in first["trace"]
    assert sum(manifest["counts"]["actions"].values()) == len(mini_store)


def test_precompute_resumes_without_recomputing(full_run, mini_store, capsys):
    out, _ = full_run
    units = sorted(next(out.glob("units-*")).glob("unit-*.npz"))
    mtimes = [u.stat().st_mtime_ns for u in units]
    precompute(mini_store, out, config=CFG, progress=False, unit_frames=128)
    assert "already done" in capsys.readouterr().out
    assert [u.stat().st_mtime_ns for u in units] == mtimes
    # a lost unit is redone, the others are kept
    units[1].unlink()
    precompute(mini_store, out, config=CFG, progress=False, unit_frames=128)
    assert units[1].is_file() and units[0].stat().st_mtime_ns == mtimes[0]


def test_shards_merge_into_the_same_store(head, tmp_path):
    whole = precompute(head, tmp_path / "whole", config=CFG, progress=False, unit_frames=30, traces=False)
    assert whole["count"] == len(head) and len(plan_units(head.scene_tokens, 30)) >= 2
    out = tmp_path / "sharded"
    assert precompute(head, out, config=CFG, progress=False, unit_frames=30, shard=(0, 2), traces=False) is None
    assert not (out / "decisions.npz").exists()
    assert precompute(head, out, config=CFG, progress=False, unit_frames=30, shard=(1, 2), traces=False) is not None
    a, b = load_decisions(tmp_path / "whole"), load_decisions(out)
    assert (
        (a.tokens == b.tokens).all()
        and (a.action == b.action).all()
        and (a.speed == b.speed).all()
        and (a.tier == b.tier).all()
    )


class Counting:
    """A deterministic non-template extractor that counts its calls."""

    name = "counting"
    model = "counting-v1"
    prompt_hash = "p0"
    calls = 0

    def __init__(self, config=None):
        pass

    def extract(self, scene, facts):
        Counting.calls += 1
        return Extraction(
            rules=["suggestion(yield, creep, safety) :- lead(I), object(I, vehicle, D, _, _, _, _, _), D < 15."],
            source="counting",
        )


def test_dual_rate_and_extractor_cache(head, tmp_path):
    mini_store = head
    extractors.register("counting", Counting, replace=True)
    try:
        Counting.calls = 0
        precompute(mini_store, tmp_path / "k4", config=CFG, extractor="counting", llm_every=4, progress=False)
        scenes = np.asarray(mini_store.scene_tokens)
        starts = np.flatnonzero(np.r_[True, scenes[1:] != scenes[:-1]])
        lengths = np.diff(np.r_[starts, len(scenes)])
        expected = int(sum((n + 3) // 4 for n in lengths))  # frames 0, 4, 8, ... of each scene
        assert Counting.calls == expected
        traces = [json.loads(x)["trace"] for x in (tmp_path / "k4" / "traces.jsonl").read_text().splitlines()]
        assert sum(t["rules_refreshed"] for t in traces) == expected
        assert all(t["extractor"]["source"] == "counting" for t in traces)
        cache = ExtractionCache(tmp_path / "k4" / "cache")
        assert len(list(cache.root.glob("*/*.json"))) == expected
        # a fresh run elsewhere with the same cache calls the extractor never again
        Counting.calls = 0
        (tmp_path / "k4b").mkdir()
        (tmp_path / "k4" / "cache").rename(tmp_path / "k4b" / "cache")
        precompute(mini_store, tmp_path / "k4b", config=CFG, extractor="counting", llm_every=4, progress=False)
        assert Counting.calls == 0
        a, b = load_decisions(tmp_path / "k4"), load_decisions(tmp_path / "k4b")
        assert (a.action == b.action).all() and (a.speed == b.speed).all()
    finally:
        extractors.unregister("counting")


def test_fallback_share_is_recorded_when_the_llm_is_unreachable(head, tmp_path, capsys):
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = rconfig.get_section()
    cfg.llm.openai.base_url = f"http://127.0.0.1:{port}/v1"
    cfg.llm.openai.model, cfg.llm.openai.max_retries = "m", 0
    manifest = precompute(head, tmp_path / "llm", config=cfg, extractor="openai", llm_every=1, progress=False)
    out = capsys.readouterr()
    assert (
        manifest["extractor"] == "openai"
        and manifest["fallback_frames"] == len(head)
        and manifest["fallback_share"] == 1.0
    )
    assert f"{len(head)} frames (100.0%) fell back from openai" in out.out
    assert out.err.count("frames in a row") == 1  # the circuit opened once, and said so once
    plain = precompute(head, tmp_path / "tpl", config=CFG, progress=False)
    assert plain["fallback_frames"] == 0 and plain["fallback_share"] == 0.0


def test_cli_precompute_with_workers(shared_data, tmp_path, capsys):
    from nsjax.data.convert import convert_source

    pkls = sorted((shared_data / "nuscenes-mini-scenarionet").rglob("*.pkl"))
    pkls = [p for p in pkls if "summary" not in p.name and "mapping" not in p.name][:2]
    (tmp_path / "in").mkdir()
    for p in pkls:
        (tmp_path / "in" / p.name).symlink_to(p)
    convert_source("scenarionet", tmp_path / "store", input_path=tmp_path / "in", progress=False)
    precompute(str(tmp_path / "store"), tmp_path / "seq", config=CFG, progress=False, traces=False, unit_frames=20)
    rc = cli.main(
        [
            "reason",
            "precompute",
            "--store",
            str(tmp_path / "store"),
            "--out",
            str(tmp_path / "par"),
            "--workers",
            "2",
            "--no-progress",
            "--no-traces",
        ]
    )
    assert rc == 0
    assert "wrote decisions store" in capsys.readouterr().out
    a, b = load_decisions(tmp_path / "seq"), load_decisions(tmp_path / "par")
    assert len(a) > 40
    assert (a.action == b.action).all() and (a.speed == b.speed).all() and (a.tier == b.tier).all()


def test_cli_precompute_bad_arguments(tmp_path, capsys):
    assert cli.main(["reason", "precompute", "--store", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert "nsjax reason precompute" in capsys.readouterr().err
