"""`nsjax eval --config FILE --workdir DIR [--split val] [--disable-axiom NAME] [key=value ...]`.

Loads the latest checkpoint of DIR, plans every sample of the split and
writes DIR/eval/ (metrics.json, predictions.npz, rule_report.json; see
`nsjax.evaluate.run`). `--disable-axiom NAME` adds the counterfactual
evaluation: the split re-decided and re-planned without that axiom, and the
change of each metric on the frames where it mattered. `--store S
--decisions D` evaluate another store (e.g. a real nuScenes conversion)
than the prepared split; `--out` writes elsewhere than DIR/eval; `--perception
RESULTS.json` plans from a detector's boxes instead of the store's agents (GT
boxes stay the collision reference), with decisions precomputed on the same
file (`nsjax reason precompute --perception`). The output folder's index.html
is the evaluation's page (nsjax.report.eval; `--no-report` skips it).
"""

from __future__ import annotations

import argparse
import pathlib
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="experiment config file (experiments/*.py)")
    parser.add_argument("--workdir", required=True, help="run directory with checkpoints (nsjax train)")
    parser.add_argument("--split", choices=("val", "train"), help="prepared split to evaluate (default eval.split)")
    parser.add_argument("--disable-axiom", metavar="NAME", help="counterfactual: re-decide without this axiom")
    parser.add_argument("--store", help="evaluate this sample store instead of the prepared split")
    parser.add_argument("--decisions", help="decisions directory of --store (nsjax reason precompute)")
    parser.add_argument("--out", help="output directory (default WORKDIR/eval)")
    parser.add_argument(
        "--perception",
        metavar="RESULTS.json",
        help="with --store: plan from a detection / tracking results file's boxes (decisions precomputed on it)",
    )
    parser.add_argument(
        "--score-threshold", type=float, default=0.0, metavar="S", help="with --perception: drop boxes below S"
    )
    parser.add_argument(
        "--no-report",
        dest="report",
        action="store_false",
        help="skip OUT/index.html (metric table, per-step plots, the worst and colliding frames with "
        "their explanations, the rule report)",
    )
    parser.add_argument("overrides", nargs="*", help="config overrides, e.g. eval.batch_size=32")


def _report(args, config, out: pathlib.Path, result: dict) -> None:
    """Writes OUT/index.html (nsjax.report.eval) unless --no-report, and says where and how long it took."""
    if not args.report:
        return
    import time

    from nsjax.report import eval as report_eval

    t0 = time.perf_counter()
    page = report_eval.write_eval_report(
        config, out, result, workdir=args.workdir, perception=args.perception, score_threshold=args.score_threshold
    )
    print(f"nsjax eval: wrote {page} ({time.perf_counter() - t0:.1f} s)")


def run(args: argparse.Namespace) -> int:
    from nsjax import cli, config as config_lib
    from nsjax.evaluate import run as run_lib
    from nsjax.workdir import lock

    try:
        config = config_lib.load_config(args.config, args.overrides)
        cli.check_huge_pages(config, args)
        if bool(args.store) != bool(args.decisions):
            raise run_lib.EvaluationError("--store and --decisions go together")
        if args.perception and not args.store:
            raise run_lib.EvaluationError("--perception needs --store and --decisions (decisions precomputed with it)")
        if args.out and not args.store:
            raise run_lib.EvaluationError("--out needs --store (the prepared split always writes WORKDIR/eval)")
        if args.store and args.out:  # writes only --out: the workdir is only read
            result = run_lib.evaluate_store(
                config,
                args.workdir,
                store_dir=args.store,
                decisions_dir=args.decisions,
                out_dir=args.out,
                split=args.split or "store",
                disable_axiom=args.disable_axiom,
                perception=args.perception,
                score_threshold=args.score_threshold,
            )
            _report(args, config, pathlib.Path(args.out), result)
            return 0
        with lock.hold(args.workdir, "nsjax eval"):  # WORKDIR/eval is written: one writer per workdir
            if args.store:
                result = run_lib.evaluate_store(
                    config,
                    args.workdir,
                    store_dir=args.store,
                    decisions_dir=args.decisions,
                    split=args.split or "store",
                    disable_axiom=args.disable_axiom,
                    perception=args.perception,
                    score_threshold=args.score_threshold,
                )
            else:
                result = run_lib.evaluate(config, args.workdir, split=args.split, disable_axiom=args.disable_axiom)
            _report(args, config, pathlib.Path(args.workdir) / "eval", result)
    except (ValueError, FileNotFoundError) as e:  # UserErrors that are not ValueErrors reach nsjax.cli
        print(f"nsjax eval: error: {e}", file=sys.stderr)
        return 2
    return 0
