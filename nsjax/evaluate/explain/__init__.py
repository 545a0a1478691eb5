"""The explanation of one planned frame: the whole chain from perception to trajectory, JSON-ready.

    ex, plan = explain_frame(planner, sample, decision.trace, token=token, extras={"checkpoint_step": step})
    write_explanation(ex, sample, plan, out_dir)     # <stem>.json + <stem>.png, atomic, printed
    print("\n".join(describe(ex)))                  # the chain in words
    rule_report(traces)                              # per-axiom fired / won / overridden counts

`build_explanation(sample, decision_trace, plan, token=..., extras=...)`
returns a dict of plain Python values (str, int, float, bool, None, lists,
dicts; NaN becomes None) with the schema `SCHEMA_VERSION`, whose fields,
types and units are docs/explanation.md (generated from `schema.FIELDS`).
Parts: `schema` (the fields, validation, JSON conversion), `build` (the
planner's decision embedding, the explanation of one frame), `report` (the
chain in words, rule reports, writing JSON + figure).

`extras` keys consumed: `dt` (s, default 0.5), `decision` ({action, speed,
tier: names or codes; valid: bool}; default the trace's winner, valid),
`use_asp` (bool; default True when |b_v| > 0 or a query offset is given),
`use_kbm` (bool; default True when the plan has non-zero controls or residual),
`query_offset` (a dict from `decision_embedding_outputs(...)` for this
frame: {query_offset_norm, query_norm}, or None without ASP). Everything
else is copied under `provenance`.
"""

from nsjax.evaluate.explain.build import (
    build_explanation,
    decision_at,
    decision_embedding_outputs,
    decision_from_trace,
    explain_frame,
    frame_query_offset,
    trace_with_facts,
)
from nsjax.evaluate.explain.report import describe, rule_report, write_explanation
from nsjax.evaluate.explain.schema import (
    REQUIRED_FIELDS,
    SCHEMA_VERSION,
    TRACE_FIELDS,
    ExplanationError,
    field,
    to_json_value,
    validate_explanation,
)

__all__ = [
    "REQUIRED_FIELDS",
    "SCHEMA_VERSION",
    "TRACE_FIELDS",
    "ExplanationError",
    "build_explanation",
    "decision_at",
    "decision_embedding_outputs",
    "decision_from_trace",
    "describe",
    "explain_frame",
    "field",
    "frame_query_offset",
    "rule_report",
    "to_json_value",
    "trace_with_facts",
    "validate_explanation",
    "write_explanation",
]
