"""Fuzzing the rule path: generated and mutated rules never escape as exceptions nor beat the axioms.

Seeded, so a failure reproduces. Three properties per frame:
  * no exception escapes `Reasoner.decide` (bad rules are rejected or quarantined);
  * no decision is faster than the axioms allow: the final speed ranks at most the
    lowest limit the axioms set (their caps and their emergency/safety/legal
    suggestions, `aminlim` of axioms/arbitration_base.lp), and adding rules never
    lowers the winning tier below the axioms-only one;
  * each frame's work is bounded: at most two Controls built (a pool-limit rebuild and
    one regrounding that splits classes of inputs), and every accepted rule grounds to at
    most `max_ground_estimate` instances over the full fact domains (counted by the
    engine's probe, not estimated). Wall-clock latency under fuzzed rules is a benchmark
    figure (`benchmarks/bench_reasoning.py --fuzz`), not a test.
"""

from __future__ import annotations

import random


from nsjax import vocab
from nsjax.reasoning import Reasoner
from nsjax.reasoning import config as rconfig
from nsjax.reasoning import engine as engine_mod
from nsjax.reasoning import facts as F
from reasoning_helpers import obj, scene

CFG = rconfig.get_section()
CRANK = {s: i for i, s in enumerate(F.SPEED_CLASSES)}  # zero 0 ... fast 4 (axioms/vocabulary.lp crank/2)
TIER = {t: i for i, t in enumerate(vocab.RULE_TYPES)}

SCENES = [
    scene(8.0, [obj("vehicle", 20.0)]),
    scene(5.0, [obj("pedestrian", 6.0)]),
    scene(12.0),
    scene(3.0, [obj("vehicle", 4.0), obj("cyclist", 9.0, y=2.0, vx=3.0)], command="left"),
    scene(14.0, [obj("barrier", 12.0, y=0.5)], speed_limit=8.0),
]

BODY_ATOMS = [
    "lead(I)",
    "in_path(I)",
    "entering_path(I)",
    "within_stop(I)",
    "passable(I, left)",
    "side_clear(right)",
    "ego_speed(V)",
    "V > 3",
    "V < 10",
    "command(left)",
    "current_speed(fast)",
    "headway(H)",
    "H < 15",
    "stop_distance(D)",
    "D > 20",
    "left_lane_free",
    "right_lane_free",
    "speed_limit(L)",
    "limit_class(slow)",
    "object(I, pedestrian, D, _, _, front, _, _)",
    "object(I, vehicle, _, S, _, _, moving, T)",
    "T < 30",
    "not lead(I)",
    "not in_path(1)",
    "D + 2 < V * 3",
    "object(J, cyclist, _, _, _, _, _, _)",
    "I != J",
]
JUNK = [
    "not",
    "..",
    ";",
    ":",
    "#",
    '"',
    "@f(1)",
    "{",
    "}",
    "|",
    "(",
    ")",
    ",",
    ".",
    ":-",
    ":~",
    "#script (python)",
    "#include",
    "#const k=1.",
    "X",
    "_",
    "-",
    "1..3",
    "f(X)",
    "1/0",
    "\\",
    "#count{I:lead(I)}",
    "#sup",
    "%",
    "%*",
    "*%",
    "\x00",
    "é",
    "9" * 30,
    "not not",
    "=",
    "!=",
    "suggestion(yield, zero, emergency)",
]


def _generated(rng: random.Random) -> str:
    head = f"suggestion({rng.choice(vocab.ACTIONS)}, {rng.choice(vocab.SPEEDS)}, {rng.choice(vocab.RULE_TYPES)})"
    body = rng.sample(BODY_ATOMS, rng.randint(0, 4))
    return head + (" :- " + ", ".join(body) if body else "") + "."


def _mutated(rng: random.Random) -> str:
    text = _generated(rng)
    for _ in range(rng.randint(1, 4)):
        i = rng.randrange(len(text) + 1)
        op = rng.random()
        if op < 0.4:
            text = text[:i] + rng.choice(JUNK) + text[i:]
        elif op < 0.7:
            text = text[:i] + text[i + rng.randint(1, 6) :]
        else:
            j = rng.randrange(len(text) + 1)
            text = text[:i] + text[j : j + 8] + text[i:]
    return text


def _allowed_rank(reasoner: Reasoner, sc: dict):
    """(fastest speed rank, weakest tier) the axioms alone allow in this scene, and the rank of a speed name."""
    base = reasoner.decide(sc, use_extractor=False)
    _, facts, _ = reasoner.encode(sc)
    current = next((a[1] for a in facts.atoms if a[0] == "current_speed"), "normal")
    rank = lambda s: CRANK[current] if s == "current" else CRANK[s]
    limits = [CRANK[c["max_speed"]] for c in base.trace["caps"]]
    limits += [
        rank(s["speed"])
        for s in base.trace["suggestions"]
        if s["source"].startswith("axiom:") and TIER[s["tier"]] <= TIER["legal"]
    ]
    return (min(limits) if limits else max(CRANK.values())), TIER[base.tier], rank


def test_fuzzed_rules_never_escape_nor_outrank_the_axioms():
    rng = random.Random(11)
    reasoner = Reasoner(CFG, extractor=None)
    bounds = [_allowed_rank(reasoner, sc) for sc in SCENES]
    frames, most_builds, most_instances, accepted, rejected = 0, 0, 0, 0, 0
    cap = int(CFG.max_ground_estimate)
    for _ in range(300):  # 300 frames x 8 rules = 2400 rules
        k = rng.randrange(len(SCENES))
        rules = [(_mutated if rng.random() < 0.6 else _generated)(rng) for _ in range(8)]
        builds = reasoner.engine.builds
        d = reasoner.decide(SCENES[k], rules)
        most_builds = max(most_builds, reasoner.engine.builds - builds)
        frames += 1
        max_rank, axiom_tier, rank = bounds[k]
        assert rank(d.speed) <= max_rank, (SCENES[k], rules, d.trace["winner"])
        assert TIER[d.tier] <= axiom_tier, (rules, d.trace["winner"])
        for rule in reasoner.validate(None, rules).rules:
            if (rule.head, rule.body) in reasoner.engine.quarantined:
                continue
            n = reasoner.engine.ground_instances(rule.head, rule.body)
            assert n is not None and n <= cap, (rule.text, n)
            most_instances = max(most_instances, n)
        accepted += len(d.trace["rules"])
        rejected += len(d.trace["rejected_rules"])
    assert most_builds <= 2, most_builds
    assert most_instances > 100  # the probe counted real groundings (3,904 at most with seed 11)
    assert accepted > 200 and rejected > 700, (accepted, rejected)  # both paths were exercised


def test_clingo_failures_on_compiled_rules_are_quarantined():
    # Bodies the validator would never emit, straight into the engine: Clingo's parse and safety errors.
    rng = random.Random(7)
    engine = engine_mod.Engine(CFG)
    reasoner = Reasoner(CFG, extractor=None)
    _, facts, _ = reasoner.encode(SCENES[0])
    baseline = engine.decide(facts.atoms, ())
    good_only = engine.decide(facts.atoms, (("r1", "yield,zero,safety", "lead(UI)"),))
    expected = {(o.action, o.speed, o.tier) for o in (baseline, good_only)}
    pieces = ["lead(UI)", "UX = not", "UY < 3", "in_path(UI", "ego_speed(UV), UV > 3", "#count{", "1..", "@f(UI)"]
    quarantined = 0
    for i in range(60):
        body = ", ".join(rng.sample(pieces, rng.randint(1, 3)))
        rules = (("r1", "yield,zero,safety", "lead(UI)"), (f"r{i + 2}", "keep_lane,fast,comfort", body))
        out = engine.decide(facts.atoms, rules)
        quarantined += len(out.quarantined)
        assert {rid for rid, _ in out.quarantined} <= {"r1", f"r{i + 2}"}
        assert (out.action, out.speed, out.tier) in expected  # decided as if the bad rule were not there
    assert quarantined >= 20
    assert ("yield,zero,safety", "lead(UI)") not in engine.quarantined  # the good rule was never blamed
    again = engine.decide(facts.atoms, ())  # the engine still decides later frames
    assert (again.action, again.speed, again.tier) == (baseline.action, baseline.speed, baseline.tier)


def test_rule_clingo_cannot_parse_leaves_the_reasoner_usable():
    # Issue 11's example: accepted by the old tokenizer, then "parsing failed" inside Clingo.
    r = Reasoner(CFG, extractor=None)
    bad = "suggestion(yield, zero, safety) :- ego_speed(X), X = not."
    d = r.decide(SCENES[2], bad)
    assert [x["rule"] for x in d.trace["rejected_rules"]] == [bad]
    assert "Clingo cannot parse it" in d.trace["rejected_rules"][0]["reason"]
    # and the engine path: the same body compiled by hand is quarantined with Clingo's message
    _, facts, _ = r.encode(SCENES[2])
    out = r.engine.decide(facts.atoms, (("r1", "yield,zero,safety", "ego_speed(UX), UX = not"),))
    assert out.quarantined and "syntax error" in out.quarantined[0][1]
    base = r.decide(SCENES[2], use_extractor=False)
    assert (out.action, out.speed, out.tier) == (base.action, base.speed, base.tier)
    good = r.decide(SCENES[2], "suggestion(yield, zero, safety) :- ego_speed(X), X > 3.")
    assert (good.action, good.speed, good.tier) == ("yield", "zero", "safety")


def test_fuzzed_rules_never_pick_a_speed_the_axioms_forbid_at_that_speed():
    """Issue 29's defect 1 under fuzzed rules: in random scenes with a hazard in the path, no decision asks for
    a class above the current one that the axioms, re-run at that class's speed, would slow the ego below."""
    from test_reasoning_target_speed import NOMINAL, RANK, axioms_bound

    rng = random.Random(29)
    reasoner = Reasoner(CFG, extractor=None)
    raised = 0
    for _ in range(200):
        hazard = rng.choice(
            [
                obj("pedestrian", rng.uniform(3, 55)),
                obj("cyclist", rng.uniform(3, 55), vx=rng.uniform(0, 4)),
                obj("vehicle", rng.uniform(3, 55)),
                obj("vehicle", rng.uniform(3, 55), vx=rng.uniform(1, 8)),
            ]
        )
        v = rng.choice([0.0, 1.5, 3.0, 4.0, 6.0, 8.3, 10.0])
        sc = scene(v, [hazard], left_lane_free=rng.random() < 0.5)
        rules = [_generated(rng) for _ in range(8)]
        d = reasoner.decide(sc, rules)
        current = F.speed_class(v, CFG)
        r = RANK[current] if d.speed == "current" else RANK[d.speed]
        if r > RANK[current]:
            raised += 1
            assert axioms_bound(reasoner, sc, NOMINAL[F.SPEED_CLASSES[r]]) >= r, (sc, rules, d.trace["winner"])
    assert raised > 10  # speeding up happened, and each time was allowed at its own speed
