"""`nsjax train --config FILE --workdir DIR [key=value ...]`."""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import sys
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the subcommand imports training when it runs (`nsjax --help` stays instant)
    from nsjax.train import loop


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="experiment config file (experiments/*.py)")
    parser.add_argument(
        "--workdir", required=True, help="run directory: checkpoints, logs, evaluation; resumed if present"
    )
    parser.add_argument("--no-eval", action="store_true", help="skip the evaluation after training")
    parser.add_argument("overrides", nargs="*", help="config overrides, e.g. train.num_steps=100 model.use_asp=False")


def _remove_if_empty(workdir: pathlib.Path, created: bool) -> None:
    """Removes a workdir this run created where it holds nothing but lock files (a refused run)."""
    if (
        created
        and workdir.is_dir()
        and all(p.name.startswith(".nsjax") and p.name.endswith(".lock") for p in workdir.iterdir())
    ):
        shutil.rmtree(workdir, ignore_errors=True)


def run(args: argparse.Namespace) -> int:
    from nsjax import cli, config as config_lib
    from nsjax.train import distributed, logs, loop
    from nsjax.workdir import lock

    workdir = pathlib.Path(args.workdir)
    created = not workdir.exists()
    try:
        config = config_lib.load_config(args.config, args.overrides)
        cli.check_huge_pages(config, args)
        # one writer per workdir (WorkdirLocked names the other); the processes of one multi-host run share it
        pid = distributed.settings(config).process_id
        with lock.hold(args.workdir, "nsjax train", name=lock.LOCK_NAME if pid == 0 else f".nsjax-p{pid}.lock"):
            if args.no_eval:
                result, seconds = loop.train(config, args.workdir), None
            else:
                result, seconds = train_and_evaluate(config, args.workdir)
    except distributed.PeerError as e:
        print(f"\nnsjax train: error: {e}", file=sys.stderr, flush=True)  # on its own line, after any progress bar
        sys.stdout.flush()
        # Exit now: at a normal exit JAX's runtime waits at a shutdown barrier for the lost peer and then
        # aborts the process. Checkpoints are written synchronously, so nothing is lost.
        os._exit(1)
    except logs.TrainingDiverged as e:  # the run failed, not the user: status 1
        print(f"nsjax train: error: {e}", file=sys.stderr)
        return 1
    except (ValueError, FileNotFoundError, lock.WorkdirLocked) as e:  # ConfigError is a ValueError
        _remove_if_empty(workdir, created)  # a refused run leaves no empty workdir behind
        print(f"nsjax train: error: {e}", file=sys.stderr)
        return 2
    if not result.is_main:  # process 0 reports for all
        return 0
    last = {k: round(float(v), 4) for k, v in result.metrics.items()}
    print(f"nsjax train: final step {result.step}: {json.dumps(last)}")
    print(f"nsjax train: checkpoint {result.checkpoint_dir}, log {result.log}")
    print(f"nsjax train: wall time {time_budget(seconds or result.seconds, result.steps_run, result.compiled_ahead)}")
    if seconds is not None:
        print(f"nsjax train: metrics {pathlib.Path(args.workdir) / 'eval' / 'metrics.json'}")
    return 0


def train_and_evaluate(config, workdir) -> tuple[loop.TrainResult, dict[str, float]]:
    """Trains, then evaluates the final checkpoint on the validation inputs; the training's result and where the
    wall time went (its `seconds` and the evaluation's, s).

    With several processes only process 0 evaluates, with the model it holds;
    the others wait for it at a barrier.
    """
    import jax

    from nsjax.evaluate import run as evaluate_run
    from nsjax.train import distributed, loop

    result = loop.train(config, workdir)
    clock = time.perf_counter()
    if jax.process_count() == 1:
        # The checkpoint as saved, restored into the shapes the run lowered its initialisation for (not traced again)
        evaluate_run.evaluate(config, workdir, prepared=result.inputs, abstract_model=result.abstract_model)
    elif jax.process_index() == 0:
        model = loop.local_model(result.graphdef, result.state)
        evaluate_run.evaluate(config, workdir, model=model, step=result.step, prepared=result.inputs)
    if jax.process_count() > 1:
        distributed.barrier("evaluated", int(config.train.prepare_timeout_s))
    return result, {**result.seconds, "evaluation": time.perf_counter() - clock}


def time_budget(seconds: dict, steps_run: int, compiled_ahead: dict | None = None) -> str:
    """One line: where a run's wall time went (`TrainResult.seconds`, plus the evaluation's), and what was
    compiled ahead on a worker thread (`TrainResult.compiled_ahead`: seconds overlapped, not in the sum)."""
    parts = [f"inputs {seconds['inputs']:.1f} s", f"model {seconds['model']:.1f} s"]
    if steps_run:
        parts.append(f"first step {seconds['first_step']:.1f} s")
    if steps_run > 1:
        parts.append(f"{steps_run - 1} more steps {seconds['steps']:.1f} s")
    parts.append(f"checkpoints {seconds['checkpoints']:.1f} s")
    if "evaluation" in seconds:
        parts.append(f"evaluation {seconds['evaluation']:.1f} s")
    line = f"{sum(seconds.values()):.1f} s: " + ", ".join(parts)
    if compiled_ahead:
        line += "; compiled beside the inputs: " + ", ".join(f"{k} {v:.1f} s" for k, v in compiled_ahead.items())
    return line
