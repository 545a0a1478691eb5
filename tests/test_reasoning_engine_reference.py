"""The engine's fast path decides exactly as a straightforward reference does.

The engine grounds the base once over only the input atoms some ground rule
reads (`engine.InputPlan`), declares the inputs of pool rules as they join,
switches externals per frame through Clingo's C API and reads models by
symbol handle. The reference here does none of that: a fresh Control per
frame over the whole base with every input atom declared, the frame's atoms
and rules switched on through the public API, the model read as text. Every
field of the Outcome (but timings) must agree, on random frames with rules
that read atoms the base never reads (object speeds, headings, far distances,
long TTCs, the ego's speed, the limit), also across forced rebuilds.
"""

from __future__ import annotations

import dataclasses

import clingo
import numpy as np
import pytest

from nsjax import vocab
from nsjax.reasoning import Reasoner, engine, facts as F
from nsjax.reasoning import config as rconfig

CFG = rconfig.get_section()

# Rules over inputs the base's ground rules never read (so the engine must declare them when the rule joins).
RULES = [
    "suggestion(keep_lane, fast, efficiency) :- ego_speed(V), V > 9.",
    "suggestion(keep_lane, slow, safety) :- object(I, vehicle, D, S, _, front, moving, _), D > 35, S < 6.",
    "suggestion(yield, zero, safety) :- object(I, _, _, _, H, _, _, _), H = 90, in_path(I).",
    "suggestion(keep_lane, creep, safety) :- stop_distance(D), D > 20, lead(I).",
    "suggestion(change_lane_left, normal, efficiency) :- speed_limit(L), L >= 12, left_lane_free.",
    "suggestion(turn_left, slow, safety) :- object(I, _, _, _, _, _, _, T), T > 35, T < 55, command(left).",
    "suggestion(keep_lane, slow, comfort) :- object(I, pedestrian, D, _, _, front_left, _, _), D < 25.",
    "suggestion(nudge_right, slow, safety) :- passable(I, right), object(I, _, _, _, _, _, static, _).",
]


def random_scene(rng) -> dict:
    objs = [
        {
            "id": f"o{i}",
            "category": str(rng.choice(vocab.CATEGORIES)),
            "x": float(rng.uniform(-15, 70)),
            "y": float(rng.uniform(-12, 12)),
            "vx": float(rng.normal(0, 4)),
            "vy": float(rng.normal(0, 1)),
            "length": float(rng.uniform(0.4, 5)),
            "width": float(rng.uniform(0.4, 2.5)),
            "yaw": float(rng.uniform(-3, 3)),
        }
        for i in range(int(rng.integers(0, 40)))
    ]
    m = {"left_lane_free": bool(rng.random() < 0.5), "right_lane_free": bool(rng.random() < 0.5)}
    if rng.random() < 0.7:
        m["speed_limit"] = float(rng.uniform(3, 25))
    ego = {"speed": float(rng.uniform(0, 16)), "command": str(rng.choice(vocab.COMMANDS))}
    if rng.random() < 0.5:
        ego["acceleration"] = float(rng.normal(0, 1.5))
    return {"ego": ego, "objects": objs, "map": m}


def _symbol(atom: tuple) -> clingo.Symbol:
    return clingo.Function(atom[0], [clingo.Number(a) if isinstance(a, int) else clingo.Function(a) for a in atom[1:]])


def reference_outcome(atoms, rules, base: str | None = None) -> dict:
    """A fresh Control over the full base, every input declared, public API only."""
    ctl = clingo.Control(["--warn=none"])
    ctl.add("base", [], (base if base is not None else engine.base_program(CFG)) + engine.SHOW)
    ctl.add("rules", [], "\n".join(engine._rule_text(g, h, b) for g, (_, h, b) in enumerate(rules)))
    ctl.add("arbitrate", ["k"], engine.read_axiom(engine.ARBITRATION_FILE))
    ctl.ground([("base", []), ("rules", []), ("arbitrate", [clingo.Number(0)])])
    on = [_symbol(a) for a in atoms] + [_symbol(("use", g)) for g in range(len(rules))] + [_symbol(("on", 0))]
    for sym in on:
        assert ctl.symbolic_atoms[sym] is not None and ctl.symbolic_atoms[sym].is_external, sym
        ctl.assign_external(sym, True)
    shown = []
    assert ctl.solve(on_model=lambda m: shown.extend(str(s) for s in m.symbols(shown=True))).satisfiable
    local = {str(g): rid for g, (rid, _, _) in enumerate(rules)}
    return _fields(engine.Engine._read(map(engine._parse_shown, shown), 0, local))


def _fields(out: engine.Outcome) -> dict:
    d = dataclasses.asdict(out)
    d.pop("timing_ms")
    return d


@pytest.mark.parametrize("rebuilds", ["default", "small"])
def test_engine_decides_as_the_full_reference(rebuilds):
    cfg = rconfig.get_section()
    if rebuilds == "small":  # every rebuild path: pool kept under one copy, pool dropped
        cfg.rebuild_parts, cfg.rebuild_rules = 2, 4
    eng = engine.Engine(cfg)
    reasoner = Reasoner(CFG, "template")
    pool = reasoner.validate(None, RULES).compiled()
    assert len(pool) == len(RULES)  # all accepted: the test exercises them, not the validator
    rng = np.random.default_rng(3)
    for i in range(70):
        scene = random_scene(rng)
        _, facts, _ = reasoner.encode(scene)
        template = reasoner.validate(reasoner.extract(scene, facts)).compiled()
        extra = tuple(pool[j] for j in rng.choice(len(pool), size=int(rng.integers(0, 4)), replace=False))
        rules = template + tuple((f"r{len(template) + k + 1}", h, b) for k, (_, h, b) in enumerate(extra))
        if i % 5 == 0:
            rules = ()
        assert _fields(eng.decide(facts.atoms, rules)) == reference_outcome(facts.atoms, rules), (i, scene, rules)
    if rebuilds == "small":
        assert eng.rebuilds > 5


def test_the_plan_prunes_inputs_and_pool_rules_declare_theirs():
    eng = engine.Engine(CFG)
    plan = eng._plan
    assert len(plan.base_read) < len(plan.domain) / 2  # the optimisation under test is in effect
    assert ("o_speed", 1, 3) in plan.domain and eng.literal(("o_speed", 1, 3)) == 0
    rule = Reasoner(CFG, None).validate(None, RULES[1]).compiled()
    eng.decide([("command", "straight"), ("current_speed", "slow")], rule)
    assert eng.literal(("o_speed", 1, 3)) != 0 and eng.literal(("o_dist", 2, 40)) != 0
    assert eng.literal(("o_speed", 1, 7)) == 0  # S < 6: speed 7 is read by no ground rule
    with pytest.raises(engine.EngineError, match="outside the declared fact domains"):
        eng.literal(("o_dist", 1, F.MAX_DISTANCE + 1))


def test_interchangeable_inputs_share_an_atom_until_a_rule_tells_them_apart():
    eng = engine.Engine(CFG)
    plan = eng._plan
    # the base compares a slot's distance with 2, 5, 8, 10, 12, 15 and 30 m and its TTC with 15 and 30 ds
    assert plan.classes[plan.class_of[("o_dist", 1, 20)]] == tuple(("o_dist", 1, d) for d in range(15, 30))
    assert plan.classes[plan.class_of[("o_ttc", 3, 7)]] == tuple(("o_ttc", 3, t) for t in range(15))
    assert plan.classes[plan.class_of[("headway", 3)]] == tuple(("headway", h) for h in range(15))  # H < 15 only
    assert eng.literal(("o_dist", 1, 17)) == eng.literal(("o_dist", 1, 25)) != 0
    rule = Reasoner(CFG, None).validate(None, RULES[6]).compiled()  # pedestrian front_left, D < 25
    eng.decide([("command", "straight")], rule)
    assert eng.literal(("o_dist", 1, 17)) != eng.literal(("o_dist", 1, 25))
    assert eng.rebuilds == 1  # regrounding to split a class is not a pool rebuild


def test_without_externals_cuts_only_the_external_statements():
    text = "a.\n#external b(1..3) : a.\nc :- b(1).  #external  d .\n% #external e.\n"
    assert engine.without_externals(text) == "a.\n\nc :- b(1).  \n% #external e.\n"


def test_inputs_a_rule_reads_only_through_a_projection_are_declared():
    # Without safe_following and cruise no base rule reads lead(S); `not lead(_)` reads them through an auxiliary
    # atom Clingo defines for the projection, and the engine must still declare them with the rule.
    from nsjax.evaluate import counterfactual

    disabled = ("cruise", "safe_following")
    eng = counterfactual.AblatedEngine(CFG, disabled=disabled)
    assert eng.literal(("lead", 1)) == 0
    base = counterfactual.ablate_program(engine.base_program(CFG), disabled)
    reasoner = Reasoner(CFG, None)
    rules = reasoner.validate(
        None,
        [
            "suggestion(keep_lane, normal, efficiency) :- command(straight), not lead(_).",
            "suggestion(keep_lane, fast, comfort) :- not in_path(_), not entering_path(_).",
        ],
    ).compiled()
    rng = np.random.default_rng(4)
    leads = 0
    for _ in range(30):
        _, facts, _ = reasoner.encode(random_scene(rng))
        leads += any(a[0] == "lead" for a in facts.atoms)
        assert _fields(eng.decide(facts.atoms, rules)) == reference_outcome(facts.atoms, rules, base)
    assert leads >= 5 and eng.literal(("lead", 1)) != 0
