"""The planning-metrics row of `make bench`, from `bench_metrics` (inputs) and the shapely reference.

`evaluate_planning` on N = 6,019 real val GT futures, T = 6, A = 64
synthetic boxes per step, against `tests/metrics_reference.reference_evaluate`
(a per-sample loop with Shapely polygons, every box tested, as SparseDrive's
loop does) on a subset, scaled per sample to N. The same numbers (L2,
collision, TPC averages) are asserted on the subset before the speed-up
is reported.
"""

from __future__ import annotations

import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _common as C  # noqa: E402

KEYS = ("l2_avg", "col_avg", "tpc_avg")


def run(*, quick: bool = False, tiny: bool = False) -> list[dict]:
    import bench_metrics as bm

    from nsjax.metrics import evaluate_planning

    inputs = bm.build_inputs(C.SHARED, 64, 0, 30.0)
    if tiny:
        inputs = {k: v[:200] for k, v in inputs.items()}
    n = int(inputs["gt_valid"].shape[0])
    subset = 10 if tiny else (40 if quick else 600)  # samples given to the slow loop (12 ms each here)
    evaluate_planning(**inputs)  # warm-up: jit compiles
    fast = []
    for _ in range(1 if tiny else 3):
        t0 = time.perf_counter()
        evaluate_planning(**inputs, tpc_mode="momad")
        fast.append(time.perf_counter() - t0)
    fast_s = float(np.median(fast))
    sub = {k: v[:subset] for k, v in inputs.items()}
    got = evaluate_planning(**sub)
    t0 = time.perf_counter()
    want = bm.ref.reference_evaluate(**sub, prefilter=False)
    slow_per_sample = (time.perf_counter() - t0) / subset
    bad = {k: (got[k], want[k]) for k in KEYS if not np.isclose(got[k], want[k])}
    if bad:
        raise AssertionError(f"evaluate_planning and the shapely reference disagree on {subset} samples: {bad}")
    C.log(f"metrics: vectorised {fast_s:.3f} s for N={n}; reference {1e3 * slow_per_sample:.1f} ms/sample")
    return [C.row("metrics_vectorised_vs_shapely_loop", slow_per_sample * n / fast_s, "x",
                  a=f"per-sample Shapely loop, every box (s for N={n}, from {subset} samples)",
                  b=f"nsjax.metrics.evaluate_planning (s for N={n}, T=6, A=64)", a_value=slow_per_sample * n, b_value=fast_s,
                  unit_ab="s", agreed_on=subset, **{k: got[k] for k in KEYS})]  # fmt: skip
