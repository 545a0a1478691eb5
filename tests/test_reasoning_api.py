"""decide(), the CLI, the extractor registry and the recorded fallback."""

from __future__ import annotations

import json
import socket

import pytest

from nsjax import cli
from nsjax.reasoning import Reasoner, decide, extractors
from nsjax.reasoning import config as rconfig
from nsjax.reasoning.extractors.base import Extraction
from nsjax.reasoning.scene import SceneError
from reasoning_helpers import obj, scene

CFG = rconfig.get_section()
ISSUE_SCENE = {
    "ego": {"speed": 6.9, "command": "straight"},
    "objects": [
        {
            "id": "p1",
            "category": "pedestrian",
            "x": 4.5,
            "y": 0.3,
            "vx": 0.0,
            "vy": -1.2,
            "length": 0.7,
            "width": 0.7,
            "yaw": -1.57,
        }
    ],
    "map": {"left_lane_free": True, "right_lane_free": False, "speed_limit": 13.9},
}


def test_decide_issue_scene_and_trace_fields():
    d = decide(ISSUE_SCENE)
    # gap 4.5 - 0.35 - 2.542 = 1.608 m, TTC 1.608 / 6.9 = 0.23 s < 1.5 s
    assert (d.action, d.speed, d.tier) == ("emergency_stop", "zero", "emergency")
    assert d.codes == (8, 1, 0)
    t = d.trace
    for key in ("facts", "fired_axioms", "suggestions", "overridden", "rejected_rules", "timing_ms"):
        assert key in t
    assert {"encode", "ground", "solve"} <= set(t["timing_ms"])
    assert t["objects"] == {"1": "p1"}
    assert "emergency_brake" in t["fired_axioms"]
    assert all(s["source"].split(":")[0] in ("axiom", "rule") and s["tier"] for s in t["suggestions"])
    assert any(s["source"].startswith("rule:") and s["origin"] == "template" for s in t["suggestions"])
    assert all(o["lost_to"] == "axiom:emergency_brake" for o in t["overridden"])
    json.dumps(d.to_json())  # JSON-ready


def test_decide_rejects_malformed_scene():
    with pytest.raises(SceneError, match="ego.command"):
        decide({"ego": {"speed": 1.0}})


def test_template_rules_are_scene_adaptive():
    from nsjax.reasoning.extractors.template import template_rules

    r = Reasoner(CFG)

    def rules_for(sc):
        s, f, _ = r.encode(sc)
        return template_rules(s, f.program())

    ped = rules_for(scene(8.0, [obj("pedestrian", 12.0, 3.0, vy=-1.0)]))
    # the pedestrian enters the corridor (t_enter = (3 - 0.35 - 1.225) / 1 = 1.4 s) 12 m ahead, nearer than the
    # stopping distance 8 + 64/6 = 18.7 m (facts: 18) + 5 m: the rule is conditioned on entering_path
    assert (
        "suggestion(keep_lane, slow, safety) :- command(straight), entering_path(I), "
        "object(I, pedestrian, _, _, _, _, moving, _)."
    ) in ped
    # the same pedestrian standing still on the pavement (not entering) gets no rule
    assert not any("pedestrian" in x for x in rules_for(scene(8.0, [obj("pedestrian", 12.0, 3.0)])))
    # under a turn command every slow-down keeps the turn (on the left arc this pedestrian is in the corridor)
    turning = rules_for(scene(8.0, [obj("pedestrian", 12.0, 3.0, vy=-1.0)], command="left"))
    assert "suggestion(turn_left, creep, safety) :- command(left), in_path(I), within_stop(I)." in turning
    assert not any("command(left)" in x and not x.startswith("suggestion(turn_left") for x in turning)
    assert 3 <= len(ped) <= 6
    slow_lead = rules_for(scene(12.0, [obj("vehicle", 30.0, vx=5.0)], left_lane_free=True))
    assert any(x.startswith("suggestion(change_lane_left") for x in slow_lead)
    empty = rules_for(scene(5.0))
    assert not any("change_lane" in x or "pedestrian" in x for x in empty) and len(empty) == 3


class Broken:
    name = "broken"

    def extract(self, scene, facts):
        raise ConnectionError("server down")


class Counting:
    name = "counting"
    model = "counting-v1"
    prompt_hash = "p0"

    def __init__(self, config):
        self.calls = 0

    def extract(self, scene, facts):
        self.calls += 1
        return Extraction(rules=["suggestion(yield, creep, safety) :- lead(I)."], source="counting")


def test_registry_lists_all_and_rejects_unknown_names():
    assert {"template", "openai", "llamacpp"} <= set(extractors.names())
    with pytest.raises(extractors.ExtractorError, match="unknown extractor 'gpt'"):
        Reasoner(CFG, "gpt")
    assert extractors.create("template", CFG).name == "template"


def test_fallback_when_extractor_fails_is_recorded():
    d = Reasoner(CFG, Broken()).decide(scene(5.0, command="left"))
    ex = d.trace["extractor"]
    assert ex["source"] == "template" and "ConnectionError: server down" in ex["fallback"]
    assert (d.action, d.speed) == ("turn_left", "slow")


def test_fallback_when_extractor_cannot_be_built():
    def factory(config):
        raise FileNotFoundError("no model file")

    extractors.register("unbuildable", factory, replace=True)
    try:
        d = decide(scene(5.0), extractor="unbuildable")
        assert "no model file" in d.trace["extractor"]["fallback"] and d.trace["extractor"]["source"] == "template"
    finally:
        extractors.unregister("unbuildable")


def test_fallback_when_llm_server_is_down():
    with socket.socket() as sock:  # a loopback port with nothing listening
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cfg = rconfig.get_section()
    cfg.llm.openai.base_url = f"http://127.0.0.1:{port}/v1"
    cfg.llm.openai.model = "none"
    cfg.llm.openai.max_retries = 0
    cfg.llm.openai.timeout_s = 2.0
    d = Reasoner(cfg, "openai").decide(scene(5.0, command="right"))
    # the reason must be the refused connection, not any other failure (a coding bug would also fall back)
    assert d.trace["extractor"]["fallback"].startswith("server failed: connection refused"), d.trace["extractor"]
    assert f"127.0.0.1:{port}" in d.trace["extractor"]["fallback"] and d.trace["extractor"]["source"] == "template"
    assert (d.action, d.speed) == ("turn_right", "slow")


def test_cli_decide_json(tmp_path, capsys):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(ISSUE_SCENE))
    rules = tmp_path / "rules.lp"
    rules.write_text("suggestion(keep_lane, fast, comfort).\n#script (python)\nopen('x', 'w')\n#end.\n")
    assert cli.main(["decide", str(path), "--rules", str(rules), "--json"]) == 0
    out, err = capsys.readouterr()
    d = json.loads(out)
    assert (d["action"], d["speed"], d["tier"]) == ("emergency_stop", "zero", "emergency")
    assert d["trace"]["rejected_rules"][0]["reason"].startswith("#script")
    assert "rejected rule" in err and "#script" in err


def test_cli_decide_text_and_errors(tmp_path, capsys):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(scene(5.0, command="left")))
    assert cli.main(["decide", str(path), "--extractor", "none"]) == 0
    assert "final_decision(turn_left, slow)" in capsys.readouterr().out
    bad = tmp_path / "bad.json"
    bad.write_text('{"ego": {"speed": 5, "command": "straight"}, "objects": [{"category": "unicorn", "x": 1, "y": 2}]}')
    assert cli.main(["decide", str(bad)]) == 2
    assert "objects[0].category" in capsys.readouterr().err
    bad.write_text("{not json")
    assert cli.main(["decide", str(bad)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert cli.main(["decide", str(path), "--extractor", "nope"]) == 2
