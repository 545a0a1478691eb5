"""The sample store: ArrayRecord shards, an index by sample token, a manifest.

Layout of a store directory:
  part-00000.array_record ...  one file per conversion unit (a group of
                               scenes), one encoded record per sample
                               (`nsjax.data.schema`), time-ordered per scene.
  part-00000.json ...          the unit's sidecar: fingerprint, tokens, scene
                               tokens, counts. A unit is complete iff its
                               sidecar exists with the current fingerprint.
  index.npz                    token / scene_token (N,) in store order, the
                               unit of each sample, and `order`, the argsort
                               of tokens, for lookup by token.
  manifest.json                written last: source, version, split, schema,
                               shapes, counts. A directory without it is an
                               incomplete store and is never opened.
Every file is written under a temporary name and renamed. Conversion is
resumable (complete units are skipped) and shardable (`shard=(i, n)` does
units u with u % n == i; whichever process finds every unit complete writes
the index and the manifest). `overwrite` writes the new store beside the old
one (`.{name}.new-FINGERPRINT`, resumable) and swaps it in once complete:
the old store opens until then, whatever fails (a full disk, a bad input).
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import os
import pathlib
import re
import shutil
import time
import zipfile
from collections.abc import Callable, Sequence

import numpy as np

from nsjax import io, types, vocab
from nsjax.data import schema
from nsjax.data.scene import SceneLog, Shapes, scene_records
from nsjax.data.schema import DataError

MANIFEST_FILE = "manifest.json"
INDEX_FILE = "index.npz"
WRITER_OPTIONS = "group_size:1,zstd:1"  # one record per group: fast random access


class StoreError(DataError):
    """A store directory is missing, incomplete, or inconsistent."""


def _part(out: pathlib.Path, unit: int, ext: str) -> pathlib.Path:
    return out / f"part-{unit:05d}.{ext}"


def fingerprint(settings: dict) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _read_sidecar(path: pathlib.Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _write_unit(out: pathlib.Path, unit: int, records: list[dict], fp: str, scene_keys: list[str]) -> None:
    from array_record.python.array_record_module import ArrayRecordWriter

    final = _part(out, unit, "array_record")
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    try:
        writer = ArrayRecordWriter(str(tmp), WRITER_OPTIONS)
        for r in records:
            writer.write(schema.encode(r))
        writer.close()
        os.replace(tmp, final)
    except RuntimeError as e:  # the writer reports a failed write (a full disk) as a status, naming no file
        full = "space" in str(e).lower()
        raise OSError(
            errno.ENOSPC if full else errno.EIO,
            os.strerror(errno.ENOSPC) if full else f"cannot write ({e})",
            str(final),
        ) from e
    finally:
        if tmp.exists():
            tmp.unlink()
    io.write_json(
        _part(out, unit, "json"),
        {
            "fingerprint": fp,
            "unit": unit,
            "count": len(records),
            "scenes": scene_keys,
            "tokens": [str(r["token"]) for r in records],
            "scene_tokens": [str(r["scene_token"]) for r in records],
        },
    )


def convert(
    out_dir,
    scenes: Sequence[tuple[str, Callable[[], SceneLog]]],
    *,
    shapes: Shapes,
    source: dict,
    scenes_per_shard: int = 8,
    shard: tuple[int, int] = (0, 1),
    overwrite: bool = False,
    progress: bool = True,
    records_hook: Callable[[SceneLog, list[dict]], list[dict]] | None = None,
) -> dict | None:
    """Converts `scenes` ((key, loader) pairs, in order) into a store at `out_dir`.

    `source` describes the input (name, version, split, paths) for the
    manifest and the fingerprint. Returns the manifest once the store is
    complete, or None when other shards still have units to write.
    `records_hook(scene, records)` may rewrite a scene's records before they
    are checked and written (perception results: `nsjax.data.perception`);
    what it does must be described in `source`, which the fingerprint covers.
    """
    from tqdm.auto import tqdm

    out = pathlib.Path(out_dir)
    i_shard, n_shard = shard
    if not 0 <= i_shard < n_shard:
        raise DataError(f"shard {i_shard}/{n_shard}: index must lie in [0, {n_shard})")
    keys = [k for k, _ in scenes]
    if not keys:
        raise DataError(f"no scenes to convert from {source}")
    if len(set(keys)) != len(keys):
        raise DataError(f"duplicate scene keys in {source}")
    settings = {"source": source, "shapes": dataclasses.asdict(shapes), "scenes": keys, "schema": schema.SCHEMA_VERSION,
                "scenes_per_shard": scenes_per_shard}  # fmt: skip
    fp = fingerprint(settings)
    manifest_path = out / MANIFEST_FILE
    if manifest_path.exists():
        old = _read_sidecar(manifest_path) or {}
        if old.get("fingerprint") == fp:
            print(f"store already complete: {out} ({old.get('count')} samples)")
            return old
        if "schema" not in old or "units" not in old:
            raise StoreError(
                f"{out} is not a sample store (its {MANIFEST_FILE} has no schema and units: decisions, or "
                "another program's); choose another --out"
            )
        if not overwrite:
            was = {
                k: v
                for k, v in (old.get("source") or {}).items()
                if k in ("name", "version", "split", "dataroot", "input")
            }
            raise StoreError(f"{out} holds a different complete store ({was}, {old.get('count')} samples, other settings); "
                             "choose another --out or pass --overwrite")  # fmt: skip
        # The old store stays complete until the new one is: written beside it (resumable, shared by shards),
        # swapped in at the end.
        staging = out.parent / f".{out.name}.new-{fp}"
        manifest = convert(
            staging,
            scenes,
            shapes=shapes,
            source=source,
            scenes_per_shard=scenes_per_shard,
            shard=shard,
            progress=progress,
            records_hook=records_hook,
        )
        if manifest is None:
            return None
        _swap_in(staging, out)
        print(f"replaced the store in {out} (the old one stayed complete until the new one was)")
        return manifest
    out.mkdir(parents=True, exist_ok=True)

    units = [list(range(s, min(s + scenes_per_shard, len(keys)))) for s in range(0, len(keys), scenes_per_shard)]
    mine = [u for u in range(len(units)) if u % n_shard == i_shard]
    todo = [u for u in mine if (_read_sidecar(_part(out, u, "json")) or {}).get("fingerprint") != fp]
    if len(todo) < len(mine):
        print(f"resuming: {len(mine) - len(todo)} of {len(mine)} units already written in {out}")
    bar = tqdm(
        total=sum(len(units[u]) for u in todo), desc=f"convert {source.get('name')}", unit="scene", disable=not progress
    )
    t0 = time.perf_counter()
    for u in todo:
        records = []
        for si in units[u]:
            scene = _load_scene(scenes[si], source)
            recs = scene_records(scene, si, shapes)
            for r in records_hook(scene, recs) if records_hook is not None else recs:
                schema.check_record(r, shapes, f"{scene.source}: sample {r['token']}")
                records.append(r)
            bar.update(1)
        _write_unit(out, u, records, fp, [keys[si] for si in units[u]])
    bar.close()
    elapsed = time.perf_counter() - t0
    sidecars = [_read_sidecar(_part(out, u, "json")) for u in range(len(units))]
    if any(s is None or s.get("fingerprint") != fp for s in sidecars):
        done = sum(s is not None and s.get("fingerprint") == fp for s in sidecars)
        print(f"wrote {len(todo)} units to {out}; {done}/{len(units)} complete, waiting for other shards")
        return None
    return _finalize(out, sidecars, fp, settings, shapes, elapsed)


def _load_scene(item: tuple[str, Callable[[], SceneLog]], source: dict) -> SceneLog:
    """Runs a source's scene loader; a malformed input file (an array too short, a field of the wrong type)
    is a DataError naming the input and the scene, not an IndexError from deep in the loader."""
    key, load = item
    try:
        return load()
    except (IndexError, TypeError, KeyError, ValueError, AttributeError) as e:
        if isinstance(e, DataError):
            raise
        where = source.get("input") or source.get("dataroot") or source.get("name")
        raise DataError(f"{where}: scene {key!r}: malformed contents ({type(e).__name__}: {e})") from e


def _owned(path: pathlib.Path) -> bool:
    """Whether a file of a store directory is one this module writes (manifest, index, a unit's shard or
    sidecar, a temporary file of nsjax.io); anything else is the user's."""
    name = path.name
    if name in (MANIFEST_FILE, INDEX_FILE) or re.fullmatch(r"\..+\.tmp-\d+", name):
        return True
    m = re.fullmatch(r"part-(\d{5})\.(array_record|json)", name)
    if not m:
        return False
    info = _read_sidecar(path.with_suffix(".json"))
    return isinstance(info, dict) and info.get("unit") == int(m.group(1)) and "fingerprint" in info


def _swap_in(staging: pathlib.Path, out: pathlib.Path) -> None:
    """Replaces the store in `out` by the complete one in `staging`: the user's files of `out` move along, then
    two renames (a crash between them leaves both stores complete, `out` under a `.{name}.old-PID` name)."""
    for f in out.iterdir():
        if not _owned(f) and not (staging / f.name).exists():
            os.replace(f, staging / f.name)
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    os.rename(out, old)
    os.rename(staging, out)
    shutil.rmtree(old, ignore_errors=True)


def _remove_stale_units(out: pathlib.Path, n_units: int) -> None:
    """Units left by an earlier, larger conversion: only files this module wrote (a sidecar naming its
    unit, and that unit's shard); any other `part-*` file is the user's and stays."""
    for side in sorted(out.glob("part-*.json")):
        m = re.fullmatch(r"part-(\d{5})\.json", side.name)
        if not m or int(m.group(1)) < n_units or not _owned(side):
            continue
        _part(out, int(m.group(1)), "array_record").unlink(missing_ok=True)
        side.unlink()


def _finalize(out: pathlib.Path, sidecars: list[dict], fp: str, settings: dict, shapes: Shapes, elapsed: float) -> dict:
    tokens = np.asarray([t for s in sidecars for t in s["tokens"]], dtype=str)
    scene_tokens = np.asarray([t for s in sidecars for t in s["scene_tokens"]], dtype=str)
    unit = np.asarray([s["unit"] for s in sidecars for _ in s["tokens"]], np.int32)
    order = np.argsort(tokens, kind="stable")
    dup = tokens[order][1:] == tokens[order][:-1]
    if dup.any():
        raise StoreError(f"{out}: duplicate sample token {tokens[order][1:][dup][0]!r}")
    _remove_stale_units(out, len(sidecars))
    io.atomic_write(
        out / INDEX_FILE, lambda f: np.savez(f, token=tokens, scene_token=scene_tokens, unit=unit, order=order)
    )
    manifest = {
        "fingerprint": fp,
        "source": settings["source"],
        "schema": settings["schema"],
        "shapes": settings["shapes"],
        "count": int(len(tokens)),
        "num_scenes": len(settings["scenes"]),
        "num_units": len(sidecars),
        "units": [f"part-{s['unit']:05d}.array_record" for s in sidecars],
        "unit_counts": [s["count"] for s in sidecars],
        "vocab": {"categories": vocab.CATEGORIES, "map_kinds": vocab.MAP_KINDS, "commands": vocab.COMMANDS},
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "last_convert_seconds": round(elapsed, 3),
    }
    io.write_json(out / MANIFEST_FILE, manifest)
    print(
        f"wrote store {out}: {manifest['count']} samples from {manifest['num_scenes']} scenes in {len(sidecars)} units"
    )
    return manifest


def _open_shards(grain, files: list[pathlib.Path]):
    """The shards as one grain source; a damaged one (truncated, empty, corrupt) is a StoreError naming it."""
    try:
        return grain.sources.ArrayRecordDataSource([str(f) for f in files])
    except RuntimeError as e:
        for f in files:  # which one: open each alone
            try:
                grain.sources.ArrayRecordDataSource([str(f)])
            except RuntimeError as e1:
                raise StoreError(
                    f"{f}: damaged shard ({str(e1).strip()[:200] or 'unreadable'}); delete it and its "
                    ".json sidecar, then run data convert again (the other units are reused)"
                ) from None
        raise StoreError(f"{files[0].parent}: shards unreadable ({str(e).strip()[:200]})") from None


class RecordReader:
    """Samples built from records: what a store-like reader derives from its `record(i)` / `records(indices)`."""

    def sample(self, i: int) -> types.Sample:
        return schema.sample_from_arrays(self.record(i), i)

    def samples(self, indices) -> types.Sample:
        indices = np.asarray(indices, np.int64)
        return schema.sample_from_arrays(schema.stack(self.records(indices)), indices)

    # grain RandomAccessDataSource protocol: raw records.
    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        return self.record(i)


class SampleStore(RecordReader):
    """Read access to a complete store (random access by position or token)."""

    def __init__(self, path):
        import grain

        self.path = pathlib.Path(path)
        manifest_path = self.path / MANIFEST_FILE
        if not manifest_path.is_file():
            hint = " (conversion incomplete: run it again to resume)" if any(self.path.glob("part-*.json")) else ""
            raise StoreError(f"not a complete sample store: {manifest_path} missing{hint}")
        try:
            self.manifest = json.loads(manifest_path.read_text())
        except ValueError as e:
            raise StoreError(f"{manifest_path}: malformed JSON ({e})") from e
        if self.manifest.get("schema") != schema.SCHEMA_VERSION:
            raise StoreError(
                f"{manifest_path}: store schema {self.manifest.get('schema')} != supported {schema.SCHEMA_VERSION} "
                "(written by an older nsjax: convert it again with --overwrite)"
            )
        try:
            with np.load(self.path / INDEX_FILE, allow_pickle=False) as z:
                self.tokens, self.scene_tokens, self._order = z["token"], z["scene_token"], z["order"]
        except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as e:  # np.load's damaged-file errors
            raise StoreError(
                f"{self.path / INDEX_FILE}: unreadable index ({e}); convert the store again (its units are reused)"
            ) from e
        files = [self.path / u for u in self.manifest["units"]]
        for f in files:
            if not f.is_file():
                raise StoreError(f"{self.path}: shard {f.name} listed in the manifest is missing")
        self._source = _open_shards(grain, files)
        if len(self._source) != len(self.tokens):
            raise StoreError(f"{self.path}: shards hold {len(self._source)} records, index {len(self.tokens)}")
        self.shapes = Shapes(**self.manifest["shapes"])

    def __len__(self) -> int:
        return len(self.tokens)

    def index_of(self, tokens) -> np.ndarray:
        """Store positions of sample tokens; an unknown token raises StoreError."""
        tokens = np.atleast_1d(np.asarray(tokens, dtype=str))
        sorted_tokens = self.tokens[self._order]
        pos = np.clip(np.searchsorted(sorted_tokens, tokens), 0, len(sorted_tokens) - 1)
        bad = sorted_tokens[pos] != tokens
        if bad.any():
            raise StoreError(f"{self.path}: unknown sample token {tokens[bad][0]!r}")
        return self._order[pos]

    def record(self, i: int) -> dict[str, np.ndarray]:
        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} out of range [0, {len(self)})")
        return schema.decode(self._read(lambda: self._source[i]))

    def records(self, indices) -> list[dict[str, np.ndarray]]:
        return [schema.decode(b) for b in self._read(lambda: self._source.__getitems__([int(i) for i in indices]))]

    def _read(self, read):
        try:
            return read()
        except RuntimeError as e:  # ArrayRecord/Riegeli report damage as RuntimeError
            raise StoreError(
                f"{self.path}: a shard is damaged ({str(e).strip() or 'unreadable'}); convert the store again"
            ) from None

    def __repr__(self) -> str:
        return f"SampleStore({self.path}, {len(self)} samples, source={self.manifest['source'].get('name')})"


def open_store(path) -> SampleStore:
    """Opens a complete store written by `convert`."""
    return SampleStore(path)
