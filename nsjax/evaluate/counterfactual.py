"""Counterfactual reasoning: re-decide frames with one safety axiom removed.

    reasoner = ablated_reasoner(config.reasoning, "emergency_brake")   # a nsjax.reasoning.Reasoner
    codes, traces = redecide(store, reasoner)                           # (3, N) action/speed/tier codes

An axiom of `nsjax/reasoning/axioms/*.lp` is a set of rules whose heads are
`fired(Name)`, `acand(Name, ...)` (its suggestion) or `cap(Name, ...)` (a
speed cap). Removing exactly those rules from the static base removes the
axiom everywhere it acts: it no longer fires, suggests, bounds the speed
allowance, or appears in the trace; everything else (the other axioms, the
arbitration, the extracted rules' validation) is untouched. The rules are
filtered on clingo's own AST, not on text, so formatting cannot fool it.

The reasoning engine has no switch for this (see the final report of the
evaluation helper): `AblatedEngine` swaps the base program the engine
grounds, and `ablated_reasoner` installs it into a stock `Reasoner`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
import time

import numpy as np

from clingo import ast as clingo_ast

from nsjax import io, vocab
from nsjax.data import decisions as dstore
from nsjax.errors import UserError
from nsjax.evaluate import explain
from nsjax.evaluate.scoring import decisions_from_codes, plan_all, score, take
from nsjax.reasoning import Reasoner, engine as engine_mod, precompute

AXIOM_HEADS = ("fired", "acand", "cap")  # predicates whose first argument names the axiom
# The default axiom keeps every arbitration level non-empty (arbitration.lp): it cannot go.
PROTECTED_AXIOMS = ("default",)


class AxiomError(UserError, ValueError):
    """An axiom name that the base program does not define, or one that cannot be disabled."""


def _head_axiom(stmt) -> str | None:
    """The axiom a rule belongs to (first argument of a fired/acand/cap head), or None."""
    if stmt.ast_type != clingo_ast.ASTType.Rule:
        return None
    head = stmt.head
    if head.ast_type != clingo_ast.ASTType.Literal or head.atom.ast_type != clingo_ast.ASTType.SymbolicAtom:
        return None
    sym = head.atom.symbol
    if sym.ast_type != clingo_ast.ASTType.Function or sym.name not in AXIOM_HEADS or not sym.arguments:
        return None
    first = sym.arguments[0]
    if first.ast_type == clingo_ast.ASTType.Variable:
        return None  # a generic rule (e.g. fired(N) :- cap(N, _)) belongs to no single axiom
    return str(first)


def _statements(program: str) -> list:
    out: list = []
    clingo_ast.parse_string(program, out.append)
    return out


@functools.lru_cache(maxsize=4)
def _axiom_names_of(program: str) -> tuple[str, ...]:
    return tuple(sorted({a for a in map(_head_axiom, _statements(program)) if a is not None}))


def axiom_names(config) -> tuple[str, ...]:
    """Every axiom the static base defines under the `reasoning` config (sorted)."""
    return _axiom_names_of(engine_mod.base_program(config))


def ablate_program(program: str, disabled) -> str:
    """`program` without the rules of the `disabled` axioms; AxiomError for an unknown or protected name."""
    disabled = tuple(disabled)
    known = _axiom_names_of(program)
    for name in disabled:
        if name in PROTECTED_AXIOMS:
            raise AxiomError(f"axiom {name!r} cannot be disabled: the arbitration needs it to always have a candidate")
        if name not in known:
            raise AxiomError(f"unknown axiom {name!r}; the base defines: {', '.join(known)}")
    kept = [str(s) for s in _statements(program) if _head_axiom(s) not in disabled]
    return "\n".join(kept) + "\n"


def check_axiom(config, name: str) -> None:
    """AxiomError unless `name` is an axiom of the static base under `config` (the `reasoning` section) that can go."""
    ablate_program(engine_mod.base_program(config), (name,))


class AblatedEngine(engine_mod.Engine):
    """`nsjax.reasoning.engine.Engine` whose static base lacks the `disabled` axioms."""

    def __init__(self, config, *, disabled, extra_base: str = ""):
        self.disabled = tuple(disabled)
        super().__init__(config, extra_base=extra_base)  # an unknown axiom raises in base_program(), before grounding

    def base_program(self) -> str:
        return ablate_program(super().base_program(), self.disabled)


def ablated_reasoner(config, disabled, extractor: str = "template"):
    """A `nsjax.reasoning.Reasoner` deciding without the `disabled` axiom(s) (a name or a sequence)."""
    disabled = (disabled,) if isinstance(disabled, str) else tuple(disabled)
    reasoner = Reasoner(config, extractor)
    reasoner.engine = AblatedEngine(reasoner.config, disabled=disabled)
    return reasoner


def redecide(store, reasoner, *, extractor: str = "template", progress: bool = True):
    """Decides every sample of `store` with `reasoner`: ((3, N) int32 action/speed/tier codes, [N] traces)."""
    from tqdm.auto import tqdm

    settings = precompute.Settings(extractor=extractor, traces=True)
    with tqdm(total=len(store), desc="counterfactual decide", unit="frame", disable=not progress) as bar:
        codes, _, lines = precompute.run_unit(
            store, reasoner, 0, len(store), settings, None, on_frame=lambda: bar.update(1)
        )
    return codes, [json.loads(line)["trace"] for line in lines]


# --- counterfactual evaluation ------------------------------------------------------------------

_COMPARED = ("l2_1s", "l2_2s", "l2_3s", "l2_avg", "col_1s", "col_2s", "col_3s", "col_avg")  # per-frame metrics
_SPLIT_WIDE = _COMPARED + ("tpc_1s", "tpc_2s", "tpc_3s", "tpc_avg", "tpc_scene_avg", "uniad_l2_3s", "uniad_col_3s")


def _subset_metrics(config, samples, pred, mask) -> dict | None:
    """L2 / collision (stp3) on the frames of `mask`; None where none of them has a fully valid GT future.

    TPC is left out: it compares consecutive frames, which a subset does not have.
    """
    idx = np.flatnonzero(mask)
    if len(idx) == 0 or not np.asarray(samples.future.valid)[idx].all(axis=1).any():
        return None
    s = take(samples, idx)
    r = score(config, s, np.asarray(pred)[idx])
    return {k: r[k] for k in _COMPARED}


def _delta(after: dict | None, before: dict | None, keys) -> dict | None:
    if after is None or before is None:
        return None
    return {k: after[k] - before[k] for k in keys}


@dataclasses.dataclass(frozen=True)
class Counterfactual:
    """The split re-decided and re-planned without one axiom, before anything is written (`write_counterfactual`).

    Attributes:
      summary: the JSON-ready `counterfactual` entry of metrics.json, less where its files went ("written").
      tokens: (N,) sample tokens in store order.
      codes: (3, N) int32 action / speed / tier codes of `nsjax.vocab` decided without the axiom.
      traces: the N decision traces (`nsjax.reasoning.Decision.trace` dicts) of those decisions.
      chosen: (N, T, 2) m, the plans conditioned on them; chosen_mode (N,) their modes.
      changed: (N,) bool, the decision's action or speed differs from the original one.
      plan_change_m: (N,) m, the largest change of each frame's plan.
      extractor: the rule extractor the reasoner ran (recorded in the decisions' manifest).
    """

    summary: dict
    tokens: list
    codes: np.ndarray
    traces: list
    chosen: np.ndarray
    chosen_mode: np.ndarray
    changed: np.ndarray
    plan_change_m: np.ndarray
    extractor: str


def _axiom_frames(traces, tokens, axiom: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(fired, won): (N,) bool where `axiom` fired / won in the original traces; (None, None) without traces."""
    if traces is None:
        return None, None
    fired = np.array([axiom in traces.get(t, {}).get("fired_axioms", []) for t in tokens])
    won = np.array([traces.get(t, {}).get("winner", {}).get("source") == f"axiom:{axiom}" for t in tokens])
    return fired, won


def _transitions(decisions, codes, changed) -> dict:
    """{"action/speed -> action/speed": frames} of the changed decisions, most frequent first."""
    counts: dict = {}
    for i in np.flatnonzero(changed):
        key = (
            f"{vocab.ACTIONS[decisions.action[i]]}/{vocab.SPEEDS[decisions.speed[i]]} -> "
            f"{vocab.ACTIONS[codes[0, i]]}/{vocab.SPEEDS[codes[1, i]]}"
        )
        counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: -kv[1]))


def evaluate_disabled(
    config, model, store, samples, decisions, plans, traces, *, axiom: str, batch_size: int, base: dict, forward=None
) -> Counterfactual:
    """Re-decides the split without `axiom`, re-plans it, and compares with the original decisions' plans.

    "Mattered" frames are those whose decision (action or speed) changed
    without the axiom; the metrics are compared there (L2 and collision
    per frame) and over the whole split (every metric, TPC included).
    Writes nothing: `write_counterfactual` writes its folder.
    """
    extractor = str(config.inputs.extractor)
    reasoner = ablated_reasoner(config.reasoning, axiom, extractor)
    t0 = time.perf_counter()
    codes, cf_traces = redecide(store, reasoner, extractor=extractor)
    decide_s = time.perf_counter() - t0
    cf_plans, _ = plan_all(model, samples, decisions_from_codes(codes), batch_size=batch_size, forward=forward)
    before, after = np.asarray(plans["chosen"]), np.asarray(cf_plans["chosen"])
    changed = (codes[0] != np.asarray(decisions.action)) | (codes[1] != np.asarray(decisions.speed))
    moved = np.abs(after - before).max(axis=(1, 2))  # m, largest change of each frame's plan
    tokens = [str(t) for t in store.tokens]
    fired, won = _axiom_frames(traces, tokens, axiom)
    full_after = score(config, samples, after)
    full_after.pop("_provenance")
    sub_before = _subset_metrics(config, samples, before, changed)
    sub_after = _subset_metrics(config, samples, after, changed)
    summary = {
        "axiom": axiom,
        "frames": len(tokens),
        "fired_frames": None if fired is None else int(fired.sum()),
        "won_frames": None if won is None else int(won.sum()),
        "mattered_frames": int(changed.sum()),  # the decision changed without the axiom
        "plan_changed_frames": int((moved > 1e-6).sum()),
        "mean_plan_change_m": float(moved[changed].mean()) if changed.any() else 0.0,
        "decision_transitions": _transitions(decisions, codes, changed),
        "on_mattered_frames": {
            "with_axiom": sub_before,
            "without_axiom": sub_after,
            "change": _delta(sub_after, sub_before, _COMPARED),
        },
        "split": {
            "without_axiom": {k: full_after[k] for k in _SPLIT_WIDE},
            "change": _delta(full_after, base, _SPLIT_WIDE),
        },
        "rule_report_without_axiom": explain.rule_report(cf_traces),
        "decide_seconds": decide_s,
        "uses_decisions": bool(config.model.use_asp),
    }
    return Counterfactual(
        summary=summary,
        tokens=tokens,
        codes=codes,
        traces=cf_traces,
        chosen=after,
        chosen_mode=cf_plans["chosen_mode"],
        changed=changed,
        plan_change_m=moved,
        extractor=extractor,
    )


def folder(out_dir, axiom: str) -> pathlib.Path:
    """Where the counterfactual without `axiom` is written beside the evaluation's own files."""
    return pathlib.Path(out_dir) / f"counterfactual-{axiom}"


def write_counterfactual(report: Counterfactual, out_dir) -> pathlib.Path:
    """Writes `folder(out_dir, axiom)`: the decisions store with its traces, and predictions.npz; returns the folder."""
    out = folder(out_dir, report.summary["axiom"])
    tokens, codes = report.tokens, report.codes
    dstore.write_decisions(
        out / "decisions",
        tokens,
        codes[0],
        codes[1],
        codes[2],
        manifest={"disabled_axiom": report.summary["axiom"], "extractor": report.extractor, "traces": "traces.jsonl"},
    )
    io.write_text(
        out / "decisions" / "traces.jsonl",
        "".join(
            json.dumps({"token": t, "trace": tr}, separators=(",", ":")) + "\n" for t, tr in zip(tokens, report.traces)
        ),
    )
    io.savez(
        out / "predictions.npz",
        token=np.asarray(tokens, str),
        chosen=report.chosen,
        chosen_mode=report.chosen_mode,
        action=codes[0],
        speed=codes[1],
        tier=codes[2],
        changed=report.changed,
        plan_change_m=report.plan_change_m,
    )
    return out


def summary_lines(summary: dict, written) -> list[str]:
    """What `nsjax eval` prints about a counterfactual: how many decisions and plans changed, and the change."""
    lines = [
        f"nsjax eval: without axiom {summary['axiom']!r}: decision changed on {summary['mattered_frames']} of "
        f"{summary['frames']} frames (fired on {summary['fired_frames']}), plans changed on "
        f"{summary['plan_changed_frames']}; wrote {written}"
    ]
    ch = summary["on_mattered_frames"]["change"]
    if ch is not None:
        lines.append("  change on those frames: " + ", ".join(f"{k} {v:+.3f}" for k, v in ch.items()))
    return lines


__all__ = [
    "AXIOM_HEADS",
    "AblatedEngine",
    "AxiomError",
    "Counterfactual",
    "ablate_program",
    "ablated_reasoner",
    "axiom_names",
    "check_axiom",
    "evaluate_disabled",
    "folder",
    "redecide",
    "summary_lines",
    "write_counterfactual",
]
