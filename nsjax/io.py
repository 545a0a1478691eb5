"""Atomic file writes: a reader sees the old file or the new one, never half of one.

Each write goes to a hidden temporary file beside the target (same
directory, so the rename stays on one file system), is flushed and
fsynced, then renamed over the target; on any failure the temporary file is
removed and the target is untouched (docs/guarantees.md).
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Callable

import numpy as np


class DuplicateKeyError(ValueError):
    """A JSON object names one key twice: `json` keeps the last value silently, which would hide the first."""

    def __init__(self, key: str):
        super().__init__(f"duplicate key {key!r}")
        self.key = key


def _unique_pairs(pairs: list) -> dict:
    out = {}
    for key, value in pairs:
        if key in out:
            raise DuplicateKeyError(key)
        out[key] = value
    return out


def loads_json(text: str | bytes):
    """`json.loads` that refuses an object with a duplicate key (`DuplicateKeyError`, a ValueError)."""
    return json.loads(text, object_pairs_hook=_unique_pairs)


def json_decoder() -> json.JSONDecoder:
    """A decoder (for `raw_decode`) that refuses duplicate keys as `loads_json` does."""
    return json.JSONDecoder(object_pairs_hook=_unique_pairs)


def atomic_write(path, write: Callable) -> pathlib.Path:
    """Calls `write(binary_file)` into a temporary file, then renames it to `path`."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        if e.filename is None:  # a failed write (a full disk) names no file: name the one being written
            raise OSError(e.errno, e.strerror or str(e), str(path)) from e
        raise
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_bytes(path, data: bytes) -> pathlib.Path:
    return atomic_write(path, lambda f: f.write(data))


def write_text(path, text: str) -> pathlib.Path:
    return write_bytes(path, text.encode())


def write_json(path, obj, *, indent: int | None = 1, **dumps_kwargs) -> pathlib.Path:
    """`obj` as JSON; `indent=None` writes it compactly."""
    seps = None if indent is not None else (",", ":")
    return write_text(path, json.dumps(obj, indent=indent, separators=seps, **dumps_kwargs))


def savez(path, **arrays) -> pathlib.Path:
    """`np.savez` of `arrays` (uncompressed) at exactly `path`."""
    return atomic_write(path, lambda f: np.savez(f, **arrays))


def replace_section(text: str, begin: str, end: str, block: str) -> str | None:
    """`text` with everything from the `begin` marker to the `end` marker (both kept) replaced by `block`.

    `block` is the content between the markers. None when the markers are
    missing or out of order, so the caller decides what a file without them
    gets (an appended section, a template, an error).
    """
    i = text.find(begin)
    j = text.find(end, i + len(begin)) if i >= 0 else -1
    if i < 0 or j < 0:
        return None
    return text[:i] + begin + "\n" + block.strip("\n") + "\n" + end + text[j + len(end) :]


def write_section(path, begin: str, end: str, block: str) -> pathlib.Path:
    """Rewrites the section between `begin` and `end` of the file at `path` (a generated table of a
    hand-written document such as RESULTS.md), atomically; appends the section when the file has no
    such markers, and creates the file when it does not exist."""
    path = pathlib.Path(path)
    text = path.read_text() if path.is_file() else ""
    new = replace_section(text, begin, end, block)
    if new is None:
        new = (
            text.rstrip("\n") + ("\n\n" if text.strip() else "") + begin + "\n" + block.strip("\n") + "\n" + end + "\n"
        )
    return write_text(path, new)
