"""Times `evaluate_planning` on N=6019, T=6, A=64 against the per-sample shapely reference.

The 6,019 samples are the real nuScenes val keyframes (GT ego futures, scene
order and motion-derived poses from ../shared/data); the plans are the GT
with a random walk added, and the 64 agent boxes per step are synthetic,
scattered within --spread (30) m of the GT path (the data folder has no val agents).
The reference runs on a subset and is scaled per sample, once testing every
box as SparseDrive's loop does and once skipping far boxes first.

  .venv/bin/python benchmarks/bench_metrics.py [--subset 150] [--repeats 3] [--spread 30]
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the slow reference lives with the tests

import metrics_reference as ref  # noqa: E402

from nsjax.metrics import evaluate_planning  # noqa: E402


def build_inputs(data_dir: pathlib.Path, agents: int, seed: int, spread: float = 30.0) -> dict:
    rng = np.random.default_rng(seed)
    val = ref.load_val_ego_samples(data_dir)
    n, t, _ = val["gt"].shape
    pred = val["gt"] + np.cumsum(rng.normal(0.0, 0.3, (n, t, 2)), axis=1)
    centre = val["gt"][:, :, None, :] + rng.uniform(-spread, spread, (n, t, agents, 2))
    size = np.stack([rng.uniform(0.5, 6.0, (n, t, agents)), rng.uniform(0.5, 2.5, (n, t, agents))], axis=-1)
    boxes = np.concatenate([centre, size, rng.uniform(-np.pi, np.pi, (n, t, agents, 1))], axis=-1)
    return dict(
        pred=pred,
        gt=val["gt"],
        gt_valid=val["gt_valid"],
        agent_boxes=boxes,
        agent_valid=rng.random((n, t, agents)) < 0.8,
        scene_index=val["scene_index"],
        ego_pose=val["ego_pose"],
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=pathlib.Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--agents", type=int, default=64)
    parser.add_argument("--subset", type=int, default=150, help="samples given to the slow reference")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--spread", type=float, default=30.0, help="m; agents lie within this of the GT path")
    args = parser.parse_args()

    inputs = build_inputs(args.data, args.agents, args.seed, args.spread)
    n, t = inputs["gt_valid"].shape
    print(f"inputs: N={n} T={t} A={args.agents} (real val GT futures, synthetic agents within {args.spread:g} m)")
    for mode in ("momad", "scene"):
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            result = evaluate_planning(**inputs, tpc_mode=mode)
            times.append(time.perf_counter() - start)
        best = min(times)
        print(
            f"evaluate_planning stp3/{mode}: best {best:.3f} s, median {np.median(times):.3f} s over "
            f"{args.repeats} runs; l2_avg {result['l2_avg']:.4f} m col_avg {result['col_avg']:.3f} % "
            f"tpc_avg {result['tpc_avg']:.4f} m; evaluated {result['provenance']['samples_evaluated']}"
        )
        if mode == "momad":
            fast = best

    sub = {k: v[: args.subset] for k, v in inputs.items()}
    got = evaluate_planning(**sub)
    agree = True
    for prefilter, label in ((False, "every box, as SparseDrive's loop"), (True, "far boxes skipped first")):
        start = time.perf_counter()
        want = ref.reference_evaluate(**sub, prefilter=prefilter)
        slow = time.perf_counter() - start
        agree &= all(np.isclose(got[k], want[k]) for k in ("l2_avg", "col_avg", "tpc_avg"))
        per_sample = slow / args.subset
        print(
            f"shapely reference ({label}): {slow:.2f} s on {args.subset} samples "
            f"({1e3 * per_sample:.1f} ms/sample, ~{per_sample * n:.0f} s for N={n}); "
            f"speed-up {per_sample * n / fast:.0f}x"
        )
    print(f"vectorised and reference agree on the subset: {agree}")
    return 0 if agree else 1


if __name__ == "__main__":
    sys.exit(main())
