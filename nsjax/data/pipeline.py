"""grain input pipelines over a sample store.

    ds = make_dataset(store_dir, decisions_dir=..., batch_size=32, seed=0)
    it = iter(ds)              # a grain DatasetIterator
    batch = next(it)           # Batch(sample=Sample, decision=Decision), numpy leaves

The dataset is a `grain.MapDataset`: store positions, shuffled with `seed`
(a fresh permutation each epoch when repeating), read from the ArrayRecord
shards, batched with fixed shapes (`drop_remainder=True` keeps every batch
at `batch_size`), and joined with precomputed decisions by sample token.
A token missing from the decisions store raises `MissingDecisionError`
unless `allow_missing_decisions=True`, in which case its Decision has
valid=False and zero codes. Without `decisions_dir` every Decision is
invalid.

Checkpointing the input position with the model (orbax):
    import grain, orbax.checkpoint as ocp
    mngr = ocp.CheckpointManager(dir, item_names=("state", "data"))
    mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                             data=grain.checkpoint.CheckpointSave(it)))
    mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(state),
                                               data=grain.checkpoint.CheckpointRestore(it)))
`it.get_state()` / `it.set_state(state)` give the same state as a dict.
"""

from __future__ import annotations

import numpy as np
from flax import struct

from nsjax import types
from nsjax.data import schema
from nsjax.data.decisions import load_decisions
from nsjax.data.schema import DataError
from nsjax.data.store import open_store


class MissingDecisionError(DataError):
    """A sample token has no precomputed decision and defaults are not allowed."""


@struct.dataclass
class Batch:
    """One training batch (numpy leaves, leading dim B).

    Attributes:
      sample: Sample (B, ...); `sample.index` is the store position, so
        `store.tokens[sample.index]` recovers the sample tokens.
      decision: Decision (B,); valid False where no decision was found.
      capacity: static (not a leaf): when set, the encoder packs the batch's valid
        tokens into this many rows per group (`nsjax.data.packing.row_capacity`).
    """

    sample: types.Sample
    decision: types.Decision
    capacity: types.RowCapacity | None = struct.field(pytree_node=False, default=None)


class _Join:
    """Batch of records -> Batch, joining decisions by token (picklable for grain workers)."""

    def __init__(self, table, allow_missing: bool, decisions_dir):
        self.table, self.allow_missing, self.decisions_dir = table, allow_missing, decisions_dir

    def __call__(self, records: list[dict]) -> Batch:
        arrays = schema.stack(records)
        tokens = arrays.pop("token")
        index = arrays.pop("_index")
        n = len(tokens)
        if self.table is None:
            action = speed = tier = np.zeros(n, np.int32)
            found = np.zeros(n, bool)
        else:
            action, speed, tier, found = self.table.lookup(tokens)
            if not self.allow_missing and not found.all():
                missing = tokens[~found]
                raise MissingDecisionError(
                    f"{self.decisions_dir}: no decision for sample token {str(missing[0])!r} "
                    f"({len(missing)} of {n} in this batch); precompute decisions or set allow_missing_decisions"
                )
        decision = types.Decision(action=action, speed=speed, tier=tier, valid=found)
        return Batch(sample=schema.sample_from_arrays(arrays, index), decision=decision)


class _ReadRows:
    """A global batch of store positions -> this process's records (rows [p*n/c, (p+1)*n/c))."""

    def __init__(self, store, process_index: int, process_count: int):
        self.store, self.process_index, self.process_count = store, process_index, process_count

    def __call__(self, positions) -> list[dict]:
        positions = np.asarray(positions)
        n = len(positions) // self.process_count
        records = []
        for i in positions[self.process_index * n : (self.process_index + 1) * n]:
            r = self.store.record(int(i))
            r["_index"] = np.asarray(i, np.int32)
            records.append(r)
        return records


def make_dataset(store_dir, *, decisions_dir=None, batch_size: int, seed: int, shuffle: bool = True, repeat: bool = True,
                 allow_missing_decisions: bool = False, drop_remainder: bool = True, process_index: int = 0,
                 process_count: int = 1):  # fmt: skip
    """A grain MapDataset of `Batch`es over the store at `store_dir` (see the module docstring).

    `batch_size` is the global batch. With `process_count` > 1 every process
    draws the same global batches (same `seed`) and reads only its own
    contiguous `batch_size / process_count` rows of each, so N processes
    together see exactly the batches one process would.
    """
    import grain

    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if not 0 <= process_index < process_count or batch_size % process_count:
        raise ValueError(
            f"batch_size {batch_size} must split evenly over {process_count} processes (process_index {process_index})"
        )
    if process_count > 1 and not drop_remainder:
        raise ValueError("a batch split over processes needs drop_remainder=True (equal rows per process)")
    store = open_store(store_dir)
    if len(store) < batch_size and drop_remainder:
        raise DataError(f"{store_dir}: {len(store)} samples < batch_size {batch_size} with drop_remainder")
    table = load_decisions(decisions_dir) if decisions_dir is not None else None
    ds = grain.MapDataset.range(len(store))
    if shuffle:
        ds = ds.shuffle(seed=seed)
    ds = ds.batch(batch_size, drop_remainder=drop_remainder)  # positions of one global batch
    ds = ds.map(_ReadRows(store, process_index, process_count))
    ds = ds.map(_Join(table, allow_missing_decisions, decisions_dir))
    if repeat:
        ds = ds.repeat()
    return ds
