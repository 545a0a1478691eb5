"""Defaults of training (config key `train`)."""

from __future__ import annotations

import ml_collections


def get_section() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.batch_size = 32  # global batch, split evenly over the devices of the mesh
    c.num_steps = 3000
    # optax AdamW with linear warm-up then cosine decay to end_lr_factor * peak.
    c.learning_rate = 5e-4  # peak
    c.warmup_steps = 150
    c.end_lr_factor = 0.05
    c.weight_decay = 1e-4
    c.b1 = 0.9
    c.b2 = 0.999
    c.grad_clip_norm = 1.0  # global L2 norm clip
    c.log_every = 50  # steps between host pulls of metrics (and the NaN check)
    c.checkpoint_every = 500
    c.keep_checkpoints = 2
    # Stage 2 of the paper: start from a stage-1 checkpoint directory ("" = scratch).
    c.init_from = ""
    # Tiny data sets may lack a command's futures: True clusters all commands' futures for it.
    c.allow_pooled_anchors = False
    # Fraction of each batch mirrored left-right (y -> -y, left <-> right; `nsjax.data.augment`), drawn per step.
    c.mirror_probability = 0.0
    c.num_devices = 0  # 0: every local device; otherwise the first N
    # Each batch is cut to the agents / polylines / map points it really holds, rounded up to one of this many
    # sizes per axis (`nsjax.data.packing`: same loss, less padding encoded; at most buckets^3 compiles).
    # 0 (default): the store's padded shapes. Opt-in because dropout draws its masks over the packed shapes,
    # so a packed run is not the padded run's twin, and multi-process runs cannot pack (every process must
    # trace one shape): with packing on, N processes would no longer train exactly as one. On the default
    # synthetic data batches reach the caps and packing changes nothing; `pack_rows` below cuts the padding
    # without changing shapes.
    c.pack_buckets = 0
    # The encoder's per-token work (norms, projections, feed-forward, vertex MLP) runs on the batch's valid scene
    # tokens and polylines only, packed into rows (`nsjax.model._rows`, one capacity per run from the store):
    # the padded run's loss, gradients and dropout masks up to float rounding (rounding alone makes a long run
    # drift from the padded one as a reseeded run would). Multi-process runs do not pack. False: every padded token.
    c.pack_rows = True
    # Multi-host (docs/multihost.md): when set (here or by NSJAX_COORDINATOR_ADDRESS, NSJAX_NUM_PROCESSES,
    # NSJAX_PROCESS_ID), jax.distributed.initialize joins the processes; "auto": JAX's cluster detection.
    c.coordinator_address = ""
    c.num_processes = 1
    c.process_id = 0
    c.peer_timeout_s = 60  # s: a peer that has not joined, or stopped answering, this long ends the run
    c.prepare_timeout_s = 3600  # s: how long the other processes wait for process 0 to prepare the inputs
    return c
