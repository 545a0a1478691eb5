"""`nsjax train --config FILE --workdir DIR [key=value ...]`."""

from __future__ import annotations

import argparse
import json
import pathlib
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="experiment config file (experiments/*.py)")
    parser.add_argument("--workdir", required=True, help="run directory: checkpoints, logs, evaluation; resumed if present")
    parser.add_argument("--no-eval", action="store_true", help="skip the evaluation after training")
    parser.add_argument("overrides", nargs="*", help="config overrides, e.g. train.num_steps=100 model.use_asp=False")


def run(args: argparse.Namespace) -> int:
    from nsjax import config as config_lib
    from nsjax.train import lock, logs, loop

    try:
        config = config_lib.load_config(args.config, args.overrides)
        with lock.hold(args.workdir, "nsjax train"):  # one writer per workdir (WorkdirLocked names the other)
            result = loop.train(config, args.workdir) if args.no_eval else loop.train_and_evaluate(config, args.workdir)
    except (ValueError, FileNotFoundError, logs.TrainingDiverged) as e:  # ConfigError is a ValueError
        print(f"nsjax train: error: {e}", file=sys.stderr)
        return 1
    last = {k: round(float(v), 4) for k, v in result["metrics"].items()}
    print(f"nsjax train: final step {result['step']}: {json.dumps(last)}")
    print(f"nsjax train: checkpoint {result['checkpoint_dir']}, log {result['log']}")
    if "eval" in result:
        print(f"nsjax train: metrics {pathlib.Path(args.workdir) / 'eval' / 'metrics.json'}")
    return 0
