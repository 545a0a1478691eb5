"""decide(): scene -> facts -> rules -> validation -> Clingo -> decision with a trace."""

from __future__ import annotations

import dataclasses
import time

from nsjax import vocab
from nsjax.reasoning import engine as engine_mod
from nsjax.reasoning import extractors
from nsjax.reasoning import facts as facts_mod
from nsjax.reasoning import validate as validate_mod
from nsjax.reasoning.config import get_section
from nsjax.reasoning.extractors.base import Extraction
from nsjax.reasoning.scene import validate_scene

_TIER_CODE = {t: i for i, t in enumerate(vocab.RULE_TYPES)}


@dataclasses.dataclass
class Decision:
    """One frame's decision: names of `nsjax.vocab`, and the JSON-ready trace."""

    action: str
    speed: str
    tier: str
    trace: dict

    @property
    def codes(self) -> tuple[int, int, int]:
        """(action, speed, tier) integer codes."""
        return vocab.code("action", self.action), vocab.code("speed", self.speed), vocab.code("rule_type", self.tier)

    def to_json(self) -> dict:
        return {"action": self.action, "speed": self.speed, "tier": self.tier, "trace": self.trace}


def extract_with_fallback(
    extractor, fallback, scene: dict, facts_text: str, *, build_error: str | None = None
) -> Extraction:
    """Runs the extractor; when it fails (raises, cannot be built, or reports no usable rule in
    `Extraction.fallback`), `fallback`'s rules are used and the reason recorded (never raises).

    The one fallback layer of nsjax: the LLM extractors only report why they
    have no rules; the failed extraction's details stay in `meta` beside
    `fallback_source` / `fallback_meta`.
    """
    failed = None
    if extractor is not None and build_error is None:
        try:
            ex = extractor.extract(scene, facts_text)
            if not isinstance(ex, Extraction):
                raise TypeError(f"extract() returned {type(ex).__name__}, not Extraction")
            if ex.fallback is None:
                return ex
            reason, failed = ex.fallback, ex
        except Exception as e:  # an extractor must never take the frame down
            reason = f"{getattr(extractor, 'name', extractor)} failed: {type(e).__name__}: {e}"
    else:
        reason = build_error
    fb = fallback.extract(scene, facts_text)
    if failed is None:
        return Extraction(
            rules=list(fb.rules), source=fb.source, fallback=reason, elapsed_ms=fb.elapsed_ms, meta=fb.meta
        )
    return Extraction(
        rules=list(fb.rules),
        source=fb.source,
        fallback=reason,
        elapsed_ms=failed.elapsed_ms + fb.elapsed_ms,
        meta={**failed.meta, "failed_source": failed.source, "fallback_source": fb.source, "fallback_meta": fb.meta},
    )


class Reasoner:
    """Holds a grounded engine and an extractor; decides frame after frame.

    Args:
      config: the `reasoning` config section (default `get_section()`).
      extractor: registry name, an extractor object, or None (no extracted rules).
    """

    def __init__(self, config=None, extractor="template"):
        self.config = config if config is not None else get_section()
        self.engine = engine_mod.Engine(self.config)
        self._validated: dict = {}
        self.fallback = extractors.create(str(self.config.fallback_extractor), self.config)
        self.build_error = None
        if isinstance(extractor, str):
            self.extractor_name = extractor
            if extractor not in extractors.names():
                raise extractors.ExtractorError(
                    f"unknown extractor {extractor!r}; known: {', '.join(extractors.names())}"
                )
            try:
                self.extractor = extractors.create(extractor, self.config)
            except extractors.ExtractorError as e:
                self.extractor, self.build_error = None, str(e)
        else:
            self.extractor = extractor
            self.extractor_name = getattr(extractor, "name", None) if extractor is not None else None

    def encode(self, scene, *, validated: bool = False) -> tuple[dict, facts_mod.Facts, float]:
        """(validated scene, facts, encode ms)."""
        if not validated:
            scene = validate_scene(scene)
        t0 = time.perf_counter()
        facts = facts_mod.encode(scene, self.config)
        return scene, facts, (time.perf_counter() - t0) * 1e3

    def extract(self, scene: dict, facts: facts_mod.Facts) -> Extraction | None:
        if self.extractor is None and self.build_error is None:
            return None
        return extract_with_fallback(
            self.extractor, self.fallback, scene, facts.program(), build_error=self.build_error
        )

    def _validate_cached(self, rules, source: str, start: int) -> validate_mod.Validation:
        # Validation is a pure function of (rules, source, start, config): memoise it, rules repeat across frames.
        key = (tuple(rules) if not isinstance(rules, str) else rules, source, start)
        hit = self._validated.get(key)
        if hit is None:
            if len(self._validated) >= 4096:
                self._validated.clear()
            hit = self._validated[key] = validate_mod.validate_rules(rules, self.config, source=source, start=start)
        return hit

    def validate(self, extraction: Extraction | None, user_rules=None) -> validate_mod.Validation:
        out = validate_mod.Validation(rules=[], rejected=[], demoted=[])
        for rules, source in (
            (extraction.rules if extraction else None, extraction.source if extraction else None),
            (user_rules, "user"),
        ):
            if rules is None:
                continue
            try:
                v = self._validate_cached(rules, source, len(out.rules) + 1)
            except TypeError:  # unhashable rule entries: validate directly (they are rejected with a reason)
                v = validate_mod.validate_rules(rules, self.config, source=source, start=len(out.rules) + 1)
            out.rules += v.rules
            out.rejected += [dict(r, source=source) for r in v.rejected]
            out.demoted += [dict(d, source=source) for d in v.demoted]
        return out

    def decide(
        self,
        scene,
        rules=None,
        *,
        extraction: Extraction | None = None,
        validated: bool = False,
        use_extractor: bool = True,
        trace_facts: bool = True,
        facts: facts_mod.Facts | None = None,
        encode_ms: float = 0.0,
    ) -> Decision:
        """One frame. `extraction` reuses earlier extracted rules (dual-rate mode); `facts` reuses an encoding."""
        t0 = time.perf_counter()
        if not validated:
            scene = validate_scene(scene)
        t1 = time.perf_counter()
        if facts is None:
            facts = facts_mod.encode(scene, self.config)
        t2 = time.perf_counter()
        if extraction is None and use_extractor:
            extraction = self.extract(scene, facts)
        t3 = time.perf_counter()
        validation = self.validate(extraction, rules)
        t4 = time.perf_counter()
        out = self.engine.decide(facts.atoms, validation.compiled())
        timing = {
            "validate_scene": (t1 - t0) * 1e3,
            "encode": (t2 - t1) * 1e3 + encode_ms,
            "extract": (t3 - t2) * 1e3,
            "validate_rules": (t4 - t3) * 1e3,
            **out.timing_ms,
        }
        trace = build_trace(facts, extraction, validation, out, timing, trace_facts=trace_facts)
        return Decision(action=out.action, speed=out.speed, tier=out.tier, trace=trace)


def _sugg(src, name, action, speed, tier, text=None):
    d = {"source": f"{src}:{name}", "action": action, "speed": speed, "tier": tier}
    if text is not None:
        d["rule"] = text
    return d


def build_trace(
    facts, extraction, validation, out: engine_mod.Outcome, timing: dict, *, trace_facts: bool = True
) -> dict:
    """The JSON-ready trace of one decision."""
    by_id = {r.rule_id: r for r in validation.rules}
    quarantined = dict(out.quarantined)
    suggestions = [_sugg("axiom", n, a, s, t) for n, a, s, t in out.axiom_suggestions]
    for rid, a, s, t in out.rule_suggestions:
        r = by_id.get(rid)
        suggestions.append(_sugg("rule", rid, a, s, t, r.text if r else None) | ({"origin": r.source} if r else {}))
    win = out.winners[0]
    winner = {"source": f"{win[0]}:{win[1]}", "action": win[2], "speed": win[3], "tier": win[4]}
    blocked = {(f"{b[0]}:{b[1]}", b[2], b[3], b[4]) for b in out.blocked}
    won = {f"{w[0]}:{w[1]}" for w in out.winners}
    overridden = []
    for s in suggestions:
        if s["source"] in won:
            continue
        key = (s["source"], s["action"], s["speed"], s["tier"])
        if key in blocked:
            reason = f"forbidden: {s['action']} is vetoed in this frame"
        elif _TIER_CODE[s["tier"]] > _TIER_CODE[winner["tier"]]:
            reason = f"lower tier ({s['tier']} < {winner['tier']})"
        elif s["source"].startswith("rule:") and winner["source"].startswith("axiom:") and s["tier"] == winner["tier"]:
            reason = "same tier as an axiom: extracted rules never outrank axioms"
        else:
            reason = "same tier, less cautious"
        overridden.append({"suggestion": s, "lost_to": winner["source"], "reason": reason})
    trace = {
        "facts": facts.text if trace_facts else None,
        "objects": {str(i + 1): oid for i, oid in enumerate(facts.slots)},
        "corridor": facts.corridor.to_json() if facts.corridor is not None else None,
        "fired_axioms": out.fired,
        "rules": [
            {"id": r.rule_id, "rule": r.text, "tier": r.tier, "origin": r.source}
            for r in validation.rules
            if r.rule_id not in quarantined
        ],
        "suggestions": suggestions,
        "winner": winner,
        "caps": [{"axiom": n, "max_speed": facts_mod.SPEED_CLASSES[r]} for n, r in out.caps],
        "lowered_by": out.lowered_by,
        "overridden": overridden,
        "rejected_rules": [
            {"rule": r["rule"], "reason": r["reason"]} | ({"source": r["source"]} if "source" in r else {})
            for r in validation.rejected
        ]
        + [
            {"rule": by_id[rid].text, "reason": f"quarantined: {reason}", "source": by_id[rid].source}
            for rid, reason in out.quarantined
            if rid in by_id
        ],
        "demoted_rules": validation.demoted,
        "extractor": None
        if extraction is None
        else {
            "source": extraction.source,
            "fallback": extraction.fallback,
            "elapsed_ms": extraction.elapsed_ms,
            "rules": len(extraction.rules),
        },
        "timing_ms": {k: round(v, 4) for k, v in timing.items()},
    }
    if not trace_facts:
        del trace["facts"]
    return trace


_DEFAULT: dict = {}


def _reasoner(extractor, config) -> Reasoner:
    if config is not None or not isinstance(extractor, (str, type(None))):
        return Reasoner(config, extractor)
    key = extractor
    if key not in _DEFAULT:
        _DEFAULT[key] = Reasoner(None, extractor)
    return _DEFAULT[key]


def decide(scene, rules=None, extractor="template", *, config=None) -> Decision:
    """Decides one scene (dict of the scene contract).

    Args:
      scene: the scene (see `nsjax.reasoning.scene`); SceneError if malformed.
      rules: extra ASP rule text (or list of texts), validated like extracted rules.
      extractor: registry name ("template", "openai", "llamacpp"), an extractor, or None.
      config: the reasoning config section (default `get_section()`).
    Returns a Decision with .action, .speed, .tier (names) and .trace.
    """
    return _reasoner(extractor, config).decide(scene, rules)
