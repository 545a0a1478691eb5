"""Decisions for every sample of a store: resumable, shardable, parallel.

Layout of the output directory:
  decisions.npz, manifest.json   the decisions store (`nsjax.data.decisions`), written last
  traces.jsonl                    one {"token", "action", "speed", "tier", "trace"} per sample
  units-<fp>/unit-00007.npz/.jsonl  finished work units (a group of whole scenes), the
                                  resume points; <fp> fingerprints everything that
                                  changes a decision (config, extractor, K, store)
  cache/ab/<sha256>.json          extractor output keyed by sample token + prompt hash + model
Units are whole scenes so that the dual-rate mode (`llm_every` = K: rules
refreshed on every K-th frame of a scene, Clingo on every frame) sees each
scene from its start. `shard=(i, n)` does the units u with u % n == i;
whichever process finds every unit done merges them into the store.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import time

import ml_collections
import numpy as np

from nsjax import io, vocab
from nsjax.data import decisions as dstore, perception as perception_lib
from nsjax.data.store import open_store
from nsjax.errors import UserError
from nsjax.reasoning.api import Reasoner
from nsjax.reasoning.config import get_section
from nsjax.reasoning.extractors.base import Extraction
from nsjax.reasoning.scene import scene_from_sample

UNIT_FRAMES = 512  # samples per work unit (whole scenes are never split)


class PrecomputeError(UserError, ValueError):
    """Bad arguments or an inconsistent output directory."""


def plan_units(scene_tokens, unit_frames: int = UNIT_FRAMES) -> list[tuple[int, int]]:
    """(start, stop) store ranges of the work units; a scene (a run of equal scene tokens) is never split."""
    st = np.asarray(scene_tokens)
    if len(st) == 0:
        return []
    starts = np.flatnonzero(np.r_[True, st[1:] != st[:-1]])
    bounds = list(starts) + [len(st)]
    units, u0 = [], 0
    for b in bounds[1:]:
        if b - u0 >= unit_frames or b == len(st):
            units.append((int(u0), int(b)))
            u0 = b
    return units


class ExtractionCache:
    """Content-addressed extractor output: key = sha256(sample token, prompt hash, model).

    `perception_id` (a perceived store's) joins the token: perceived agents change
    a token's facts, so their answers are cached apart from the ground truth's.
    """

    def __init__(self, root, perception_id: str | None = None):
        self.root = pathlib.Path(root)
        self.perception_id = perception_id
        self.hits = self.misses = 0

    @staticmethod
    def key(token: str, prompt_hash: str, model: str) -> str:
        return hashlib.sha256(json.dumps([token, prompt_hash, model]).encode()).hexdigest()

    def _path(self, key: str) -> pathlib.Path:
        return self.root / key[:2] / f"{key}.json"

    def get(self, key: str) -> Extraction | None:
        try:
            d = json.loads(self._path(key).read_text())
            ex = Extraction(
                rules=list(d["rules"]),
                source=d["source"],
                fallback=d.get("fallback"),
                elapsed_ms=float(d.get("elapsed_ms", 0.0)),
                meta=dict(d.get("meta", {}), cached=True),
            )
        except (OSError, ValueError, KeyError, TypeError):
            self.misses += 1
            return None
        self.hits += 1
        return ex

    def put(self, key: str, ex: Extraction) -> None:
        if ex.fallback:  # a failed LLM call is not the LLM's answer: retry it next time
            return
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        io.write_text(
            path,
            json.dumps(
                {
                    "rules": ex.rules,
                    "source": ex.source,
                    "fallback": ex.fallback,
                    "elapsed_ms": ex.elapsed_ms,
                    "meta": ex.meta,
                },
                default=str,
            ),
        )


@dataclasses.dataclass
class Settings:
    extractor: str = "template"
    llm_every: int = 1
    traces: bool = True
    cache: bool | None = None  # None: on for every extractor except template

    def use_cache(self) -> bool:
        return self.cache if self.cache is not None else self.extractor != "template"


def _fingerprint(store, settings: Settings, config) -> str:
    info = {
        "store": str(getattr(store, "path", "")),
        "perception": getattr(store, "perception_id", None),
        "count": len(store),
        "first": str(store.tokens[0]) if len(store) else "",
        "last": str(store.tokens[-1]) if len(store) else "",
        "extractor": settings.extractor,
        "llm_every": settings.llm_every,
        "traces": settings.traces,
        "config": config.to_json_best_effort(sort_keys=True),
    }
    return hashlib.sha256(json.dumps(info, sort_keys=True).encode()).hexdigest()[:16]


def _extract_cached(reasoner, cache, scene, facts, token):
    ex_obj = reasoner.extractor
    if cache is None or ex_obj is None:
        return reasoner.extract(scene, facts)
    key = cache.key(
        f"{token}|{cache.perception_id}" if cache.perception_id else token,
        str(getattr(ex_obj, "prompt_hash", "")),
        str(getattr(ex_obj, "model", getattr(ex_obj, "name", ""))),
    )
    hit = cache.get(key)
    if hit is not None:
        return hit
    ex = reasoner.extract(scene, facts)
    cache.put(key, ex)
    return ex


def run_unit(store, reasoner, start: int, stop: int, settings: Settings, cache, on_frame=None):
    """Decides samples [start, stop): arrays (action, speed, tier) int32, (n,) bool whether each frame fell back
    from its extractor, and trace lines."""
    n = stop - start
    codes = np.zeros((3, n), np.int32)
    fell_back = np.zeros(n, bool)  # the frame's rules came from the fallback extractor (the LLM failed)
    lines = []
    extraction, last_scene, frame_in_scene = None, None, 0
    k = max(1, int(settings.llm_every))
    # The raw record skips building the Sample dataclass (the hot path); views without one give samples.
    read = store.record if hasattr(store, "record") else store.sample
    for j, i in enumerate(range(start, stop)):
        token = str(store.tokens[i])
        scene_token = str(store.scene_tokens[i])
        frame_in_scene = frame_in_scene + 1 if scene_token == last_scene else 0
        last_scene = scene_token
        scene = scene_from_sample(read(i))
        _, facts, encode_ms = reasoner.encode(scene, validated=True)
        refresh = frame_in_scene % k == 0 or extraction is None
        if refresh:
            extraction = _extract_cached(reasoner, cache, scene, facts, token)
        d = reasoner.decide(
            scene,
            validated=True,
            extraction=extraction,
            use_extractor=False,
            trace_facts=settings.traces,
            facts=facts,
            encode_ms=encode_ms,
        )
        d.trace["rules_refreshed"] = bool(refresh)
        codes[:, j] = d.codes
        fell_back[j] = extraction is not None and extraction.fallback is not None
        if settings.traces:
            lines.append(
                json.dumps(
                    {"token": token, "action": d.action, "speed": d.speed, "tier": d.tier, "trace": d.trace},
                    separators=(",", ":"),
                )
            )
        if on_frame is not None:
            on_frame()
    return codes, fell_back, lines


def _unit_paths(units_dir: pathlib.Path, u: int):
    return units_dir / f"unit-{u:05d}.npz", units_dir / f"unit-{u:05d}.jsonl"


def _do_unit(store, reasoner, units_dir, u, start, stop, settings, cache, on_frame=None):
    codes, fell_back, lines = run_unit(store, reasoner, start, stop, settings, cache, on_frame)
    npz, jsonl = _unit_paths(units_dir, u)
    if settings.traces:
        io.write_text(jsonl, "".join(line + "\n" for line in lines))
    io.savez(
        npz,
        token=np.asarray(store.tokens[start:stop], dtype=str),
        action=codes[0],
        speed=codes[1],
        tier=codes[2],
        fallback=fell_back,
    )


# --- worker processes (each opens the store and builds its own engine) ---
_W: dict = {}


def _worker_init(store_path, perception_file, score_threshold, config_json, settings, units_dir, cache_dir):
    config = ml_collections.ConfigDict(json.loads(config_json))
    store = perception_lib.perceived(open_store(store_path), perception_file, score_threshold)
    _W.update(
        store=store,
        reasoner=Reasoner(config, settings.extractor),
        settings=settings,
        units_dir=pathlib.Path(units_dir),
        cache=_cache(cache_dir, store) if settings.use_cache() else None,
    )


def _cache(cache_dir, store) -> ExtractionCache:
    return ExtractionCache(cache_dir, perception_id=getattr(store, "perception_id", None))


def _worker_unit(job):
    u, start, stop = job
    _do_unit(_W["store"], _W["reasoner"], _W["units_dir"], u, start, stop, _W["settings"], _W["cache"])
    return u, stop - start


def precompute(
    store,
    out_dir,
    *,
    config=None,
    extractor: str = "template",
    llm_every: int | None = None,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    traces: bool = True,
    cache: bool | None = None,
    progress: bool = True,
    unit_frames: int = UNIT_FRAMES,
    overwrite: bool = False,
    perception=None,
    score_threshold: float = 0.0,
) -> dict | None:
    """Decides every sample of `store` (a path or an open store) into `out_dir`.

    `perception`: a nuScenes detection / tracking results file whose boxes
    are the agents decided on (`nsjax.data.perception.PerceivedStore`; boxes
    scoring below `score_threshold` are dropped); the decisions manifest
    records it.

    Returns the decisions manifest once the store is complete, or None while
    other shards still have units to do. Decisions of another store or other
    settings already in `out_dir` are replaced only with `overwrite`; a sample
    store there is never touched.
    """
    from tqdm.auto import tqdm

    config = config if config is not None else get_section()
    if pathlib.Path(out_dir).exists() and not pathlib.Path(out_dir).is_dir():  # before opening the store
        raise PrecomputeError(f"--out {out_dir} is a file, not a directory")
    if isinstance(store, (str, os.PathLike)):
        store = open_store(store)
    store = perception_lib.perceived(store, perception, score_threshold)
    i_shard, n_shard = shard
    if not (n_shard >= 1 and 0 <= i_shard < n_shard):
        raise PrecomputeError(f"shard {i_shard}/{n_shard}: need 0 <= I < N")
    if workers < 1:
        raise PrecomputeError(f"workers must be >= 1, got {workers}")
    settings = Settings(
        extractor=extractor,
        llm_every=int(llm_every if llm_every is not None else config.llm_every),
        traces=traces,
        cache=cache,
    )
    if settings.llm_every < 1:
        raise PrecomputeError(f"llm_every must be >= 1, got {settings.llm_every}")
    out = pathlib.Path(out_dir)
    fp = _fingerprint(store, settings, config)
    _check_out(out, fp, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    units_dir = out / f"units-{fp}"
    units_dir.mkdir(exist_ok=True)
    cache_dir = out / "cache"
    units = plan_units(store.scene_tokens, unit_frames)
    mine = [u for u in range(len(units)) if u % n_shard == i_shard]
    todo = [u for u in mine if not _unit_paths(units_dir, u)[0].is_file()]
    if len(todo) < len(mine):
        print(f"resuming: {len(mine) - len(todo)} of {len(mine)} units already done in {units_dir}")
    total = sum(units[u][1] - units[u][0] for u in todo)
    t0 = time.perf_counter()
    bar = tqdm(total=total, desc=f"reason precompute ({extractor})", unit="frame", disable=not progress)
    if todo and workers == 1:
        reasoner = Reasoner(config, extractor)
        c = _cache(cache_dir, store) if settings.use_cache() else None
        for u in todo:
            _do_unit(store, reasoner, units_dir, u, *units[u], settings, c, on_frame=lambda: bar.update(1))
    elif todo:
        import multiprocessing as mp

        if not hasattr(store, "path"):
            raise PrecomputeError("workers > 1 needs a store opened from a path")
        # spawn, not fork: forked workers deadlock on locks the parent's store readers / JAX hold.
        ctx = mp.get_context("spawn")
        perception_file = None if perception is None else str(pathlib.Path(perception).resolve())
        args = (
            str(store.path),
            perception_file,
            score_threshold,
            config.to_json(),
            settings,
            str(units_dir),
            str(cache_dir),
        )
        with ctx.Pool(workers, initializer=_worker_init, initargs=args) as pool:
            for _, n in pool.imap_unordered(_worker_unit, [(u, *units[u]) for u in todo]):
                bar.update(n)
    bar.close()
    elapsed = time.perf_counter() - t0
    if todo:
        print(f"decided {total} frames in {elapsed:.1f} s ({total / max(elapsed, 1e-9):.0f} frames/s) -> {units_dir}")
    done = [u for u in range(len(units)) if _unit_paths(units_dir, u)[0].is_file()]
    if len(done) < len(units):
        print(f"{len(done)}/{len(units)} units complete in {units_dir}; waiting for other shards")
        return None
    return _merge(out, units_dir, len(units), store, settings, fp, elapsed, total)


def _check_out(out: pathlib.Path, fp: str, overwrite: bool) -> None:
    """PrecomputeError unless `out` is new, holds these very decisions, or may be replaced (`overwrite`)."""
    path = out / dstore.MANIFEST_FILE
    if not path.is_file():
        return
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        old = {}
    if isinstance(old, dict) and "schema" in old and "units" in old:
        raise PrecomputeError(
            f"--out {out} is a sample store (its {path.name}); decisions go in a directory of their own"
        )
    if not isinstance(old, dict) or old.get("fingerprint") == fp or overwrite:
        return
    raise PrecomputeError(
        f"--out {out} holds other decisions ({old.get('count')} samples from "
        f"{old.get('source_store') or 'another store'}, extractor {old.get('extractor')}, other "
        "settings); choose another --out or pass --overwrite"
    )


def _merge(out, units_dir, n_units, store, settings, fp, elapsed, frames) -> dict:
    parts = []
    for u in range(n_units):
        npz, _ = _unit_paths(units_dir, u)
        with np.load(npz, allow_pickle=False) as z:
            parts.append({k: z[k] for k in ("token", "action", "speed", "tier")})
            parts[-1]["fallback"] = z["fallback"] if "fallback" in z.files else np.zeros(len(z["token"]), bool)
    cat = {
        k: np.concatenate([p[k] for p in parts]) if parts else np.zeros(0)
        for k in ("token", "action", "speed", "tier", "fallback")
    }
    n_fallback = int(np.count_nonzero(cat["fallback"]))
    share = n_fallback / max(len(cat["token"]), 1)
    if settings.traces:
        io.atomic_write(
            out / "traces.jsonl", lambda f: [f.write(_unit_paths(units_dir, u)[1].read_bytes()) for u in range(n_units)]
        )
    counts = {
        name: {vocab.name(kind, int(c)): int(n) for c, n in zip(*np.unique(cat[key], return_counts=True))}
        for name, kind, key in (
            ("actions", "action", "action"),
            ("speeds", "speed", "speed"),
            ("tiers", "rule_type", "tier"),
        )
    }
    manifest = {
        "extractor": settings.extractor,
        "llm_every": settings.llm_every,
        "source_store": str(getattr(store, "path", "")),
        "store_fingerprint": (getattr(store, "manifest", None) or {}).get("fingerprint"),
        "perception": store.manifest.get("perception") if isinstance(store, perception_lib.PerceivedStore) else None,
        "fingerprint": fp,
        "traces": "traces.jsonl" if settings.traces else None,
        "counts": counts,
        "last_run_seconds": round(elapsed, 3),
        "last_run_frames": frames,
        # frames whose extractor failed and whose rules are the fallback extractor's: `extractor` names
        # what was asked, this says how often it answered
        "fallback_frames": n_fallback,
        "fallback_share": round(share, 4),
    }
    path = dstore.write_decisions(out, cat["token"], cat["action"], cat["speed"], cat["tier"], manifest=manifest)
    print(
        f"wrote decisions store {path} ({len(cat['token'])} samples)"
        + (f" and traces {out / 'traces.jsonl'}" if settings.traces else "")
        + (
            f"; {n_fallback} frames ({share:.1%}) fell back from {settings.extractor} to the fallback extractor"
            if n_fallback
            else ""
        )
    )
    return json.loads((out / dstore.MANIFEST_FILE).read_text())
