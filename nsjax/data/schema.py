"""The flat sample record, its byte encoding, and the mapping to `nsjax.types.Sample`.

A record is a dict of numpy arrays keyed by the dotted path of the Sample
field ("future.xy", "agents.boxes.center", ...) plus four strings: "token",
"scene_token", "prev_token", "next_token" ("" at a scene's ends). The Sample
field `index` is not stored: the store fills it with the record's position.

Encoding (no pickle): 8-byte little-endian header length, a JSON header
[[key, dtype, shape, offset, nbytes], ...], then the raw C-order bytes.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import struct as _struct
import typing

import numpy as np

from nsjax import types
from nsjax.errors import UserError

STRING_KEYS = ("token", "scene_token", "prev_token", "next_token")
SCHEMA_VERSION = 2  # 2: ego_history.time / future.time (real timestamps)


class DataError(UserError, ValueError):
    """Bad input or a bad store; the message names the file, sample or field at fault."""


def encode(record: dict[str, np.ndarray]) -> bytes:
    header, chunks, offset = [], [], 0
    for key in sorted(record):
        arr = np.asarray(record[key], order="C")  # ascontiguousarray would make 0-d arrays 1-d
        data = arr.tobytes()
        header.append([key, arr.dtype.str, list(arr.shape), offset, len(data)])
        chunks.append(data)
        offset += len(data)
    head = json.dumps(header, separators=(",", ":")).encode()
    return _struct.pack("<Q", len(head)) + head + b"".join(chunks)


@functools.lru_cache(maxsize=256)
def _parse_header(head: bytes) -> tuple:
    # Records of one store share a header (same keys, dtypes, shapes), so it is parsed once.
    return tuple(
        (k, np.dtype(dt), int(np.prod(shape, dtype=np.int64)), tuple(shape), off)
        for k, dt, shape, off, _ in json.loads(head)
    )


def decode(blob: bytes) -> dict[str, np.ndarray]:
    (n,) = _struct.unpack_from("<Q", blob, 0)
    base = 8 + n
    return {
        key: np.frombuffer(blob, dtype=dtype, count=count, offset=base + offset).reshape(shape)
        for key, dtype, count, shape, offset in _parse_header(bytes(blob[8:base]))
    }


def _leaf_paths(cls, prefix: str = "") -> list[tuple[str, tuple[str, ...]]]:
    """(dotted key, field path) of every array leaf of a struct dataclass type."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(t):
            out += [(k, (f.name,) + p) for k, p in _leaf_paths(t, key + ".")]
        else:
            out.append((key, (f.name,)))
    return out


SAMPLE_KEYS: tuple[str, ...] = tuple(k for k, _ in _leaf_paths(types.Sample))
ARRAY_KEYS: tuple[str, ...] = tuple(k for k in SAMPLE_KEYS if k != "index")


@functools.cache
def _field_types(cls) -> tuple[tuple[str, type], ...]:
    # typing.get_type_hints costs ~0.25 ms a call: resolved once per class, not per sample.
    hints = typing.get_type_hints(cls)
    return tuple((f.name, hints[f.name]) for f in dataclasses.fields(cls))


def _build(cls, values: dict[str, np.ndarray], prefix: str = ""):
    kwargs = {}
    for name, t in _field_types(cls):
        key = f"{prefix}{name}"
        kwargs[name] = _build(t, values, key + ".") if dataclasses.is_dataclass(t) else values[key]
    return cls(**kwargs)


def sample_from_arrays(arrays: dict[str, np.ndarray], index) -> types.Sample:
    """A Sample from record arrays (batched or not) and its store position(s)."""
    missing = [k for k in ARRAY_KEYS if k not in arrays]
    if missing:
        raise DataError(f"record lacks fields {missing}")
    values = dict(arrays)
    values["index"] = np.asarray(index, np.int32)
    return _build(types.Sample, values)


def stack(records: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stacks records key by key (leading dim len(records))."""
    return {k: np.stack([r[k] for r in records]) for k in records[0]}


def expected_shapes(shapes) -> dict[str, tuple[int, ...]]:
    """Unbatched shape of every record array for `scene.Shapes`-like sizes."""
    T, H, A, G = shapes.num_future, shapes.num_history, shapes.max_agents, shapes.max_gt_boxes
    P, V = shapes.max_polylines, shapes.points_per_polyline
    return {
        "scene_index": (), "frame_index": (), "timestamp": (), "ego_pose": (3,),
        "ego_history.xy": (H, 2), "ego_history.yaw": (H,), "ego_history.valid": (H,), "ego_history.time": (H,),
        "ego_state.speed": (), "ego_state.acceleration": (), "ego_state.yaw_rate": (), "ego_state.valid": (),
        "future.xy": (T, 2), "future.yaw": (T,), "future.valid": (T,), "future.time": (T,), "command": (),
        "agents.boxes.center": (A, 2), "agents.boxes.size": (A, 2), "agents.boxes.yaw": (A,), "agents.boxes.valid": (A,),
        "agents.velocity": (A, 2), "agents.category": (A,), "agents.valid": (A,),
        "future_boxes.center": (T, G, 2), "future_boxes.size": (T, G, 2), "future_boxes.yaw": (T, G), "future_boxes.valid": (T, G),
        "map.points": (P, V, 2), "map.kind": (P,), "map.valid": (P, V),
    }  # fmt: skip


def check_record(record: dict[str, np.ndarray], shapes, where: str) -> None:
    """Raises DataError naming `where` and the field if a record is malformed or non-finite."""
    for key, shape in expected_shapes(shapes).items():
        if key not in record:
            raise DataError(f"{where}: record lacks field {key!r}")
        arr = record[key]
        if tuple(arr.shape) != shape:
            raise DataError(f"{where}: field {key!r} has shape {tuple(arr.shape)}, expected {shape}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise DataError(f"{where}: field {key!r} has non-finite values")
    for key in STRING_KEYS:
        if key not in record:
            raise DataError(f"{where}: record lacks field {key!r}")
