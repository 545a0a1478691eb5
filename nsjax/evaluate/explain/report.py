"""Reading explanations: the chain in words, per-axiom rule reports over traces, and the written JSON + figure."""

from __future__ import annotations

import json
import pathlib
import re

import numpy as np

from nsjax import io, types, viz, vocab
from nsjax.evaluate.explain.schema import ExplanationError, validate_explanation

_OBJECT = re.compile(r"^object\((\d+),(\w+),(-?\d+),(-?\d+),(-?\d+),(\w+),(\w+),(\w+)\)\.?$")


def _fact_words(atom: str, objects: dict) -> str:
    m = _OBJECT.match(atom.replace(" ", ""))
    if not m:
        return atom
    slot, cat, dist, speed, heading, rel, attr, ttc = m.groups()
    name = objects.get(slot, slot)
    ttc_s = "no TTC" if ttc == "none" else f"TTC {int(ttc) / 10:.1f} s"
    return (
        f"#{slot} ({name}): {cat} {dist} m {rel.replace('_', '-')}, {speed} m/s, heading {heading} deg, {attr}, {ttc_s}"
    )


def _suggestion_words(s: dict) -> str:
    return f"{s['source']} -> {s['action']}/{s['speed']} [{s['tier']}]"


def describe(explanation: dict, *, max_facts: int = 12) -> list[str]:
    """The reasoning chain in words, one line per item (headings end with ':')."""
    d = explanation
    f, p, r, a, e, c = (
        d["frame"],
        d["perception"],
        d["reasoning"],
        d["arbitration"],
        d["decision_embedding"],
        d["controls"],
    )
    ego = "unknown (no ego status)" if f["ego_speed"] is None else f"{f['ego_speed']:.2f} m/s"
    lines = [
        f"Frame {d['token']} (scene {f['scene_index']}, frame {f['frame_index']}); "
        f"command {f['command']}; ego speed {ego}.",
        "",
    ]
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
    lines.append(
        f"4. WINNER: {_suggestion_words(w)}; decision {dec['action']}/{dec['speed']} [{dec['tier']}]"
        + ("" if dec["valid"] else " (invalid: not used)")
    )
    for o in a["overridden"]:
        lines.append(f"   overrode {_suggestion_words(o['suggestion'])}: {o['reason']}")
    if e["used"]:
        q = (
            "n/a"
            if e["query_offset_norm"] is None
            else f"{e['query_offset_norm']:.3f}"
            + (
                ""
                if e["relative_query_offset"] is None
                else f" ({100 * e['relative_query_offset']:.1f}% of ||Q_plan||)"
            )
        )
        lines.append(
            f"5. DECISION EMBEDDING: velocity bias b_v = {e['velocity_bias']:+.2f} m/s "
            f"(v0 {e['measured_initial_speed']:.2f} -> v0' {e['initial_speed']:.2f} m/s); "
            f"query offset ||d|| = {q}"
        )
    else:
        lines.append(f"5. DECISION EMBEDDING: not used (model.use_asp off); v0' = {e['initial_speed']:.2f} m/s")
    pm = d["modes"]["probabilities"][d["modes"]["chosen"]]
    if c["has_kbm"]:
        lines.append(
            f"6. CONTROLS (mode {c['mode']}, p={pm:.2f}): a in [{c['min_acceleration']:+.2f}, "
            f"{c['max_acceleration']:+.2f}] m/s^2, |delta| <= {np.degrees(c['max_abs_steering']):.1f} deg, "
            f"speed at horizon {c['final_speed']:.2f} m/s"
        )
    else:
        lines.append(f"6. CONTROLS: none (model.use_kbm off: direct regression, mode {c['mode']}, p={pm:.2f})")
    rs = d["residual"]
    end = d["trajectory"][-1]
    lines.append(f"7. RESIDUAL: max {rs['max_norm']:.3f} m, mean {rs['mean_norm']:.3f} m over the horizon")
    l2 = [x for x in d["ground_truth"]["l2"] if x is not None]
    gt = (
        f"; L2 to GT mean {np.mean(l2):.2f} m, final {d['ground_truth']['l2'][-1]:.2f} m"
        if l2 and d["ground_truth"]["l2"][-1] is not None
        else ""
    )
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
    return {
        "frames": n,
        "axioms": dict(sorted(axioms.items())),
        "extracted_rules": dict(sorted(rules.items())),
        "winners": dict(sorted(winners.items(), key=lambda kv: -kv[1])),
        "winner_tiers": tiers,
    }


# --- one frame end to end, and writing it ------------------------------------------------------


def write_explanation(
    explanation: dict,
    sample: types.Sample,
    plan: types.Plan,
    out_dir,
    *,
    stem: str | None = None,
    config=None,
    quiet: bool = False,
) -> dict:
    """Writes `<stem>.json` and `<stem>.png` (the explanation figure) atomically; prints (unless `quiet`: a report
    writing dozens says so once) and returns their paths."""
    validate_explanation(explanation)
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # A token becomes part of a file name: keep it to safe characters.
    stem = stem or "explain_" + re.sub(r"[^A-Za-z0-9._-]", "_", explanation["token"])
    json_path = out_dir / f"{stem}.json"
    io.write_text(json_path, json.dumps(explanation, indent=1, allow_nan=False) + "\n")
    if not quiet:
        print(f"wrote {json_path} (explanation of {explanation['token']}, schema {explanation['schema']})")
    fig = viz.explanation_figure(explanation, sample, plan, chain=describe(explanation), config=config)
    png_path = viz.save_figure(fig, out_dir / f"{stem}.png", quiet=quiet)
    return {"json": json_path, "png": png_path}
