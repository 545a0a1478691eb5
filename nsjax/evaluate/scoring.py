"""Planning a split and scoring it: the parts of an evaluation that its counterfactuals reuse.

`nsjax.evaluate.run` composes them into `nsjax eval`; `nsjax.evaluate.counterfactual`
re-plans and re-scores with them after re-deciding without an axiom.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from nsjax import metrics, types
from nsjax.data.decisions import load_decisions as load_table
from nsjax.errors import UserError
from nsjax.evaluate import predict


class EvaluationError(UserError, ValueError):
    """Inputs of an evaluation are missing or disagree; the message names the file or field."""


# --- decisions -------------------------------------------------------------------------------


def load_decisions(tokens, decisions_dir, *, allow_missing: bool = False) -> types.Decision:
    """The precomputed Decision (N,) of each token (numpy leaves); EvaluationError naming a missing token."""
    action, speed, tier, found = load_table(decisions_dir).lookup(np.asarray(tokens, dtype=str))
    if not allow_missing and not found.all():
        missing = np.asarray(tokens)[~found]
        raise EvaluationError(
            f"{decisions_dir}: no decision for sample token {str(missing[0])!r} "
            f"({len(missing)} of {len(found)}); run nsjax reason precompute for this store"
        )
    return types.Decision(action=action, speed=speed, tier=tier, valid=found)


def decisions_from_codes(codes) -> types.Decision:
    """(3, N) action / speed / tier codes -> Decision (N,), all valid."""
    codes = np.asarray(codes, np.int32)
    return types.Decision(action=codes[0], speed=codes[1], tier=codes[2], valid=np.ones(codes.shape[1], bool))


# --- planning and scoring --------------------------------------------------------------------


def take(tree, idx):
    """Rows `idx` of every leaf (numpy) of a batched pytree."""
    return jax.tree.map(lambda x: np.asarray(x)[idx], tree)


def plan_all(
    model, samples: types.Sample, decisions: types.Decision, *, batch_size: int, forward=None
) -> tuple[dict, float]:
    """Plans every frame in order: ({chosen (N, T, 2), chosen_mode (N,), velocity_bias (N,)}, warm seconds).

    The first batch is planned once before the clock starts, so the time is
    inference, not compilation.
    """
    n = int(np.shape(samples.command)[0])
    starts = range(0, n, batch_size)
    batches = [(take(samples, slice(s, s + batch_size)), take(decisions, slice(s, s + batch_size))) for s in starts]
    forward = forward if forward is not None else predict.make_forward(model)
    for _ in predict.plan_batches(model, batches[:1], batch_size=batch_size, forward=forward):  # compile
        pass
    out = {"chosen": [], "chosen_mode": [], "velocity_bias": []}
    t0 = time.perf_counter()
    for plan, _ in predict.plan_batches(model, batches, batch_size=batch_size, forward=forward):
        out["chosen"].append(plan.chosen)
        out["chosen_mode"].append(plan.chosen_mode)
        out["velocity_bias"].append(plan.velocity_bias)
    seconds = time.perf_counter() - t0
    return {k: np.concatenate(v) for k, v in out.items()}, seconds


def score(config, samples: types.Sample, pred) -> dict:
    """Every metric of metrics.json for plans `pred` (N, T, 2) of `samples` (N,), in store order."""
    boxes = samples.future_boxes
    common = dict(
        pred=np.asarray(pred), gt=np.asarray(samples.future.xy), gt_valid=np.asarray(samples.future.valid),
        agent_boxes=np.asarray(boxes.as_array()), agent_valid=np.asarray(boxes.valid),
        scene_index=np.asarray(samples.scene_index), ego_pose=np.asarray(samples.ego_pose),
    )  # fmt: skip
    # Future GT boxes carry no class: every box counts, as the protocol asks ("all classes").
    kwargs = config.metrics.planning.to_dict()
    stp3_momad = metrics.evaluate_planning(**common, **kwargs, protocol="stp3", tpc_mode="momad")
    stp3_scene = metrics.evaluate_planning(**common, **kwargs, protocol="stp3", tpc_mode="scene")
    uniad = metrics.evaluate_planning(**common, **kwargs, protocol="uniad", tpc_mode="momad")
    result = {k: v for k, v in stp3_momad.items() if isinstance(v, float)}
    result.update({f"tpc_scene_{k[4:]}": v for k, v in stp3_scene.items() if k.startswith("tpc_")})
    result.update({f"uniad_{k}": v for k, v in uniad.items() if k.startswith(("l2_", "col_"))})
    # The per-step curves behind the horizon values (stp3 L2 / collision % / TPC, and the scene-mode TPC).
    result["per_step"] = {
        **stp3_momad["per_step"],
        "tpc_scene": stp3_scene["per_step"]["tpc"],
        "uniad_l2": uniad["per_step"]["l2"],
        "uniad_col": uniad["per_step"]["col"],
    }
    result["feasibility"] = metrics.kinematic_feasibility(
        np.asarray(pred), config.data.dt, **config.metrics.feasibility.to_dict()
    )
    result["_per_frame"] = stp3_momad["per_frame"]  # (N, T) arrays: predictions.npz, not metrics.json
    result["_provenance"] = {
        "stp3": stp3_momad["provenance"],
        "stp3_scene_tpc": stp3_scene["provenance"],
        "uniad": uniad["provenance"],
    }
    return result
