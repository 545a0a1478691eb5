"""`nsjax explain --config FILE --workdir DIR --sample TOKEN_OR_INDEX --out DIR [--split val] [key=value ...]`.

For one frame of the split: the whole chain (perceived facts, the axioms
and rules that fired, the arbitration and its winner, the decision
embedding's outputs, the predicted controls, the KBM baseline, the residual
and the final trajectory) as `explain_<token>.json` and `.png` in --out,
and in words on stdout. The decision is the precomputed one the evaluation
conditions on, with its trace from the decisions' traces.jsonl; without
traces the frame is decided again by the reasoning engine.
"""

from __future__ import annotations

import argparse
import pathlib
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="experiment config file (experiments/*.py)")
    parser.add_argument("--workdir", required=True, help="run directory with checkpoints (nsjax train)")
    parser.add_argument("--sample", required=True, help="sample token, or its index in the store")
    parser.add_argument("--out", required=True, help="directory for the JSON and PNG")
    parser.add_argument("--split", choices=("val", "train"), help="prepared split (default eval.split)")
    parser.add_argument("--store", help="explain a frame of this sample store instead of the prepared split")
    parser.add_argument("--decisions", help="decisions directory of --store")
    parser.add_argument("overrides", nargs="*", help="config overrides")


def resolve_sample(store, sample: str) -> int:
    """Store index of a token or of a decimal index; ValueError naming the sample otherwise."""
    if sample.isdigit():
        i = int(sample)
        if not 0 <= i < len(store):
            raise ValueError(f"--sample {i}: index out of range for a store of {len(store)} samples")
        return i
    return int(store.index_of([sample])[0])  # StoreError (a ValueError) names an unknown token


def explain_sample(config, workdir, *, store_dir, decisions_dir, sample: str, out_dir) -> dict:
    """Explains one frame; returns {"explanation", "json", "png"}."""

    from nsjax.data import store as store_lib
    from nsjax.evaluate import explain, run as run_lib
    from nsjax.reasoning import Reasoner
    from nsjax.workdir import checkpoint

    store = store_lib.open_store(store_dir)
    i = resolve_sample(store, sample)
    token = str(store.tokens[i])
    frame = store.sample(i)
    decision = run_lib.load_decisions([token], decisions_dir, allow_missing=True)
    traces = run_lib.read_traces(decisions_dir)
    trace = explain.trace_with_facts(
        traces.get(token) if traces is not None else None,
        frame,
        lambda scene: Reasoner(config.reasoning, config.inputs.extractor).decide(scene),
    )
    one = explain.decision_at(decision, 0)
    planner, step = checkpoint.load_planner(config, workdir)
    ex, plan = explain.explain_frame(
        planner,
        frame,
        trace,
        token=token,
        decision=one,
        extras={
            "checkpoint_step": step,
            "store": str(store_dir),
            "decisions": str(decisions_dir),
            "store_index": i,
            "config": {"use_kbm": bool(config.model.use_kbm), "use_asp": bool(config.model.use_asp)},
            "data_source": store.manifest.get("source"),
        },
    )
    paths = explain.write_explanation(ex, frame, plan, out_dir, config=config.get("viz"))
    print("\n".join(explain.describe(ex)))
    return {"explanation": ex, **paths}


def run(args: argparse.Namespace) -> int:
    from nsjax import cli, config as config_lib
    from nsjax.workdir import checkpoint

    try:
        config = config_lib.load_config(args.config, args.overrides)
        cli.check_huge_pages(config, args)
        if bool(args.store) != bool(args.decisions):
            raise ValueError("--store and --decisions go together")
        checkpoint.require_trained(args.workdir)  # before preparing (maybe generating) any data
        if args.store:
            store_dir, decisions_dir = args.store, args.decisions
        else:
            from nsjax.workdir import inputs as inputs_lib

            prepared = inputs_lib.prepare(config, args.workdir)
            split = args.split or config.eval.split
            store_dir, decisions_dir = {
                "val": (prepared.val_store, prepared.val_decisions),
                "train": (prepared.train_store, prepared.train_decisions),
            }[split]
        explain_sample(
            config,
            args.workdir,
            store_dir=store_dir,
            decisions_dir=decisions_dir,
            sample=args.sample,
            out_dir=pathlib.Path(args.out),
        )
    except (ValueError, FileNotFoundError) as e:
        print(f"nsjax explain: error: {e}", file=sys.stderr)
        return 2
    return 0
