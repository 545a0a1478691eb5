"""The decisions store: one arbitrated decision per sample token.

Layout of a decisions directory:
  decisions.npz   token (N,) str, action / speed / tier (N,) int32 codes of
                  `nsjax.vocab`, sorted by token for binary search.
  manifest.json   what produced it (extractor, source store, counts).
  traces.jsonl    optional, one reasoning trace per line (written by precompute).
Writes are atomic: files are written under a temporary name and renamed, so a
reader never sees a half-written store.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import zipfile

import numpy as np

from nsjax import io, vocab
from nsjax.errors import UserError

DECISIONS_FILE = "decisions.npz"
MANIFEST_FILE = "manifest.json"


class DecisionStoreError(UserError, ValueError):
    """A decisions store is missing, malformed, or lacks a requested token."""


def write_decisions(out_dir, tokens, action, speed, tier, manifest: dict | None = None) -> pathlib.Path:
    """Writes a decisions store; returns the path of decisions.npz."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tokens = np.asarray(tokens, dtype=str)
    arrays = {k: np.asarray(v, dtype=np.int32) for k, v in (("action", action), ("speed", speed), ("tier", tier))}
    for k, v in arrays.items():
        if v.shape != tokens.shape:
            raise DecisionStoreError(f"{k} has shape {v.shape}, tokens {tokens.shape}")
    for k, table in (("action", vocab.ACTIONS), ("speed", vocab.SPEEDS), ("tier", vocab.RULE_TYPES)):
        bad = (arrays[k] < 0) | (arrays[k] >= len(table))
        if bad.any():
            raise DecisionStoreError(f"{k} code {arrays[k][bad][0]} out of range for token {tokens[bad][0]!r}")
    if len(np.unique(tokens)) != len(tokens):
        raise DecisionStoreError("duplicate sample tokens in decisions")
    order = np.argsort(tokens)
    path = out_dir / DECISIONS_FILE
    io.atomic_write(path, lambda f: np.savez(f, token=tokens[order], **{k: v[order] for k, v in arrays.items()}))
    info = {
        "count": int(len(tokens)),
        "vocab": {"actions": vocab.ACTIONS, "speeds": vocab.SPEEDS, "rule_types": vocab.RULE_TYPES},
    }
    info.update(manifest or {})
    io.write_text(out_dir / MANIFEST_FILE, json.dumps(info, indent=2))
    return path


@dataclasses.dataclass(frozen=True)
class DecisionTable:
    """Decisions by token. Arrays (N,), sorted by token."""

    tokens: np.ndarray
    action: np.ndarray
    speed: np.ndarray
    tier: np.ndarray

    def __len__(self) -> int:
        return len(self.tokens)

    def lookup(self, tokens) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(action, speed, tier, found) for each token; missing tokens get found=False and zeros."""
        tokens = np.asarray(tokens, dtype=str)
        pos = np.searchsorted(self.tokens, tokens)
        pos_c = np.minimum(pos, max(len(self.tokens) - 1, 0))
        found = (
            (len(self.tokens) > 0) & (self.tokens[pos_c] == tokens)
            if len(self.tokens)
            else np.zeros(tokens.shape, bool)
        )
        pick = lambda a: np.where(found, a[pos_c], 0).astype(np.int32) if len(a) else np.zeros(tokens.shape, np.int32)
        return pick(self.action), pick(self.speed), pick(self.tier), found


def load_decisions(store_dir) -> DecisionTable:
    """Reads a decisions store written by `write_decisions`."""
    path = pathlib.Path(store_dir) / DECISIONS_FILE
    if not path.is_file():
        raise DecisionStoreError(f"decisions store not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            table = DecisionTable(tokens=z["token"], action=z["action"], speed=z["speed"], tier=z["tier"])
    except (KeyError, ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
        raise DecisionStoreError(f"{path}: malformed decisions store ({e})") from e
    return table


def check_decided_on(decisions_dir, store) -> None:
    """DecisionStoreError unless the decisions in `decisions_dir` were precomputed on `store` (the store
    fingerprint in their manifest against the store's; tokens alone can coincide across stores: 162 of the
    404 mini tokens are in the ego validation split). Decisions written before the fingerprint was recorded
    pass unchecked."""
    path = pathlib.Path(decisions_dir) / MANIFEST_FILE
    try:
        decided = json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError) as e:
        raise DecisionStoreError(f"{path}: unreadable decisions manifest ({e})") from None
    want, have = decided.get("store_fingerprint"), (getattr(store, "manifest", None) or {}).get("fingerprint")
    if want is not None and have is not None and want != have:
        raise DecisionStoreError(
            f"{decisions_dir}: decided on another store ({decided.get('source_store') or 'unnamed'}, "
            f"fingerprint {want}), not {getattr(store, 'path', 'this store')} ({have}); run nsjax "
            "reason precompute for this store"
        )


def decided_on(decisions_dir, store) -> bool:
    """Whether `decisions_dir` holds finished decisions precomputed on `store` (`check_decided_on`): False where
    they are absent or were made on another store, such as the one a regenerated dataset replaced."""
    if not (pathlib.Path(decisions_dir) / DECISIONS_FILE).is_file():
        return False
    try:
        check_decided_on(decisions_dir, store)
    except DecisionStoreError:
        return False
    return True


def read_traces(decisions_dir) -> dict[str, dict] | None:
    """token -> trace of `decisions_dir/traces.jsonl` (None when there is none); a bad line is an error naming it."""
    path = pathlib.Path(decisions_dir) / "traces.jsonl"
    if not path.is_file():
        return None
    out = {}
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            try:
                row = json.loads(line)
                out[row["token"]] = row["trace"]
            except (ValueError, KeyError, TypeError) as e:
                raise DecisionStoreError(f"{path}:{lineno}: not a trace line ({e})") from None
    return out
