"""The explanation of one planned frame: the whole chain from perception to trajectory, JSON-ready.

    ex, plan = explain_frame(planner, sample, decision.trace, token=token, extras={"checkpoint_step": step})
    write_explanation(ex, sample, plan, out_dir)     # <stem>.json + <stem>.png, atomic, printed
    print("\n".join(describe(ex)))                  # the chain in words
    rule_report(traces)                              # per-axiom fired / won / overridden counts

`build_explanation(sample, decision_trace, plan, token=..., extras=...)`
returns a dict of plain Python values (str, int, float, bool, None, lists,
dicts; NaN becomes None) with this schema (`SCHEMA_VERSION`); units are ego
frame metres, m/s, m/s^2, rad, seconds:

  schema            str, SCHEMA_VERSION
  token             str, sample token
  frame             {index, scene_index, frame_index: int; timestamp: float s;
                     command: str (vocab.COMMANDS); ego_speed: float m/s or None
                     where the sample has no ego status; dt: float s}
  perception        {facts: [str] ASP atoms given to Clingo; objects: {slot: object id};
                     agents: [{id, category, x, y, vx, vy, length, width, yaw}]
                     (the scene contract of nsjax.reasoning.scene); map:
                     {left_lane_free, right_lane_free: bool}}
  reasoning         {fired_axioms: [str]; suggestions: [{source, action, speed,
                     tier, rule?, origin?}]; caps: [{axiom, max_speed}];
                     lowered_by: [str]; rejected_rules: [{rule, reason, source?}];
                     demoted_rules: [dict]; extractor: dict or None;
                     timing_ms: {stage: float}}
  arbitration       {winner: {source, action, speed, tier};
                     overridden: [{suggestion, lost_to, reason}];
                     decision: {action, speed, tier: str; valid: bool}
                     (what the planner was conditioned on)}
  decision_embedding {used: bool (model.use_asp); velocity_bias: float m/s (b_v,
                     as in Plan.velocity_bias); measured_initial_speed: float m/s
                     (v0); initial_speed: float m/s (v0' = v0 + b_v);
                     query_offset_norm: float or None (||Q'_plan - Q_plan||_2
                     of the chosen mode's query, path 1); query_norm: float or
                     None (||Q_plan|| of that query); relative_query_offset:
                     float or None (their ratio)}
  modes             {chosen: int; command: str; probabilities: [M] softmax of
                     Plan.mode_logits; trajectories: [M][T][2] m}
  controls          {mode: int; has_kbm: bool; acceleration: [T] m/s^2;
                     steering: [T] rad; min_acceleration, max_acceleration,
                     max_abs_steering: float; final_speed: float m/s (v0' +
                     sum a dt, the KBM's speed at the horizon)}
  baseline          [T][2] m, the chosen mode's KBM rollout
  residual          {xy: [T][2] m; max_norm, mean_norm: float m}
  trajectory        [T][2] m, the final plan = baseline + residual (Plan.chosen)
  ground_truth      {xy: [T][2] m; valid: [T] bool; l2: [T] float m or None where invalid}
  action_prediction {action: str; probabilities: {action: float}} (auxiliary head)
  provenance        dict, every `extras` entry not consumed above (checkpoint step,
                     config flags, data manifest, ...)

`extras` keys consumed: `dt` (s, default 0.5), `decision` ({action, speed,
tier: names or codes; valid: bool}; default the trace's winner, valid),
`use_asp` (bool; default True when |b_v| > 0 or a query offset is given),
`use_kbm` (bool; default True when the plan has non-zero controls or residual),
`query_offset` (a dict from `decision_embedding_outputs(...)` for this
frame: {query_offset_norm, query_norm}, or None without ASP). Everything
else is copied under `provenance`.
"""

from __future__ import annotations

import json
import math
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from nsjax import io, kbm, types, viz, vocab
from nsjax.errors import UserError
from nsjax.model import start_state
from nsjax.reasoning.scene import scene_from_sample

SCHEMA_VERSION = "nsjax.explanation/1"
TRACE_FIELDS = ("facts", "objects", "fired_axioms", "suggestions", "winner", "overridden", "rejected_rules", "timing_ms")
# Consistency tolerance between Plan.chosen and baseline + residual of the chosen mode.
_TRAJECTORY_ATOL = 1e-4  # m

# (dotted path, accepted types); None in the types admits None.
_SCHEMA: tuple[tuple[str, tuple], ...] = (
    ("schema", (str,)),
    ("token", (str,)),
    ("frame", (dict,)),
    ("frame.index", (int,)),
    ("frame.scene_index", (int,)),
    ("frame.frame_index", (int,)),
    ("frame.timestamp", (float, int)),
    ("frame.command", (str,)),
    ("frame.ego_speed", (float, int, type(None))),
    ("frame.dt", (float, int)),
    ("perception", (dict,)),
    ("perception.facts", (list,)),
    ("perception.objects", (dict,)),
    ("perception.agents", (list,)),
    ("perception.map", (dict,)),
    ("reasoning", (dict,)),
    ("reasoning.fired_axioms", (list,)),
    ("reasoning.suggestions", (list,)),
    ("reasoning.caps", (list,)),
    ("reasoning.lowered_by", (list,)),
    ("reasoning.rejected_rules", (list,)),
    ("reasoning.demoted_rules", (list,)),
    ("reasoning.extractor", (dict, type(None))),
    ("reasoning.timing_ms", (dict,)),
    ("arbitration", (dict,)),
    ("arbitration.winner", (dict,)),
    ("arbitration.winner.source", (str,)),
    ("arbitration.winner.action", (str,)),
    ("arbitration.winner.speed", (str,)),
    ("arbitration.winner.tier", (str,)),
    ("arbitration.overridden", (list,)),
    ("arbitration.decision", (dict,)),
    ("arbitration.decision.action", (str,)),
    ("arbitration.decision.speed", (str,)),
    ("arbitration.decision.tier", (str,)),
    ("arbitration.decision.valid", (bool,)),
    ("decision_embedding", (dict,)),
    ("decision_embedding.used", (bool,)),
    ("decision_embedding.velocity_bias", (float, int)),
    ("decision_embedding.measured_initial_speed", (float, int)),
    ("decision_embedding.initial_speed", (float, int)),
    ("decision_embedding.query_offset_norm", (float, int, type(None))),
    ("decision_embedding.query_norm", (float, int, type(None))),
    ("decision_embedding.relative_query_offset", (float, int, type(None))),
    ("modes", (dict,)),
    ("modes.chosen", (int,)),
    ("modes.command", (str,)),
    ("modes.probabilities", (list,)),
    ("modes.trajectories", (list,)),
    ("controls", (dict,)),
    ("controls.mode", (int,)),
    ("controls.has_kbm", (bool,)),
    ("controls.acceleration", (list,)),
    ("controls.steering", (list,)),
    ("controls.min_acceleration", (float, int)),
    ("controls.max_acceleration", (float, int)),
    ("controls.max_abs_steering", (float, int)),
    ("controls.final_speed", (float, int)),
    ("baseline", (list,)),
    ("residual", (dict,)),
    ("residual.xy", (list,)),
    ("residual.max_norm", (float, int)),
    ("residual.mean_norm", (float, int)),
    ("trajectory", (list,)),
    ("ground_truth", (dict,)),
    ("ground_truth.xy", (list,)),
    ("ground_truth.valid", (list,)),
    ("ground_truth.l2", (list,)),
    ("action_prediction", (dict,)),
    ("action_prediction.action", (str,)),
    ("action_prediction.probabilities", (dict,)),
    ("provenance", (dict,)),
)
REQUIRED_FIELDS = tuple(p for p, _ in _SCHEMA)


class ExplanationError(UserError, ValueError):
    """An explanation or its inputs lack a field or disagree; the message names the field."""


# --- JSON conversion ---------------------------------------------------------------


def to_json_value(x):
    """Numpy / JAX scalars and arrays -> plain Python (lists, float, int, bool); NaN and inf -> None."""
    if isinstance(x, dict):
        return {str(k): to_json_value(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_json_value(v) for v in x]
    if isinstance(x, (str, type(None))):
        return x
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, (np.ndarray, jax.Array)):
        return to_json_value(np.asarray(x).tolist())
    raise ExplanationError(f"value of type {type(x).__name__} is not JSON-ready: {x!r}")


def _softmax(logits) -> np.ndarray:
    z = np.asarray(logits, np.float64)
    z = z - z.max()
    e = np.exp(z)
    return e / e.sum()


# --- the decision embedding's outputs (path 1 query offset, path 2 velocity bias) ----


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
        raise ExplanationError("decision_embedding_outputs: the planner has model.use_asp = False (no decision embedder)")
    if np.ndim(sample.command) != 1:
        raise ExplanationError(f"decision_embedding_outputs takes a batch (B,); sample.command has shape {np.shape(sample.command)}")
    graphdef, state = nnx.split(planner)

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

    b_v, offset, norm = jax.device_get(run(state, sample, decision))
    return {"velocity_bias": np.asarray(b_v), "query_offset_norm": np.asarray(offset), "query_norm": np.asarray(norm)}


def frame_query_offset(outputs: dict, i: int, mode: int) -> dict:
    """`extras["query_offset"]` for frame i of `decision_embedding_outputs` and its chosen mode."""
    return {"query_offset_norm": float(outputs["query_offset_norm"][i, mode]),
            "query_norm": float(outputs["query_norm"][i, mode])}


# --- building the explanation -------------------------------------------------------


def _check_single(sample: types.Sample, plan: types.Plan) -> None:
    if np.ndim(sample.command) != 0:
        raise ExplanationError(f"sample.command has shape {np.shape(sample.command)}: explain one frame "
                               "(index a batch with jax.tree.map(lambda x: x[i], batch))")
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


def build_explanation(sample: types.Sample, decision_trace: dict, plan: types.Plan, *, token: str,
                      extras: dict | None = None) -> dict:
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
    if not np.allclose(chosen, baseline + residual, atol=_TRAJECTORY_ATOL):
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


# --- validation -------------------------------------------------------------------------


def _get(d: dict, path: str):
    node = d
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ExplanationError(f"explanation lacks field {path!r}")
        node = node[part]
    return node


def _points(value, path: str, t: int | None) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ExplanationError(f"explanation field {path!r} is not a list of numbers ({e})") from None
    if a.ndim != 2 or a.shape[-1] != 2 or (t is not None and a.shape[0] != t):
        raise ExplanationError(f"explanation field {path!r} has shape {a.shape}; expected (T={t}, 2)")
    return a


def validate_explanation(d: dict) -> dict:
    """Checks an explanation against the schema; returns it. ExplanationError names the field at fault.

    Beyond presence and types: the schema version, vocabulary names, shapes
    (T steps, M modes) and trajectory == baseline + residual.
    """
    if not isinstance(d, dict):
        raise ExplanationError(f"explanation must be a dict, got {type(d).__name__}")
    for path, kinds in _SCHEMA:
        v = _get(d, path)
        # bool is an int subclass: accept it only where bool is asked for.
        if not isinstance(v, kinds) or (isinstance(v, bool) and bool not in kinds):
            names = " or ".join("null" if k is type(None) else k.__name__ for k in kinds)
            raise ExplanationError(f"explanation field {path!r} must be {names}, got {type(v).__name__}")
    if d["schema"] != SCHEMA_VERSION:
        raise ExplanationError(f"explanation field 'schema' is {d['schema']!r}; expected {SCHEMA_VERSION!r}")
    for path, kind in (("frame.command", "command"), ("modes.command", "command"),
                       ("arbitration.winner.action", "action"), ("arbitration.winner.speed", "speed"),
                       ("arbitration.winner.tier", "rule_type"), ("arbitration.decision.action", "action"),
                       ("arbitration.decision.speed", "speed"), ("arbitration.decision.tier", "rule_type"),
                       ("action_prediction.action", "action")):
        try:
            vocab.code(kind, _get(d, path))
        except ValueError as e:
            raise ExplanationError(f"explanation field {path!r}: {e}") from None
    traj = _points(d["trajectory"], "trajectory", None)
    t = traj.shape[0]
    base = _points(d["baseline"], "baseline", t)
    res = _points(d["residual"]["xy"], "residual.xy", t)
    _points(d["ground_truth"]["xy"], "ground_truth.xy", t)
    for path in ("controls.acceleration", "controls.steering", "ground_truth.valid", "ground_truth.l2"):
        if len(_get(d, path)) != t:
            raise ExplanationError(f"explanation field {path!r} has {len(_get(d, path))} entries; expected T={t}")
    if not np.allclose(traj, base + res, atol=_TRAJECTORY_ATOL):
        raise ExplanationError("explanation field 'trajectory' is not baseline + residual.xy")
    m = len(d["modes"]["probabilities"])
    trajs = np.asarray(d["modes"]["trajectories"], np.float64)
    if trajs.shape != (m, t, 2):
        raise ExplanationError(f"explanation field 'modes.trajectories' has shape {trajs.shape}; expected (M={m}, T={t}, 2)")
    if not 0 <= d["modes"]["chosen"] < m:
        raise ExplanationError(f"explanation field 'modes.chosen' = {d['modes']['chosen']} out of range [0, {m})")
    for i, s in enumerate(d["reasoning"]["suggestions"]):
        for f in ("source", "action", "speed", "tier"):
            if f not in s:
                raise ExplanationError(f"explanation field 'reasoning.suggestions[{i}]' lacks {f!r}")
    return d


# --- the chain in words -----------------------------------------------------------------

_OBJECT = re.compile(r"^object\((\d+),(\w+),(-?\d+),(-?\d+),(-?\d+),(\w+),(\w+),(\w+)\)\.?$")


def _fact_words(atom: str, objects: dict) -> str:
    m = _OBJECT.match(atom.replace(" ", ""))
    if not m:
        return atom
    slot, cat, dist, speed, heading, rel, attr, ttc = m.groups()
    name = objects.get(slot, slot)
    ttc_s = "no TTC" if ttc == "none" else f"TTC {int(ttc) / 10:.1f} s"
    return f"#{slot} ({name}): {cat} {dist} m {rel.replace('_', '-')}, {speed} m/s, heading {heading} deg, {attr}, {ttc_s}"


def _suggestion_words(s: dict) -> str:
    return f"{s['source']} -> {s['action']}/{s['speed']} [{s['tier']}]"


def describe(explanation: dict, *, max_facts: int = 12) -> list[str]:
    """The reasoning chain in words, one line per item (headings end with ':')."""
    d = explanation
    f, p, r, a, e, c = (d["frame"], d["perception"], d["reasoning"], d["arbitration"], d["decision_embedding"],
                        d["controls"])
    ego = "unknown (no ego status)" if f["ego_speed"] is None else f"{f['ego_speed']:.2f} m/s"
    lines = [f"Frame {d['token']} (scene {f['scene_index']}, frame {f['frame_index']}); "
             f"command {f['command']}; ego speed {ego}.", ""]
    facts = p["facts"]
    lines.append(f"1. PERCEIVED: {len(p['agents'])} agents, {len(facts)} facts:")
    lines += ["   " + _fact_words(x, p["objects"]) for x in facts[:max_facts]]
    if len(facts) > max_facts:
        lines.append(f"   ... and {len(facts) - max_facts} more facts")
    lines.append(f"2. FIRED AXIOMS: {', '.join(r['fired_axioms']) or 'none'}")
    if r["caps"]:
        lines.append("   speed caps: " + ", ".join(f"{x['axiom']} <= {x['max_speed']}" for x in r["caps"]))
    if r["lowered_by"]:
        lines.append("   speed lowered by: " + ", ".join(r["lowered_by"]))
    lines.append(f"3. SUGGESTIONS ({len(r['suggestions'])}):")
    lines += ["   " + _suggestion_words(s) for s in r["suggestions"]]
    for x in r["rejected_rules"]:
        lines.append(f"   rejected rule: {x['rule']}  ({x['reason']})")
    for x in r["demoted_rules"]:
        lines.append(f"   demoted rule: {x.get('rule', x)}")
    w, dec = a["winner"], a["decision"]
    lines.append(f"4. WINNER: {_suggestion_words(w)}; decision {dec['action']}/{dec['speed']} [{dec['tier']}]"
                 + ("" if dec["valid"] else " (invalid: not used)"))
    for o in a["overridden"]:
        lines.append(f"   overrode {_suggestion_words(o['suggestion'])}: {o['reason']}")
    if e["used"]:
        q = ("n/a" if e["query_offset_norm"] is None else
             f"{e['query_offset_norm']:.3f}" + ("" if e["relative_query_offset"] is None
                                                  else f" ({100 * e['relative_query_offset']:.1f}% of ||Q_plan||)"))
        lines.append(f"5. DECISION EMBEDDING: velocity bias b_v = {e['velocity_bias']:+.2f} m/s "
                     f"(v0 {e['measured_initial_speed']:.2f} -> v0' {e['initial_speed']:.2f} m/s); "
                     f"query offset ||d|| = {q}")
    else:
        lines.append(f"5. DECISION EMBEDDING: not used (model.use_asp off); v0' = {e['initial_speed']:.2f} m/s")
    pm = d["modes"]["probabilities"][d["modes"]["chosen"]]
    if c["has_kbm"]:
        lines.append(f"6. CONTROLS (mode {c['mode']}, p={pm:.2f}): a in [{c['min_acceleration']:+.2f}, "
                     f"{c['max_acceleration']:+.2f}] m/s^2, |delta| <= {np.degrees(c['max_abs_steering']):.1f} deg, "
                     f"speed at horizon {c['final_speed']:.2f} m/s")
    else:
        lines.append(f"6. CONTROLS: none (model.use_kbm off: direct regression, mode {c['mode']}, p={pm:.2f})")
    rs = d["residual"]
    end = d["trajectory"][-1]
    lines.append(f"7. RESIDUAL: max {rs['max_norm']:.3f} m, mean {rs['mean_norm']:.3f} m over the horizon")
    l2 = [x for x in d["ground_truth"]["l2"] if x is not None]
    gt = f"; L2 to GT mean {np.mean(l2):.2f} m, final {d['ground_truth']['l2'][-1]:.2f} m" if l2 and d["ground_truth"]["l2"][-1] is not None else ""
    lines.append(f"8. FINAL TRAJECTORY: ends at x {end[0]:.1f} m, y {end[1]:+.1f} m{gt}")
    ap = d["action_prediction"]
    lines.append(f"   auxiliary action head: {ap['action']} (p={ap['probabilities'][ap['action']]:.2f})")
    return lines


# --- rule reports over many frames ----------------------------------------------------------


def _source_key(source: str, origin: str | None) -> tuple[str, str]:
    kind, _, name = source.partition(":")
    # Extracted rules are numbered per frame (r1, r2, ...): count them by where they came from.
    return ("axioms", name) if kind == "axiom" else ("extracted_rules", origin or "unknown")


def rule_report(traces) -> dict:
    """How often each axiom (and each extractor's rules) fired, won or was overridden, over many traces.

    Args:
      traces: iterable of `nsjax.reasoning.Decision.trace` dicts.
    Returns JSON-ready {"frames": N, "axioms": {name: {fired, suggested, won, overridden}},
    "extracted_rules": {origin: {suggested, won, overridden, rejected, demoted}},
    "winners": {source: n}, "winner_tiers": {tier: n}}; counts are frames.
    """
    axioms: dict = {}
    rules: dict = {}
    winners: dict = {}
    tiers = {t: 0 for t in vocab.RULE_TYPES}
    zero_axiom = lambda: {"fired": 0, "suggested": 0, "won": 0, "overridden": 0}  # noqa: E731
    zero_rule = lambda: {"suggested": 0, "won": 0, "overridden": 0, "rejected": 0, "demoted": 0}  # noqa: E731
    n = 0
    for i, trace in enumerate(traces):
        for f in ("fired_axioms", "suggestions", "winner", "overridden"):
            if f not in trace:
                raise ExplanationError(f"trace {i} lacks field {f!r}")
        n += 1
        origin = {s["source"]: s.get("origin") for s in trace["suggestions"]}
        table = lambda kind: axioms if kind == "axioms" else rules  # noqa: E731
        zero = lambda kind: zero_axiom() if kind == "axioms" else zero_rule()  # noqa: E731

        def bump(source, field, seen):
            kind, key = _source_key(source, origin.get(source))
            if (kind, key, field) in seen:  # count frames, not suggestions
                return
            seen.add((kind, key, field))
            table(kind).setdefault(key, zero(kind))[field] += 1

        seen: set = set()
        for name in trace["fired_axioms"]:
            bump(f"axiom:{name}", "fired", seen)
        for s in trace["suggestions"]:
            bump(s["source"], "suggested", seen)
        bump(trace["winner"]["source"], "won", seen)
        for o in trace["overridden"]:
            bump(o["suggestion"]["source"], "overridden", seen)
        for field, key in (("rejected", "rejected_rules"), ("demoted", "demoted_rules")):
            sources = {r.get("source", "unknown") for r in trace.get(key, [])}
            for src in sources:
                rules.setdefault(src, zero_rule())[field] += 1
        kind, key = _source_key(trace["winner"]["source"], origin.get(trace["winner"]["source"]))
        w = f"axiom:{key}" if kind == "axioms" else f"rule:{key}"
        winners[w] = winners.get(w, 0) + 1
        tiers[trace["winner"]["tier"]] = tiers.get(trace["winner"]["tier"], 0) + 1
    return {"frames": n, "axioms": dict(sorted(axioms.items())), "extracted_rules": dict(sorted(rules.items())),
            "winners": dict(sorted(winners.items(), key=lambda kv: -kv[1])), "winner_tiers": tiers}


# --- one frame end to end, and writing it ------------------------------------------------------


def decision_from_trace(trace: dict) -> types.Decision:
    """The arbitrated Decision (no batch dims) of a trace's winner, in `vocab` codes."""
    w = trace["winner"]
    return types.Decision(action=np.int32(vocab.code("action", w["action"])), speed=np.int32(vocab.code("speed", w["speed"])),
                          tier=np.int32(vocab.code("rule_type", w["tier"])), valid=np.bool_(True))


def explain_frame(planner, sample: types.Sample, decision_trace: dict, *, token: str,
                  decision: types.Decision | None = None, extras: dict | None = None) -> tuple[dict, types.Plan]:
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
    plan = jax.jit(lambda st, s, d: nnx.merge(graphdef, st)(s, d, deterministic=True))(state, batch, dec)
    plan = jax.tree.map(lambda x: np.asarray(x)[0], jax.device_get(plan))
    use_asp = bool(getattr(planner, "use_asp", False))
    extras = dict(extras or {})
    extras.setdefault("dt", float(planner.dt))
    extras.setdefault("use_asp", use_asp)
    extras.setdefault("use_kbm", bool(planner.heads.use_kbm))
    extras.setdefault("decision", {"action": int(decision.action), "speed": int(decision.speed),
                                   "tier": int(decision.tier), "valid": bool(decision.valid)})
    if use_asp:
        out = decision_embedding_outputs(planner, batch, dec)
        extras.setdefault("query_offset", frame_query_offset(out, 0, int(plan.chosen_mode)))
    return build_explanation(sample, decision_trace, plan, token=token, extras=extras), plan


def write_explanation(explanation: dict, sample: types.Sample, plan: types.Plan, out_dir, *, stem: str | None = None,
                      config=None) -> dict:
    """Writes `<stem>.json` and `<stem>.png` (the explanation figure) atomically; prints and returns their paths."""
    validate_explanation(explanation)
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # A token becomes part of a file name: keep it to safe characters.
    stem = stem or "explain_" + re.sub(r"[^A-Za-z0-9._-]", "_", explanation["token"])
    json_path = out_dir / f"{stem}.json"
    io.write_text(json_path, json.dumps(explanation, indent=1, allow_nan=False) + "\n")
    print(f"wrote {json_path} (explanation of {explanation['token']}, schema {explanation['schema']})")
    fig = viz.explanation_figure(explanation, sample, plan, chain=describe(explanation), config=config)
    png_path = viz.save_figure(fig, out_dir / f"{stem}.png")
    return {"json": json_path, "png": png_path}
