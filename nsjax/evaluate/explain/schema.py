"""The explanation's JSON schema, its validator and the conversion to JSON-ready values.

`FIELDS` is the one definition of the schema: `validate_explanation` checks a
dict against it (presence and types, then the cross-field facts: schema
version, vocabulary names, shapes, trajectory = baseline + residual) and
docs/explanation.md is generated from it (`schema_markdown`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from nsjax import vocab
from nsjax.errors import UserError

SCHEMA_VERSION = "nsjax.explanation/1"
TRACE_FIELDS = (
    "facts",
    "objects",
    "fired_axioms",
    "suggestions",
    "winner",
    "overridden",
    "rejected_rules",
    "timing_ms",
)
# Consistency tolerance between Plan.chosen and baseline + residual of the chosen mode.
TRAJECTORY_ATOL = 1e-4  # m

NONE = type(None)
NUMBER = (float, int)


@dataclasses.dataclass(frozen=True)
class Field:
    """One field of the explanation JSON: its dotted path, the accepted types and what it holds (with units)."""

    path: str
    types: tuple
    doc: str = ""


# The one definition of the schema: validate_explanation checks against it and docs/explanation.md is generated
# from it (`schema_markdown`; tests/test_explain.py keeps the two equal). Units: ego frame m, m/s, m/s^2, rad, s.
FIELDS: tuple[Field, ...] = (
    Field("schema", (str,), "SCHEMA_VERSION"),
    Field("token", (str,), "sample token"),
    Field("frame", (dict,), "the frame"),
    Field("frame.index", (int,), "position in the store"),
    Field("frame.scene_index", (int,), "scene of the store"),
    Field("frame.frame_index", (int,), "keyframe within the scene"),
    Field("frame.timestamp", NUMBER, "s"),
    Field("frame.command", (str,), "navigation command (vocab.COMMANDS)"),
    Field("frame.ego_speed", NUMBER + (NONE,), "m/s; None where the sample has no ego status"),
    Field("frame.dt", NUMBER, "s between trajectory steps"),
    Field("perception", (dict,), "what the reasoning engine was given"),
    Field("perception.facts", (list,), "ASP atoms given to Clingo"),
    Field("perception.objects", (dict,), "fact slot -> object id"),
    Field(
        "perception.agents",
        (list,),
        "[{id, category, x, y, vx, vy, length, width, yaw}], the scene contract of nsjax.reasoning.scene",
    ),
    Field("perception.map", (dict,), "{left_lane_free, right_lane_free: bool}"),
    Field("reasoning", (dict,), "what the engine derived"),
    Field("reasoning.fired_axioms", (list,), "names of the axioms whose bodies held"),
    Field("reasoning.suggestions", (list,), "[{source, action, speed, tier, rule?, origin?}]"),
    Field("reasoning.caps", (list,), "[{axiom, max_speed}]"),
    Field("reasoning.lowered_by", (list,), "axioms that lowered the winner's speed"),
    Field("reasoning.rejected_rules", (list,), "[{rule, reason, source?}] scene rules the validator refused"),
    Field("reasoning.demoted_rules", (list,), "scene rules moved to a lower tier"),
    Field("reasoning.extractor", (dict, NONE), "the rule extractor's record (source, fallback, timing), or None"),
    Field("reasoning.timing_ms", (dict,), "stage -> ms"),
    Field("arbitration", (dict,), "the five-tier arbitration"),
    Field("arbitration.winner", (dict,), "the winning suggestion"),
    Field("arbitration.winner.source", (str,), "axiom:NAME or rule:ID"),
    Field("arbitration.winner.action", (str,), "vocab.ACTIONS"),
    Field("arbitration.winner.speed", (str,), "vocab.SPEEDS"),
    Field("arbitration.winner.tier", (str,), "vocab.RULE_TYPES"),
    Field("arbitration.overridden", (list,), "[{suggestion, lost_to, reason}]"),
    Field("arbitration.decision", (dict,), "what the planner was conditioned on"),
    Field("arbitration.decision.action", (str,), "vocab.ACTIONS"),
    Field("arbitration.decision.speed", (str,), "vocab.SPEEDS"),
    Field("arbitration.decision.tier", (str,), "vocab.RULE_TYPES"),
    Field("arbitration.decision.valid", (bool,), "False where no decision was found for the token"),
    Field("decision_embedding", (dict,), "what the decision did to the planner"),
    Field("decision_embedding.used", (bool,), "model.use_asp"),
    Field("decision_embedding.velocity_bias", NUMBER, "m/s, b_v (Plan.velocity_bias)"),
    Field("decision_embedding.measured_initial_speed", NUMBER, "m/s, v0"),
    Field("decision_embedding.initial_speed", NUMBER, "m/s, v0' = v0 + b_v"),
    Field(
        "decision_embedding.query_offset_norm",
        NUMBER + (NONE,),
        "||Q'_plan - Q_plan||_2 of the chosen mode's query (path 1), or None",
    ),
    Field("decision_embedding.query_norm", NUMBER + (NONE,), "||Q_plan||_2 of that query, or None"),
    Field("decision_embedding.relative_query_offset", NUMBER + (NONE,), "their ratio, or None"),
    Field("modes", (dict,), "the planner's modes"),
    Field("modes.chosen", (int,), "the mode the scorer picked for the command"),
    Field("modes.command", (str,), "the command of the chosen mode"),
    Field("modes.probabilities", (list,), "[M] softmax of Plan.mode_logits"),
    Field("modes.trajectories", (list,), "[M][T][2] m"),
    Field("controls", (dict,), "the bicycle model's controls of the chosen mode"),
    Field("controls.mode", (int,), "the chosen mode"),
    Field("controls.has_kbm", (bool,), "model.use_kbm"),
    Field("controls.acceleration", (list,), "[T] m/s^2"),
    Field("controls.steering", (list,), "[T] rad"),
    Field("controls.min_acceleration", NUMBER, "m/s^2"),
    Field("controls.max_acceleration", NUMBER, "m/s^2"),
    Field("controls.max_abs_steering", NUMBER, "rad"),
    Field("controls.final_speed", NUMBER, "m/s, v0' + sum a dt: the KBM's speed at the horizon"),
    Field("baseline", (list,), "[T][2] m, the chosen mode's KBM rollout"),
    Field("residual", (dict,), "the bounded residual added to the rollout"),
    Field("residual.xy", (list,), "[T][2] m"),
    Field("residual.max_norm", NUMBER, "m"),
    Field("residual.mean_norm", NUMBER, "m"),
    Field("trajectory", (list,), "[T][2] m, the final plan = baseline + residual (Plan.chosen)"),
    Field("ground_truth", (dict,), "the logged future"),
    Field("ground_truth.xy", (list,), "[T][2] m"),
    Field("ground_truth.valid", (list,), "[T] bool"),
    Field("ground_truth.l2", (list,), "[T] m, None where invalid"),
    Field("action_prediction", (dict,), "the auxiliary action head"),
    Field("action_prediction.action", (str,), "vocab.ACTIONS"),
    Field("action_prediction.probabilities", (dict,), "action -> probability"),
    Field(
        "provenance", (dict,), "every `extras` entry not consumed (checkpoint step, config flags, data manifest, ...)"
    ),
)
REQUIRED_FIELDS = tuple(f.path for f in FIELDS)


class ExplanationError(UserError, ValueError):
    """An explanation or its inputs lack a field or disagree; the message names the field."""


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


# --- validation -------------------------------------------------------------------------


def field(d: dict, path: str):
    """The value at a dotted `path` of an explanation; ExplanationError naming the path when it is missing."""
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
    for f in FIELDS:
        v = field(d, f.path)
        # bool is an int subclass: accept it only where bool is asked for.
        if not isinstance(v, f.types) or (isinstance(v, bool) and bool not in f.types):
            names = " or ".join("null" if k is NONE else k.__name__ for k in f.types)
            raise ExplanationError(f"explanation field {f.path!r} must be {names}, got {type(v).__name__}")
    if d["schema"] != SCHEMA_VERSION:
        raise ExplanationError(f"explanation field 'schema' is {d['schema']!r}; expected {SCHEMA_VERSION!r}")
    for path, kind in (
        ("frame.command", "command"),
        ("modes.command", "command"),
        ("arbitration.winner.action", "action"),
        ("arbitration.winner.speed", "speed"),
        ("arbitration.winner.tier", "rule_type"),
        ("arbitration.decision.action", "action"),
        ("arbitration.decision.speed", "speed"),
        ("arbitration.decision.tier", "rule_type"),
        ("action_prediction.action", "action"),
    ):
        try:
            vocab.code(kind, field(d, path))
        except ValueError as e:
            raise ExplanationError(f"explanation field {path!r}: {e}") from None
    traj = _points(d["trajectory"], "trajectory", None)
    t = traj.shape[0]
    base = _points(d["baseline"], "baseline", t)
    res = _points(d["residual"]["xy"], "residual.xy", t)
    _points(d["ground_truth"]["xy"], "ground_truth.xy", t)
    for path in ("controls.acceleration", "controls.steering", "ground_truth.valid", "ground_truth.l2"):
        if len(field(d, path)) != t:
            raise ExplanationError(f"explanation field {path!r} has {len(field(d, path))} entries; expected T={t}")
    if not np.allclose(traj, base + res, atol=TRAJECTORY_ATOL):
        raise ExplanationError("explanation field 'trajectory' is not baseline + residual.xy")
    m = len(d["modes"]["probabilities"])
    trajs = np.asarray(d["modes"]["trajectories"], np.float64)
    if trajs.shape != (m, t, 2):
        raise ExplanationError(
            f"explanation field 'modes.trajectories' has shape {trajs.shape}; expected (M={m}, T={t}, 2)"
        )
    if not 0 <= d["modes"]["chosen"] < m:
        raise ExplanationError(f"explanation field 'modes.chosen' = {d['modes']['chosen']} out of range [0, {m})")
    for i, s in enumerate(d["reasoning"]["suggestions"]):
        for f in ("source", "action", "speed", "tier"):
            if f not in s:
                raise ExplanationError(f"explanation field 'reasoning.suggestions[{i}]' lacks {f!r}")
    return d


# --- the chain in words -----------------------------------------------------------------


def _type_names(types: tuple) -> str:
    return " | ".join(
        "null"
        if t is NONE
        else {
            "str": "string",
            "int": "integer",
            "float": "number",
            "bool": "boolean",
            "dict": "object",
            "list": "array",
        }[t.__name__]
        for t in types
    )


def schema_markdown() -> str:
    """docs/explanation.md: the schema's fields as a table, generated from `FIELDS`."""
    lines = [
        "# The explanation JSON (`nsjax explain`)",
        "",
        f"Schema `{SCHEMA_VERSION}`, one JSON object per explained frame (`nsjax/evaluate/explain/`). Generated from",
        "`nsjax.evaluate.explain.schema.FIELDS`, which `validate_explanation` checks against; do not edit by hand",
        "(`python -m nsjax.evaluate.explain.schema > docs/explanation.md`). Units: ego frame metres, m/s, m/s^2,",
        "rad, seconds; NaN is written as null. Beyond the fields' presence and types, validation checks the schema",
        "version, vocabulary names, the T steps and M modes of every trajectory, and trajectory = baseline + residual.",
        "",
        "| field | type | what |",
        "| --- | --- | --- |",
    ]
    lines += [f"| `{f.path}` | {_type_names(f.types)} | {f.doc} |" for f in FIELDS]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(schema_markdown(), end="")
