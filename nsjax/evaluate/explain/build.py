"""Building the explanation of one planned frame: the planner's decision embedding, plan, controls and the trace."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from nsjax import kbm, types, vocab
from nsjax.evaluate.explain.schema import (
    TRAJECTORY_ATOL,
    SCHEMA_VERSION,
    TRACE_FIELDS,
    ExplanationError,
    to_json_value,
    validate_explanation,
)
from nsjax.model import start_state
from nsjax.reasoning.scene import scene_from_sample


def _softmax(logits) -> np.ndarray:
    z = np.asarray(logits, np.float64)
    z = z - z.max()
    e = np.exp(z)
    return e / e.sum()


# --- the decision embedding's outputs (path 1 query offset, path 2 velocity bias) ----


@functools.lru_cache(maxsize=8)
def _embedding_outputs(graphdef):
    """The compiled body of `decision_embedding_outputs`, one per planner structure: a report explaining a
    dozen frames of one model compiles it once, not once a frame."""

    @jax.jit
    def run(state, sample, decision):
        with jax.named_scope("decision_embedding_outputs"):
            model = nnx.merge(graphdef, state)
            q = model.encoder(sample, deterministic=True)[:, 0]
            scene = jnp.mean(q, axis=1)
            v0 = model.start_speed(scene, start_state(sample, use_ego_status=model.use_ego_status), sample.command)
            d, b_v = model.decision_embedder(decision, v0, scene)
            offset = model.condition(q, d) - q
            return b_v, jnp.linalg.norm(offset, axis=-1), jnp.linalg.norm(q, axis=-1)

    return run


@functools.lru_cache(maxsize=8)
def _forward(graphdef):
    """The planner's compiled forward pass, one per planner structure (as `_embedding_outputs`)."""
    return jax.jit(lambda st, s, d: nnx.merge(graphdef, st)(s, d, deterministic=True))


def decision_embedding_outputs(planner, sample: types.Sample, decision: types.Decision) -> dict:
    """Per frame of a batch: what the decision embedder did to the planner's inputs.

    Runs the planner's encoder and decision embedder under `jax.jit` and
    measures path 1 as the change it makes to each mode's planning query,
    Q'_plan - Q_plan (for "add" fusion that is the embedding d itself), and
    path 2 as the velocity bias b_v.

    Args:
      planner: an `nsjax.model.Planner` (with `use_asp`).
      sample: Sample with batch dims (B,).
      decision: Decision (B,).
    Returns numpy arrays: velocity_bias (B,) m/s, query_offset_norm (B, M),
    query_norm (B, M) (L2 norms over the D features).
    """
    if not getattr(planner, "use_asp", False):
        raise ExplanationError(
            "decision_embedding_outputs: the planner has model.use_asp = False (no decision embedder)"
        )
    if np.ndim(sample.command) != 1:
        raise ExplanationError(
            f"decision_embedding_outputs takes a batch (B,); sample.command has shape {np.shape(sample.command)}"
        )
    graphdef, state = nnx.split(planner)
    b_v, offset, norm = jax.device_get(_embedding_outputs(graphdef)(state, sample, decision))
    return {"velocity_bias": np.asarray(b_v), "query_offset_norm": np.asarray(offset), "query_norm": np.asarray(norm)}


def frame_query_offset(outputs: dict, i: int, mode: int) -> dict:
    """`extras["query_offset"]` for frame i of `decision_embedding_outputs` and its chosen mode."""
    return {
        "query_offset_norm": float(outputs["query_offset_norm"][i, mode]),
        "query_norm": float(outputs["query_norm"][i, mode]),
    }


# --- building the explanation -------------------------------------------------------


def _check_single(sample: types.Sample, plan: types.Plan) -> None:
    if np.ndim(sample.command) != 0:
        raise ExplanationError(
            f"sample.command has shape {np.shape(sample.command)}: explain one frame "
            "(index a batch with jax.tree.map(lambda x: x[i], batch))"
        )
    if np.ndim(plan.chosen_mode) != 0:
        raise ExplanationError(f"plan.chosen_mode has shape {np.shape(plan.chosen_mode)}: explain one plan")


def _check_trace(trace) -> None:
    if not isinstance(trace, dict):
        raise ExplanationError(f"decision_trace must be a dict (Decision.trace), got {type(trace).__name__}")
    for f in TRACE_FIELDS:
        if f not in trace:
            hint = " (decide with trace_facts=True)" if f == "facts" else ""
            raise ExplanationError(f"decision_trace lacks field {f!r}{hint}")
    for f in ("source", "action", "speed", "tier"):
        if f not in trace["winner"]:
            raise ExplanationError(f"decision_trace.winner lacks field {f!r}")


def _frame(sample: types.Sample, dt: float) -> dict:
    ego_valid = bool(np.asarray(sample.ego_state.valid))
    return {
        "index": int(np.asarray(sample.index)),
        "scene_index": int(np.asarray(sample.scene_index)),
        "frame_index": int(np.asarray(sample.frame_index)),
        "timestamp": float(np.asarray(sample.timestamp)),
        "command": vocab.name("command", int(np.asarray(sample.command))),
        "ego_speed": float(np.asarray(sample.ego_state.speed)) if ego_valid else None,
        "dt": float(dt),
    }


def _perception(sample: types.Sample, trace: dict) -> dict:

    scene = scene_from_sample(jax.tree.map(np.asarray, sample))
    return {
        "facts": list(trace["facts"] or []),
        "objects": dict(trace["objects"]),
        "agents": scene["objects"],
        "map": scene["map"],
    }


def _decision(extras: dict, winner: dict) -> dict:
    d = extras.get("decision")
    if d is None:
        return {"action": winner["action"], "speed": winner["speed"], "tier": winner["tier"], "valid": True}
    out = {}
    for f, kind in (("action", "action"), ("speed", "speed"), ("tier", "rule_type")):
        if f not in d:
            raise ExplanationError(f"extras.decision lacks field {f!r}")
        v = d[f]
        try:
            out[f] = vocab.name(kind, int(v)) if isinstance(v, (int, np.integer)) else str(v)
            vocab.code(kind, out[f])  # an unknown name raises
        except ValueError as e:
            raise ExplanationError(f"extras.decision.{f}: {e}") from None
    out["valid"] = bool(d.get("valid", True))
    return out


def build_explanation(
    sample: types.Sample, decision_trace: dict, plan: types.Plan, *, token: str, extras: dict | None = None
) -> dict:
    """The JSON-ready explanation of one frame (schema in the module docstring).

    Args:
      sample: one Sample (no batch dims).
      decision_trace: `nsjax.reasoning.Decision.trace` of this frame (with facts).
      plan: the planner's Plan for this frame (no batch dims).
      token: the sample token.
      extras: see the module docstring (dt, decision, use_asp, query_offset; the rest is provenance).
    Raises ExplanationError naming the field at fault.
    """
    extras = dict(extras or {})
    _check_single(sample, plan)
    _check_trace(decision_trace)
    dt = float(extras.pop("dt", kbm.DT))
    decision = _decision(extras, decision_trace["winner"])
    extras.pop("decision", None)
    query = extras.pop("query_offset", None)
    b_v = float(np.asarray(plan.velocity_bias))
    v0_prime = float(np.asarray(plan.initial_speed))
    used = bool(extras.pop("use_asp", b_v != 0.0 or query is not None))

    m = int(np.asarray(plan.chosen_mode))
    modes = np.asarray(plan.modes, np.float64)
    baseline = np.asarray(plan.baseline, np.float64)[m]
    residual = np.asarray(plan.residual, np.float64)[m]
    chosen = np.asarray(plan.chosen, np.float64)
    if not np.allclose(chosen, baseline + residual, atol=TRAJECTORY_ATOL):
        err = np.abs(chosen - (baseline + residual)).max()
        raise ExplanationError(f"plan.chosen differs from baseline + residual of mode {m} by {err:.3g} m")
    acc = np.asarray(plan.controls.acceleration, np.float64)[m]
    steer = np.asarray(plan.controls.steering, np.float64)[m]
    # Without the KBM the planner emits zero controls and residual (types.Plan); extras may say so outright.
    heuristic = bool(np.any(acc != 0) or np.any(steer != 0) or np.any(np.asarray(plan.residual) != 0))
    has_kbm = bool(extras.pop("use_kbm", heuristic))
    res_norm = np.linalg.norm(residual, axis=-1)

    gt_xy = np.asarray(sample.future.xy, np.float64)
    gt_valid = np.asarray(sample.future.valid, bool)
    l2 = np.where(gt_valid, np.linalg.norm(chosen - gt_xy, axis=-1), np.nan)

    q_norm = q_off = rel = None
    if query is not None:
        q_off, q_norm = float(query["query_offset_norm"]), float(query["query_norm"])
        rel = q_off / q_norm if q_norm > 0 else None
    action_p = _softmax(plan.action_logits)
    command = vocab.name("command", int(np.asarray(sample.command)))

    out = {
        "schema": SCHEMA_VERSION,
        "token": str(token),
        "frame": _frame(sample, dt),
        "perception": _perception(sample, decision_trace),
        "reasoning": {
            "fired_axioms": decision_trace["fired_axioms"],
            "suggestions": decision_trace["suggestions"],
            "caps": decision_trace.get("caps", []),
            "lowered_by": decision_trace.get("lowered_by", []),
            "rejected_rules": decision_trace["rejected_rules"],
            "demoted_rules": decision_trace.get("demoted_rules", []),
            "extractor": decision_trace.get("extractor"),
            "timing_ms": decision_trace["timing_ms"],
        },
        "arbitration": {
            "winner": decision_trace["winner"],
            "overridden": decision_trace["overridden"],
            "decision": decision,
        },
        "decision_embedding": {
            "used": used,
            "velocity_bias": b_v,
            "measured_initial_speed": v0_prime - b_v,
            "initial_speed": v0_prime,
            "query_offset_norm": q_off,
            "query_norm": q_norm,
            "relative_query_offset": rel,
        },
        "modes": {
            "chosen": m,
            "command": command,
            "probabilities": _softmax(plan.mode_logits),
            "trajectories": modes,
        },
        "controls": {
            "mode": m,
            "has_kbm": has_kbm,
            "acceleration": acc,
            "steering": steer,
            "min_acceleration": float(acc.min()),
            "max_acceleration": float(acc.max()),
            "max_abs_steering": float(np.abs(steer).max()),
            "final_speed": v0_prime + float(acc.sum()) * dt,
        },
        "baseline": baseline,
        "residual": {"xy": residual, "max_norm": float(res_norm.max()), "mean_norm": float(res_norm.mean())},
        "trajectory": chosen,
        "ground_truth": {"xy": gt_xy, "valid": gt_valid, "l2": l2},
        "action_prediction": {
            "action": vocab.ACTIONS[int(np.argmax(action_p))],
            "probabilities": {a: float(p) for a, p in zip(vocab.ACTIONS, action_p)},
        },
        "provenance": extras,
    }
    out = to_json_value(out)
    validate_explanation(out)
    return out


def decision_from_trace(trace: dict) -> types.Decision:
    """The arbitrated Decision (no batch dims) of a trace's winner, in `vocab` codes."""
    w = trace["winner"]
    return types.Decision(
        action=np.int32(vocab.code("action", w["action"])),
        speed=np.int32(vocab.code("speed", w["speed"])),
        tier=np.int32(vocab.code("rule_type", w["tier"])),
        valid=np.bool_(True),
    )


def trace_with_facts(trace: dict | None, frame, decide) -> dict:
    """A frame's trace with the facts an explanation shows: `trace` (a precomputed one, or None) where it
    has them, else `decide(scene)`'s afresh on the frame's scene (precomputed traces may omit the facts)."""
    if trace is not None and trace.get("facts") is not None:
        return trace
    return decide(scene_from_sample(frame)).trace


def decision_at(decisions: types.Decision, j: int) -> types.Decision | None:
    """Frame j's Decision (no batch dims) of `decisions` (N,), None where it has none (`explain_frame` then
    explains the trace's winner)."""
    if not bool(decisions.valid[j]):
        return None
    return types.Decision(
        *(np.asarray(x)[j] for x in (decisions.action, decisions.speed, decisions.tier, decisions.valid))
    )


def explain_frame(
    planner,
    sample: types.Sample,
    decision_trace: dict,
    *,
    token: str,
    decision: types.Decision | None = None,
    extras: dict | None = None,
) -> tuple[dict, types.Plan]:
    """Plans one frame with `planner` and explains it: (explanation, Plan with numpy leaves, no batch dims).

    `decision` defaults to the trace's winner (`decision_from_trace`); with
    model.use_asp the decision embedding's outputs are measured by
    `decision_embedding_outputs`. `extras` are passed on (provenance etc.).
    """
    _check_trace(decision_trace)
    decision = decision if decision is not None else decision_from_trace(decision_trace)
    batch = jax.tree.map(lambda x: np.asarray(x)[None], sample)
    dec = jax.tree.map(lambda x: np.asarray(x)[None], decision)
    graphdef, state = nnx.split(planner)
    plan = _forward(graphdef)(state, batch, dec)
    plan = jax.tree.map(lambda x: np.asarray(x)[0], jax.device_get(plan))
    use_asp = bool(getattr(planner, "use_asp", False))
    extras = dict(extras or {})
    extras.setdefault("dt", float(planner.dt))
    extras.setdefault("use_asp", use_asp)
    extras.setdefault("use_kbm", bool(planner.heads.use_kbm))
    extras.setdefault(
        "decision",
        {
            "action": int(decision.action),
            "speed": int(decision.speed),
            "tier": int(decision.tier),
            "valid": bool(decision.valid),
        },
    )
    if use_asp:
        out = decision_embedding_outputs(planner, batch, dec)
        extras.setdefault("query_offset", frame_query_offset(out, 0, int(plan.chosen_mode)))
    return build_explanation(sample, decision_trace, plan, token=token, extras=extras), plan
