"""`nsjax data ...`: convert sources into the sample store, generate synthetic data, inspect a store.

  nsjax data convert --source nuscenes --dataroot DATA/nuscenes --version v1.0-trainval --split val --out stores/val
  nsjax data convert --source scenarionet --input ../shared/data/nuscenes-mini-scenarionet --out stores/sn-mini
  nsjax data convert --source ego-trajectories --input ../shared/data/nuscenes-ego-trajectories --split val --out stores/ego-val
  nsjax data convert --source synthetic --num-scenes 200 --seed 0 --out stores/synth
  nsjax data generate --num-scenes 200 --seed 0 --out data/synth-nuscenes
  nsjax data convert --source scenarionet --input ... --perception results.json --score-threshold 0.3 --out stores/sn-det
  nsjax data perturb --store stores/sn-mini --out results-medium.json --preset medium --seed 0
  nsjax data info stores/synth
  nsjax data compare --store stores/synth --store stores/ego-val --out runs/compare
Conversion is resumable (rerun the same command) and shardable: run
`--shard I/N` for I = 0..N-1 in parallel; the last to finish writes the index.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from nsjax.cli import types as cli_types


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    c = sub.add_parser("convert", help="convert a source into a sample store")
    c.add_argument("--source", required=True, choices=("nuscenes", "scenarionet", "ego-trajectories", "synthetic"))
    c.add_argument("--out", required=True, help="store directory")
    c.add_argument("--dataroot", help="nuScenes root (nuscenes source), or where synthetic data is written")
    c.add_argument("--version", help="nuScenes version, e.g. v1.0-mini, v1.0-trainval")
    c.add_argument("--split", help="split: all, train, val, mini_train, mini_val, ...")
    c.add_argument("--input", help="ScenarioNet .pkl file/folder, or ego-trajectories JSON file/folder")
    c.add_argument("--num-scenes", type=int, help="synthetic: number of scenes")
    c.add_argument("--seed", type=int, help="synthetic: seed")
    c.add_argument("--seconds", type=float, help="synthetic: seconds per scene")
    c.add_argument(
        "--suite",
        choices=("default", "longtail"),
        default="default",
        help="synthetic: the family schedule (longtail: the pre-crash suite, docs/long_tail.md)",
    )
    c.add_argument("--num-future", type=int, choices=(6, 12), help="future keyframes T (6 -> 3 s, 12 -> 6 s)")
    c.add_argument(
        "--shard", type=cli_types.shard, default=(0, 1), metavar="I/N", help="do conversion units u with u %% N == I"
    )
    c.add_argument("--overwrite", action="store_true", help="replace a different complete store in --out")
    c.add_argument("--no-progress", action="store_true")
    c.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", help="data config overrides, e.g. max_agents=32"
    )
    c.add_argument(
        "--perception",
        metavar="RESULTS.json",
        help="agents from a nuScenes detection/tracking results file (docs/perception.md)",
    )
    c.add_argument("--score-threshold", type=float, default=0.0, help="with --perception: keep boxes with score >= S")
    p = sub.add_parser("perturb", help="write a results file from a store's ground truth with seeded perception errors")
    p.add_argument("--store", required=True, help="ground-truth sample store")
    p.add_argument("--out", required=True, help="results JSON to write")
    p.add_argument("--preset", default="medium", help="none, light, medium or heavy (docs/perception.md)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--kind",
        choices=("tracking", "detection"),
        default="tracking",
        help="tracking (with track ids) or detection file",
    )
    p.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", help="error model parameters, e.g. fp_rate=2 pos_std=0.3"
    )
    g = sub.add_parser("generate", help="write a synthetic nuScenes-format dataset")
    g.add_argument("--out", required=True)
    g.add_argument("--num-scenes", type=int, default=24)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--seconds", type=float, default=20.0)
    i = sub.add_parser("info", help="print a store's manifest")
    i.add_argument("store")
    m = sub.add_parser(
        "compare", help="driving statistics of stores side by side: quantiles, 1-D Wasserstein distances, histograms"
    )
    m.add_argument(
        "--store",
        action="append",
        required=True,
        metavar="DIR",
        help="a sample store (give two or more; distances are to the first)",
    )
    m.add_argument("--out", metavar="DIR", help="write compare.md, compare.json and histograms.png here")


def _config(args):
    from nsjax.config import apply_overrides
    from nsjax.data import config as data_config

    config = data_config.get_section()
    for key, value in (("version", args.version), ("split", args.split), ("num_future", args.num_future)):
        if value is not None:
            config[key] = value
    if args.dataroot and args.source == "nuscenes":
        config.dataroot = args.dataroot
    return apply_overrides(config, args.set)


def run(args) -> int:
    from nsjax.data.schema import DataError

    try:
        if args.action == "generate":
            from nsjax.data import synthetic

            synthetic.generate(
                args.out, num_scenes=args.num_scenes, seed=args.seed, seconds=args.seconds, progress=True
            )
            return 0
        if args.action == "perturb":
            from nsjax.data import perturb

            perturb.run_command(args)
            return 0
        if args.action == "compare":
            return _compare(args)
        if args.action == "info":
            from nsjax.data.store import open_store

            store = open_store(args.store)
            print(json.dumps({k: v for k, v in store.manifest.items() if k not in ("units", "unit_counts")}, indent=1))
            return 0
        return _convert(args)
    except (DataError, ValueError) as e:
        print(f"nsjax data {args.action}: error: {e}", file=sys.stderr)
        return 2


def _convert(args) -> int:
    from nsjax.data import convert, synthetic

    config = _config(args)
    progress = not args.no_progress
    input_path = args.input
    if args.source == "synthetic":
        raw = (
            pathlib.Path(args.dataroot)
            if args.dataroot
            else pathlib.Path(args.out).with_name(pathlib.Path(args.out).name + "-nuscenes")
        )
        params = convert.synthetic_params(config, suite=args.suite, num_scenes=args.num_scenes or None, seed=args.seed,
                                          seconds=args.seconds or None)  # fmt: skip
        if not synthetic.is_complete(raw, **params, val_every=5):
            synthetic.generate(raw, progress=progress, **params)
        input_path = raw
    manifest = convert.convert_source(args.source, args.out, config=config, input_path=input_path, shard=args.shard,
                                      overwrite=args.overwrite, progress=progress, perception=args.perception,
                                      score_threshold=args.score_threshold)  # fmt: skip
    if manifest is not None:
        print(f"store {args.out}: {manifest['count']} samples, {manifest['num_scenes']} scenes "
              f"(source {manifest['source']['name']}, split {manifest['source'].get('split')})")  # fmt: skip
    return 0


def _compare(args) -> int:
    from nsjax import io
    from nsjax.data import compare

    if len(args.store) < 2:
        raise ValueError("compare needs at least two --store")
    stats = [compare.store_statistics(s) for s in args.store]
    table = compare.format_table(stats)
    print(table)
    if args.out:
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        io.write_text(out / "compare.md", table + "\n")
        summaries = {s.name: {"store": str(p), "statistics": compare.summary(s)} for s, p in zip(stats, args.store)}
        distances = {s.name: compare.compare(s, stats[0]) for s in stats[1:]}
        io.write_json(
            out / "compare.json",
            {"reference": stats[0].name, "stores": summaries, "wasserstein_to_reference": distances},
        )
        png = compare.plot_histograms(stats, out / "histograms.png")
        print(f"wrote {out / 'compare.md'}, {out / 'compare.json'} and {png}")
    return 0
