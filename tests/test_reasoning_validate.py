"""Rule validation: every rejection path, demotion, caps, and that nothing bad reaches Clingo."""

from __future__ import annotations

import json
import re
import pathlib

import pytest

from nsjax.reasoning import Reasoner, decide
from nsjax.reasoning import config as rconfig
from nsjax.reasoning.validate import validate_rules
from reasoning_helpers import obj, scene

CFG = rconfig.get_section()


def reasons(text, config=CFG):
    return [r["reason"] for r in validate_rules(text, config).rejected]


@pytest.mark.parametrize(
    "rule, reason",
    [
        ('#include "/etc/passwd".', "#include is not allowed"),
        ("#external lead(1).", "#external is not allowed"),
        ("#const k_ttc_emergency = 0.", "#const is not allowed"),
        ("#show suggestion/3.", "#show is not allowed"),
        ("#program base.", "#program is not allowed"),
        ("#minimize { 1 : lead(1) }.", "#minimize"),
        ("#heuristic lead(1). [1, true]", "#heuristic is not allowed"),
        (":~ lead(1). [1]", "weak constraints"),
        (":- lead(1).", "integrity constraints"),
        ("{ suggestion(keep_lane, fast, comfort) }.", "choice rules"),
        ("suggestion(keep_lane, fast, comfort) :- 1 { lead(1) }.", "choice rules and aggregates"),
        ("suggestion(keep_lane, fast, comfort) :- #count { I : lead(I) } > 0.", "aggregates (#count)"),
        ("suggestion(keep_lane, fast, comfort) ; suggestion(yield, zero, safety).", "disjunctive heads"),
        ("cap(speed_limit, 4).", "head must be suggestion"),
        ("forbid(yield) :- lead(1).", "head must be suggestion"),
        ("acand(default, keep_lane, fast, emergency).", "head must be suggestion"),
        ("suggestion(fly, fast, comfort).", "unknown action 'fly'"),
        ("suggestion(keep_lane, warp, comfort).", "unknown speed 'warp'"),
        ("suggestion(keep_lane, fast, divine).", "unknown type 'divine'"),
        ("suggestion(A, fast, comfort) :- lead(A).", "must be a constant"),
        ("suggestion(emergency_stop, slow, emergency).", "emergency_stop must have speed zero"),
        ("suggestion(keep_lane, fast, comfort) :- zebra(1).", "unknown predicate zebra/1"),
        ("suggestion(keep_lane, fast, comfort) :- lead(1, 2).", "unknown predicate lead/2"),
        (
            "suggestion(keep_lane, fast, comfort) :- object(1, pedestrain, _, _, _, _, _, _).",
            "'pedestrain' is not a valid category",
        ),
        ("suggestion(keep_lane, fast, comfort) :- object(99, pedestrian, _, _, _, _, _, _).", "99 is not a valid id"),
        ("suggestion(keep_lane, fast, comfort) :- command(up).", "'up' is not a valid command"),
        ("suggestion(keep_lane, fast, comfort) :- X < 3.", "unsafe variable X"),
        ("suggestion(keep_lane, fast, comfort) :- not in_path(I).", "unsafe variable I"),
        ("suggestion(keep_lane, fast, comfort) :- not object(I, vehicle, _, _, _, _, _, _).", "negated object/8"),
        ("suggestion(keep_lane, fast, comfort) :- lead(f(1)).", "function term"),
        ('suggestion(keep_lane, fast, comfort) :- command("left").', "strings are not allowed"),
        ("suggestion(keep_lane, fast, comfort) :- ego_speed(1..5).", "intervals"),
        ("suggestion(keep_lane, fast, comfort) :- lead(I) in_path(I).", "unexpected"),
        ("suggestion(keep_lane, fast, comfort) :- lead(I)", "does not end with '.'"),
        (
            "suggestion(keep_lane, fast, comfort) :- object(I, C, D, _, _, _, _, _), object(J, C, E, _, _, _, _, _), D < E.",
            "ground instances",
        ),
        (
            "suggestion(keep_lane, fast, comfort) :- object(I,_,_,_,_,_,_,_), object(J,_,_,_,_,_,_,_), object(K,_,_,_,_,_,_,_).",
            "object/8 literals",
        ),
    ],
)
def test_rejection_reasons(rule, reason):
    v = validate_rules(rule, CFG)
    assert not v.rules
    assert len(v.rejected) == 1 and reason in v.rejected[0]["reason"], v.rejected


def test_caps_on_size_count_and_literals():
    long_rule = "suggestion(keep_lane, slow, safety) :- " + ", ".join(["lead(I)"] * 60) + "."
    assert "characters" in reasons(long_rule)[0]
    many_lits = "suggestion(keep_lane, slow, safety) :- " + ", ".join(["lead(I)"] * 9) + "."
    assert "9 body literals" in reasons(many_lits)[0]
    rules = [f"suggestion(keep_lane, slow, safety) :- ego_speed({i})." for i in range(12)]
    v = validate_rules(rules, CFG)
    assert len(v.rules) == CFG.max_rules
    assert [r["reason"] for r in v.rejected] == [f"over the cap of {CFG.max_rules} rules per frame"] * 4
    assert (
        "duplicate"
        in validate_rules(["suggestion(yield, zero, safety).", "suggestion(yield, zero, safety)."], CFG).rejected[0][
            "reason"
        ]
    )


def test_good_rules_compile_with_renamed_variables_and_comments_stripped():
    text = """% slow down near pedestrians
    suggestion(keep_lane, slow, safety) :- object(I, pedestrian, D, _, _, front, _, _), D < 15, in_path(I).
    %* block
       comment *%
    suggestion(change_lane_left, normal, efficiency) :- lead(I), object(I, vehicle, _, V, _, _, _, _), ego_speed(E), V + 2 < E, left_lane_free.
    """
    v = validate_rules(text, CFG)
    assert not v.rejected
    assert v.rules[0].body == "o_cat(UI,pedestrian), o_dist(UI,UD), o_pos(UI,front), in_path(UI), UD<15"
    assert v.rules[1].body == "lead(UI), o_cat(UI,vehicle), o_speed(UI,UV), ego_speed(UE), left_lane_free, (UV+2)<UE"


@pytest.mark.parametrize(
    "head, demoted",
    [
        ("keep_lane, fast, emergency", True),
        ("yield, creep, emergency", True),
        ("yield, zero, emergency", False),
        ("emergency_stop, zero, emergency", False),
        ("keep_lane, normal, safety", True),
        ("change_lane_left, slow, safety", True),
        ("nudge_left, slow, safety", False),
        ("keep_lane, current, legal", True),
        ("yield, creep, legal", False),
        ("keep_lane, fast, efficiency", False),
        ("keep_lane, fast, comfort", False),
    ],
)
def test_claimed_type_kept_only_when_cautious(head, demoted):
    v = validate_rules(f"suggestion({head}) :- lead(I).", CFG)
    assert v.rules[0].claimed == head.split(", ")[2]
    assert (v.rules[0].tier == "efficiency" and bool(v.demoted)) == demoted


def test_script_rule_is_rejected_and_never_runs(tmp_path):
    target = tmp_path / "pwned.txt"
    rules = f"""
suggestion(keep_lane, fast, comfort).
#script (python)
import pathlib
pathlib.Path({str(target)!r}).write_text("ran")
def main(prg):
    pathlib.Path({str(target)!r}).write_text("ran")
#end.
suggestion(yield, zero, safety) :- lead(I).
#script (lua) os.execute("touch {target}") #end.
"""
    d = decide(scene(8.0, [obj("vehicle", 20.0)]), rules=rules)
    assert not target.exists()
    rejected = [r for r in d.trace["rejected_rules"] if r["reason"].startswith("#script")]
    assert len(rejected) == 2
    accepted = [s["rule"] for s in d.trace["suggestions"] if s.get("origin") == "user"]
    assert "suggestion(yield, zero, safety) :- lead(I)." in accepted  # the good rules around it still count
    assert d.action in ("yield", "emergency_stop")


def test_bad_rules_never_lose_the_frame():
    garbage = [
        "suggestion(",
        ":- not lead(1).",
        "#include 'x'.",
        "suggestion(yield, zero, safety) :- lead(I), not ",
        "\x00\x01",
        42,
        "}{",
        "suggestion(keep_lane, fast, comfort) :- ego_speed(X), X < 1000000000000.",
    ]
    d = Reasoner(CFG, extractor=None).decide(scene(5.0, command="left"), garbage)
    assert (d.action, d.speed, d.tier) == ("turn_left", "slow", "efficiency")
    assert len(d.trace["rejected_rules"]) >= 6


def test_conditions_of_the_llm_prompt_are_accepted():
    # The LLM extractors compile their answers from named conditions: every one must pass this validator.
    path = pathlib.Path(__file__).resolve().parents[1] / "nsjax" / "reasoning" / "prompts" / "conditions.json"
    conditions = json.loads(path.read_text())["conditions"]
    for c in conditions:
        body = re.sub(r"\{([A-Za-z_]+)\}", lambda m: "P" + m.group(1), c["asp"])  # placeholders -> variables
        v = validate_rules(f"suggestion(keep_lane, slow, safety) :- {body}.", CFG)
        assert v.rules, (c["name"], v.rejected)
