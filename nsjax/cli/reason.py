"""`nsjax reason precompute --store DIR --out DIR [--extractor NAME] [--llm-every K] [--workers N] [--shard I/N]
[--perception RESULTS.json [--score-threshold S]]`
and `nsjax reason score --store DIR --decisions DIR [--out FILE] [--label KEY=VALUE ...]`."""

from __future__ import annotations

from nsjax.cli import types as cli_types


def add_arguments(parser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    p = sub.add_parser("precompute", help="decide every sample of a store into a decisions store")
    p.add_argument("--store", required=True, help="sample store directory (nsjax data convert)")
    p.add_argument("--out", required=True, help="decisions directory (decisions.npz, traces.jsonl, cache/)")
    p.add_argument(
        "--extractor", default=None, help="rule extractor: template, openai, llamacpp (default: the config's, template)"
    )
    p.add_argument(
        "--llm-every",
        type=int,
        default=None,
        metavar="K",
        help="dual-rate mode: refresh rules every K frames of a scene (Clingo runs every frame)",
    )
    p.add_argument("--workers", type=int, default=1, help="processes (each with its own Clingo engine)")
    p.add_argument(
        "--shard", type=cli_types.shard, default=(0, 1), metavar="I/N", help="do work units u with u %% N == I"
    )
    p.add_argument("--no-traces", action="store_true", help="skip traces.jsonl")
    p.add_argument(
        "--cache",
        choices=("auto", "on", "off"),
        default="auto",
        help="extractor output cache (auto: on for every extractor but template)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--overwrite", action="store_true", help="replace decisions of another store or other settings in --out"
    )
    p.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", help="reasoning config overrides, e.g. ttc_emergency=2.0"
    )
    p.add_argument(
        "--perception",
        metavar="RESULTS.json",
        help="decide on a nuScenes detection / tracking results file's boxes instead of the store's agents (docs/perception.md)",
    )
    p.add_argument(
        "--score-threshold", type=float, default=0.0, metavar="S", help="with --perception: drop boxes scoring below S"
    )
    s = sub.add_parser("score", help="agreement of precomputed decisions with the driver's GT future")
    s.add_argument("--store", required=True, help="sample store directory (nsjax data convert)")
    s.add_argument("--decisions", required=True, help="decisions directory of --store (nsjax reason precompute)")
    s.add_argument("--out", default=None, help="report JSON (default DECISIONS/score.json)")
    s.add_argument(
        "--label",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="driver-label settings, e.g. stop_speed=0.5 decel_threshold=-1.0 (nsjax.reasoning.score.LabelConfig)",
    )
    s.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="reasoning config overrides (speed_<class> nominal speeds)",
    )


def run(args) -> int:
    if args.action == "score":
        return run_score(args)
    from nsjax.config import apply_overrides
    from nsjax.reasoning.config import check_section, get_section
    from nsjax.reasoning.precompute import precompute

    # Errors of the user's making (nsjax.errors.UserError) become one line in nsjax.cli.
    from nsjax.workdir import lock

    config = check_section(apply_overrides(get_section(), args.set), prefix="--set ")
    # One writer per --out (two runs with other settings would each replace the other's decisions); the shards
    # of one run share --out by design and lock their own shard.
    i, n = args.shard if args.shard else (0, 1)
    name = lock.LOCK_NAME if n == 1 else f".nsjax-shard{i}of{n}.lock"
    with lock.hold(args.out, "nsjax reason precompute", name=name, option="--out"):
        precompute(
            args.store,
            args.out,
            config=config,
            extractor=args.extractor or str(config.extractor),
            llm_every=args.llm_every,
            workers=args.workers,
            shard=args.shard,
            traces=not args.no_traces,
            cache={"auto": None, "on": True, "off": False}[args.cache],
            progress=not args.no_progress,
            overwrite=args.overwrite,
            perception=args.perception,
            score_threshold=args.score_threshold,
        )
    return 0


def run_score(args) -> int:
    import json
    import pathlib

    from nsjax import io
    from nsjax.config import apply_overrides
    from nsjax.data.store import open_store
    from nsjax.reasoning import score
    from nsjax.reasoning.config import check_section, get_section
    from nsjax.data.decisions import check_decided_on, load_decisions, read_traces

    # Errors of the user's making (nsjax.errors.UserError) become one line in nsjax.cli.
    config = check_section(apply_overrides(get_section(), args.set), prefix="--set ")
    cfg = score.LabelConfig.from_overrides(args.label)
    store = open_store(args.store)
    check_decided_on(args.decisions, store)
    arrays = score.store_arrays(store)
    codes = score.lookup_codes(load_decisions(args.decisions), arrays["token"])
    report = score.score_arrays(arrays, codes, config, traces=read_traces(args.decisions), cfg=cfg)
    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.decisions) / "score.json"
    report["store"], report["decisions"] = str(args.store), str(args.decisions)
    out.parent.mkdir(parents=True, exist_ok=True)
    io.write_text(out, json.dumps(report, indent=1) + "\n")  # atomic: a previous report is never left half-overwritten
    print(score.table(report))
    print(f"nsjax reason score: wrote {out}")
    return 0
