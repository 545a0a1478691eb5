"""Data benchmarks: conversion time per 1,000 samples for every source, and grain batches/s.

    .venv/bin/python benchmarks/bench_data.py [--synthetic-scenes 24] [--batch-size 32] [--batches 50]

Sources: synthetic (generation of the nuScenes-format dataset, then its
conversion through the devkit, timed apart), the real ScenarioNet mini
scenes and the real ego trajectories (val split) from ../shared/data when
present. Prints one JSON line per measurement.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


def _timed_convert(source, out, **kw):
    from nsjax.data import convert

    t0 = time.perf_counter()
    m = convert.convert_source(source, out, progress=False, **kw)
    dt = time.perf_counter() - t0
    return m["count"], dt


def pipeline_batches_per_s(store_dir, *, batch_size: int, batches: int, decisions_dir=None) -> float:
    """grain batches/s of `pipeline.make_dataset`: `batches` batches, timed from the iterator's creation.

    The clock starts before the iterator exists, so its start-up is included
    and read-ahead buffers cannot hide work (timing after a warm-up batch
    measured the buffer: tens of thousands of batches/s); a lower bound of
    the steady rate.
    """
    from nsjax.data import pipeline

    dataset = pipeline.make_dataset(store_dir, decisions_dir=decisions_dir, batch_size=batch_size, seed=0)
    t0 = time.perf_counter()
    it = iter(dataset)
    for _ in range(batches):
        next(it)
    return batches / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--synthetic-scenes", type=int, default=24)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--batches", type=int, default=50)
    args = p.parse_args()

    from nsjax.data import config as data_config
    from nsjax.data import synthetic

    results = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        t0 = time.perf_counter()
        raw = synthetic.generate(tmp / "synth", num_scenes=args.synthetic_scenes, seed=0)
        gen = time.perf_counter() - t0
        cfg = data_config.get_section()
        cfg.version = synthetic.VERSION
        n, dt = _timed_convert("synthetic", tmp / "st-synth", config=cfg, input_path=raw)
        results.append(
            {
                "source": "synthetic (generate)",
                "samples": n,
                "seconds": round(gen, 2),
                "s_per_1000": round(1000 * gen / n, 2),
            }
        )
        results.append(
            {
                "source": "synthetic (devkit convert)",
                "samples": n,
                "seconds": round(dt, 2),
                "s_per_1000": round(1000 * dt / n, 2),
            }
        )
        if SHARED.is_dir():
            n, dt = _timed_convert("scenarionet", tmp / "st-sn", input_path=SHARED / "nuscenes-mini-scenarionet")
            results.append(
                {
                    "source": "scenarionet (mini, real)",
                    "samples": n,
                    "seconds": round(dt, 2),
                    "s_per_1000": round(1000 * dt / n, 2),
                }
            )
            cfg = data_config.get_section()
            cfg.split = "val"
            n, dt = _timed_convert(
                "ego-trajectories", tmp / "st-ego", config=cfg, input_path=SHARED / "nuscenes-ego-trajectories"
            )
            results.append(
                {
                    "source": "ego-trajectories (val, real)",
                    "samples": n,
                    "seconds": round(dt, 2),
                    "s_per_1000": round(1000 * dt / n, 2),
                }
            )
        for r in results:
            print(json.dumps(r))
        for name in ["st-synth"] + (["st-sn"] if SHARED.is_dir() else []):
            rate = pipeline_batches_per_s(tmp / name, batch_size=args.batch_size, batches=args.batches)
            print(json.dumps({"pipeline": name, "batch_size": args.batch_size, "batches": args.batches,
                              "batches_per_s": round(rate, 2), "samples_per_s": round(rate * args.batch_size, 1)}))  # fmt: skip


if __name__ == "__main__":
    main()
