"""nsjax.evaluate.explain: every field of the chain, its values, its validation and the decision embedding's outputs."""

from __future__ import annotations

import copy
import json
import math

import jax
import numpy as np
import pytest
from flax import nnx

from nsjax import model, types, viz, vocab
from nsjax.evaluate import explain
from nsjax.reasoning import Reasoner, scene_from_sample
from test_viz_frames import ACCEL, B_V, CHOSEN, DT, M, STEER, T, V0, make_plan, make_sample


@pytest.fixture(scope="module")
def frame():
    s, p = make_sample(), make_plan()
    trace = Reasoner().decide(scene_from_sample(s)).trace
    return s, p, trace


def _build(frame, **extras):
    s, p, trace = frame
    ex = {"dt": DT, "checkpoint_step": 1234, "query_offset": {"query_offset_norm": 2.0, "query_norm": 8.0}}
    ex.update(extras)
    return explain.build_explanation(s, trace, p, token="tok-7", extras=ex)


def test_every_field_and_value(frame):
    s, p, trace = frame
    d = _build(frame)
    assert json.loads(json.dumps(d, allow_nan=False)) == d  # strict JSON
    for path in explain.REQUIRED_FIELDS:
        explain.field(d, path)
    assert d["schema"] == explain.SCHEMA_VERSION and d["token"] == "tok-7"
    assert d["frame"] == {
        "index": 7,
        "scene_index": 2,
        "frame_index": 11,
        "timestamp": 1532402927.5,
        "command": "straight",
        "ego_speed": V0,
        "dt": DT,
    }
    # Perception: the trace's facts, and the valid agents in the scene contract.
    assert d["perception"]["facts"] == trace["facts"] and any(f.startswith("in_path(") for f in trace["facts"])
    assert [a["category"] for a in d["perception"]["agents"]] == ["pedestrian", "vehicle", "traffic_cone"]
    # Reasoning and arbitration as the engine traced them: the pedestrian 9 m ahead at 5 m/s forces a stop.
    assert d["reasoning"]["fired_axioms"] == trace["fired_axioms"] and "emergency_brake" in trace["fired_axioms"]
    assert d["reasoning"]["suggestions"] == trace["suggestions"]
    assert (
        d["arbitration"]["winner"]
        == trace["winner"]
        == {"source": "axiom:emergency_brake", "action": "emergency_stop", "speed": "zero", "tier": "emergency"}
    )
    assert d["arbitration"]["overridden"] == trace["overridden"] and len(trace["overridden"]) >= 1
    assert d["arbitration"]["decision"] == {
        "action": "emergency_stop",
        "speed": "zero",
        "tier": "emergency",
        "valid": True,
    }
    # Decision embedding: b_v reported as given; v0 = v0' - b_v; the query offset and its share.
    e = d["decision_embedding"]
    assert e["used"] is True
    assert e["velocity_bias"] == pytest.approx(B_V) and e["initial_speed"] == pytest.approx(V0 + B_V)
    assert e["measured_initial_speed"] == pytest.approx(V0)
    assert (e["query_offset_norm"], e["query_norm"], e["relative_query_offset"]) == (2.0, 8.0, 0.25)
    # Controls of the chosen mode and their summary.
    c = d["controls"]
    assert c["mode"] == d["modes"]["chosen"] == CHOSEN and c["has_kbm"] is True
    np.testing.assert_allclose(c["acceleration"], ACCEL)
    np.testing.assert_allclose(c["steering"], STEER)
    assert (c["min_acceleration"], c["max_acceleration"], c["max_abs_steering"]) == (-1.0, 1.0, pytest.approx(0.1))
    assert c["final_speed"] == pytest.approx(V0 + B_V + ACCEL.sum() * DT)
    # The final trajectory is baseline + residual of the chosen mode, and Plan.chosen.
    np.testing.assert_allclose(d["trajectory"], np.asarray(d["baseline"]) + np.asarray(d["residual"]["xy"]))
    np.testing.assert_allclose(d["trajectory"], p.chosen)
    np.testing.assert_allclose(d["baseline"], p.baseline[CHOSEN])
    assert d["residual"]["max_norm"] == pytest.approx(0.6) and d["residual"]["mean_norm"] == pytest.approx(0.35)
    # Modes: softmax of the logits (chosen 3, mode 0 5, others 0), all trajectories.
    z = 16 + math.exp(3) + math.exp(5)
    assert d["modes"]["probabilities"][CHOSEN] == pytest.approx(math.exp(3) / z)
    assert np.shape(d["modes"]["trajectories"]) == (M, T, 2) and d["modes"]["command"] == "straight"
    # GT: L2 per valid step, None where invalid.
    l2 = d["ground_truth"]["l2"]
    assert l2[-1] is None and d["ground_truth"]["valid"] == [True] * 5 + [False]
    np.testing.assert_allclose(l2[:5], np.linalg.norm(p.chosen[:5] - s.future.xy[:5], axis=-1))
    assert d["action_prediction"]["action"] == "yield"
    assert sum(d["action_prediction"]["probabilities"].values()) == pytest.approx(1.0)
    assert d["provenance"] == {"checkpoint_step": 1234}


def test_decision_from_extras_and_no_asp(frame):
    d = _build(frame, decision={"action": 7, "speed": 2, "tier": 1, "valid": False}, query_offset=None, use_asp=False)
    assert d["arbitration"]["decision"] == {"action": "yield", "speed": "creep", "tier": "safety", "valid": False}
    e = d["decision_embedding"]
    assert e["used"] is False and e["query_offset_norm"] is None and e["relative_query_offset"] is None
    text = "\n".join(explain.describe(d))
    assert "not used (model.use_asp off)" in text and "(invalid: not used)" in text
    with pytest.raises(explain.ExplanationError, match="extras.decision.speed: unknown speed 'warp'"):
        _build(frame, decision={"action": "yield", "speed": "warp", "tier": "safety"})


def test_no_ego_status_and_describe(frame):
    s, p, trace = frame
    s2 = s.replace(ego_state=s.ego_state.replace(valid=np.bool_(False)))
    d = explain.build_explanation(s2, trace, p, token="t", extras={})
    assert d["frame"]["ego_speed"] is None and d["frame"]["dt"] == 0.5
    lines = explain.describe(d)
    assert "ego speed unknown" in lines[0]
    assert any("pedestrian 6 m front" in x and "TTC" in x for x in lines)  # object facts in words
    assert any(x.startswith("4. WINNER: axiom:emergency_brake -> emergency_stop/zero [emergency]") for x in lines)
    assert sum(x.strip().startswith("overrode ") for x in lines) == len(trace["overridden"])


def test_validate_names_every_missing_field(frame):
    d = _build(frame)
    for path in explain.REQUIRED_FIELDS:
        broken = copy.deepcopy(d)
        *head, last = path.split(".")
        node = broken
        for part in head:
            node = node[part]
        del node[last]
        with pytest.raises(explain.ExplanationError, match=f"lacks field '{path}'"):
            explain.validate_explanation(broken)


def test_validate_types_and_consistency(frame):
    d = _build(frame)
    bad = copy.deepcopy(d)
    bad["decision_embedding"]["velocity_bias"] = "fast"
    with pytest.raises(explain.ExplanationError, match="'decision_embedding.velocity_bias' must be float or int"):
        explain.validate_explanation(bad)
    bad = copy.deepcopy(d)
    bad["controls"]["has_kbm"] = 1
    with pytest.raises(explain.ExplanationError, match="'controls.has_kbm' must be bool"):
        explain.validate_explanation(bad)
    bad = copy.deepcopy(d)
    bad["trajectory"][2][1] += 0.5
    with pytest.raises(explain.ExplanationError, match="'trajectory' is not baseline"):
        explain.validate_explanation(bad)
    bad = copy.deepcopy(d)
    bad["arbitration"]["winner"]["tier"] = "urgent"
    with pytest.raises(explain.ExplanationError, match="'arbitration.winner.tier'"):
        explain.validate_explanation(bad)
    bad = copy.deepcopy(d)
    bad["controls"]["steering"] = bad["controls"]["steering"][:-1]
    with pytest.raises(explain.ExplanationError, match="'controls.steering' has 5 entries; expected T=6"):
        explain.validate_explanation(bad)


def test_bad_inputs(frame):
    s, p, trace = frame
    no_facts = {k: v for k, v in trace.items() if k != "facts"}
    with pytest.raises(explain.ExplanationError, match="lacks field 'facts'.*trace_facts=True"):
        explain.build_explanation(s, no_facts, p, token="t", extras={})
    broken = p.replace(chosen=p.chosen + 0.01)
    with pytest.raises(explain.ExplanationError, match=f"baseline \\+ residual of mode {CHOSEN}"):
        explain.build_explanation(s, trace, broken, token="t", extras={})
    batch = jax.tree.map(lambda x: np.asarray(x)[None], s)
    with pytest.raises(explain.ExplanationError, match="explain one frame"):
        explain.build_explanation(batch, trace, p, token="t", extras={})
    with pytest.raises(explain.ExplanationError, match="not JSON-ready"):
        explain.build_explanation(s, trace, p, token="t", extras={"callback": print})


class _HistoryEncoder(nnx.Module):
    """A light stand-in for the scene encoder (Planner's `encoder=` hook): Q_plan from the ego history.

    Parameters come from numpy, so building it compiles nothing; the encoder is not what these tests are about.
    """

    def __init__(self, d: int):
        rng = np.random.default_rng(1)
        self.base = nnx.Param(rng.normal(size=(M, d)).astype(np.float32))
        self.w = nnx.Param(rng.normal(size=(2, d)).astype(np.float32) / 5.0)

    def __call__(self, sample, *, deterministic):
        feat = sample.ego_history.xy[:, -1, :]  # (B, 2) the pose at -dt
        return (self.base[None] + (feat @ self.w)[:, None, :])[:, None]  # (B, 1, M, D)


def _tiny_planner(**overrides):
    c = model.get_section()
    c.d_model, c.num_heads, c.mlp_ratio, c.scene_layers, c.decoder_layers, c.dropout = 16, 2, 2, 1, 1, 0.0
    for k, v in overrides.items():
        c[k] = v
    rng = np.random.default_rng(0)
    anchors = np.cumsum(np.abs(rng.normal(size=(M, T, 2))) * [3.0, 0.5], axis=1).astype(np.float32)
    return model.Planner(c, anchors, rngs=nnx.Rngs(0), encoder=_HistoryEncoder(c.d_model))


@pytest.fixture(scope="module")
def tiny_planner():
    # Eager parameter initialisation (one XLA compile per shape) dominates: build one planner for the module.
    return _tiny_planner()


def test_decision_embedding_outputs_match_the_planner(frame, tiny_planner):
    s, _, trace = frame
    batch = jax.tree.map(lambda x: np.stack([np.asarray(x)] * 2), s)
    speed = vocab.code("speed", "zero")
    decision = types.Decision(
        action=np.array([8, 0], np.int32),
        speed=np.array([speed, speed], np.int32),
        tier=np.zeros(2, np.int32),
        valid=np.array([True, False]),
    )
    planner = tiny_planner
    out = explain.decision_embedding_outputs(planner, batch, decision)
    # The hand history is 5 m/s exactly, so v0 = V0 (model.use_ego_status is off); the embedder run eagerly
    # gives the reference d and b_v.
    scene = np.asarray(planner.encoder(batch, deterministic=True))[:, 0].mean(axis=1)  # the gate's scene input
    d, b_v = planner.decision_embedder(decision, np.full(2, V0, np.float32), scene)
    np.testing.assert_allclose(out["velocity_bias"], np.asarray(b_v), atol=1e-6)
    assert out["velocity_bias"][0] < 0 and out["velocity_bias"][1] == 0  # "zero" pulls 5 m/s down; invalid: none
    # "add" fusion: the query offset is the embedding d, the same for every mode; 0 for an invalid decision.
    np.testing.assert_allclose(out["query_offset_norm"][0], np.full(M, np.linalg.norm(d[0])), rtol=1e-5)
    np.testing.assert_allclose(out["query_offset_norm"][1], 0.0)
    assert out["query_offset_norm"].shape == out["query_norm"].shape == (2, M) and (out["query_norm"] > 0).all()
    # Wired into an explanation of frame 0.
    p0 = make_plan()
    p0 = p0.replace(
        velocity_bias=np.float32(out["velocity_bias"][0]), initial_speed=np.float32(V0 + out["velocity_bias"][0])
    )
    q = explain.frame_query_offset(out, 0, int(p0.chosen_mode))
    ex = explain.build_explanation(s, trace, p0, token="t", extras={"query_offset": q})
    e = ex["decision_embedding"]
    assert e["velocity_bias"] == pytest.approx(float(out["velocity_bias"][0]), abs=1e-6)
    assert e["measured_initial_speed"] == pytest.approx(V0, abs=1e-5)
    assert e["query_offset_norm"] == pytest.approx(float(np.linalg.norm(d[0])), rel=1e-5)
    with pytest.raises(explain.ExplanationError, match="use_asp = False"):
        explain.decision_embedding_outputs(_tiny_planner(use_asp=False), batch, decision)


def _trace(winner, fired, suggestions, overridden, rejected=()):
    return {
        "fired_axioms": fired,
        "suggestions": suggestions,
        "winner": winner,
        "overridden": overridden,
        "rejected_rules": list(rejected),
        "demoted_rules": [],
    }


def test_rule_report_hand_counts(frame):
    brake = {"source": "axiom:emergency_brake", "action": "emergency_stop", "speed": "zero", "tier": "emergency"}
    default = {"source": "axiom:default", "action": "keep_lane", "speed": "current", "tier": "comfort"}
    r1 = {"source": "rule:r1", "action": "keep_lane", "speed": "slow", "tier": "safety", "origin": "template"}
    r2 = {"source": "rule:r2", "action": "keep_lane", "speed": "slow", "tier": "comfort", "origin": "template"}
    t1 = _trace(
        brake,
        ["default", "emergency_brake"],
        [default, brake, r1, r2],
        [{"suggestion": s, "lost_to": brake["source"], "reason": "lower tier"} for s in (default, r1, r2)],
        rejected=[{"rule": "x :- y.", "reason": "head", "source": "template"}],
    )
    t2 = _trace(r1, ["default"], [default, r1], [{"suggestion": default, "lost_to": "rule:r1", "reason": "lower tier"}])
    rep = explain.rule_report([t1, t2, frame[2]])
    assert rep["frames"] == 3
    real = frame[2]  # the real trace of the hand frame: emergency_brake wins there too
    assert rep["axioms"]["emergency_brake"] == {"fired": 2, "suggested": 2, "won": 2, "overridden": 0}
    assert rep["axioms"]["default"]["fired"] == 3 and rep["axioms"]["default"]["overridden"] == 3
    # Two template rules overridden in t1 count once for that frame.
    tmpl = rep["extracted_rules"]["template"]
    n_real_over = int(any(o["suggestion"]["source"].startswith("rule:") for o in real["overridden"]))
    assert tmpl["won"] == 1 and tmpl["rejected"] == 1 and tmpl["overridden"] == 1 + n_real_over
    assert rep["winners"] == {"axiom:emergency_brake": 2, "rule:template": 1}
    assert rep["winner_tiers"]["emergency"] == 2 and rep["winner_tiers"]["safety"] == 1
    assert json.loads(json.dumps(rep)) == rep
    with pytest.raises(explain.ExplanationError, match="trace 0 lacks field 'winner'"):
        explain.rule_report([{"fired_axioms": [], "suggestions": [], "overridden": []}])


def test_a_trace_without_facts_is_decided_afresh_on_the_frame(frame):
    s, _, trace = frame
    scenes = []

    def decide(scene):
        scenes.append(scene)
        return Reasoner().decide(scene)

    # a trace with its facts is used as it is, nothing decided
    assert explain.trace_with_facts(trace, s, decide) is trace and scenes == []
    # none, or one precomputed without facts: the frame's own scene decided, the facts of its encoding
    for given in (None, {**trace, "facts": None}):
        got = explain.trace_with_facts(given, s, decide)
        assert got["facts"] == trace["facts"] and got["winner"] == trace["winner"]
    assert len(scenes) == 2 and all(sc == scene_from_sample(s) for sc in scenes)


def test_use_kbm_extra(frame):
    d = _build(frame, use_kbm=False)
    assert d["controls"]["has_kbm"] is False
    assert any("none (model.use_kbm off" in x for x in explain.describe(d))


def test_explain_frame_and_write(frame, tiny_planner, tmp_path, capsys):
    s, _, trace = frame
    planner = tiny_planner
    ex, plan = explain.explain_frame(planner, s, trace, token="tok-7", extras={"checkpoint_step": 5})
    plan.validate()
    assert np.shape(plan.chosen) == (T, 2)
    e = ex["decision_embedding"]
    assert e["used"] and e["velocity_bias"] == pytest.approx(float(plan.velocity_bias), abs=1e-6)
    # The winner was "emergency_stop/zero": the bias pulls the 5 m/s ego toward 0.
    assert e["velocity_bias"] < 0 and e["measured_initial_speed"] == pytest.approx(V0, abs=1e-5)
    assert e["query_offset_norm"] > 0 and e["query_norm"] > 0
    assert ex["arbitration"]["decision"] == {
        "action": "emergency_stop",
        "speed": "zero",
        "tier": "emergency",
        "valid": True,
    }
    np.testing.assert_allclose(ex["trajectory"], plan.chosen, atol=1e-6)
    assert ex["controls"]["has_kbm"] is True and ex["provenance"] == {"checkpoint_step": 5}
    cfg = viz.get_section()
    cfg.dpi = 40
    paths = explain.write_explanation(ex, s, plan, tmp_path / "out", config=cfg)
    out = capsys.readouterr().out
    assert f"wrote {paths['json']}" in out and f"wrote {paths['png']} (720 x 360 px" in out
    assert explain.validate_explanation(json.loads(paths["json"].read_text())) == ex
    assert paths["png"].name == "explain_tok-7.png" and paths["png"].stat().st_size > 10_000


# --- `nsjax explain` end to end on the tiny trained run of tests/test_eval.py ---------------------------


def _midpoint_rollout(v0, acc, steer, *, dt, wheelbase, substeps):
    """Numpy reference of the KBM (explicit midpoint, `substeps` per dt) from (0, 0, v0, 0): (T, 4)."""

    def f(s, a, d):
        return np.array([s[2] * np.cos(s[3]), s[2] * np.sin(s[3]), a, s[2] * np.tan(d) / wheelbase])

    s, out, h = np.array([0.0, 0.0, v0, 0.0]), [], dt / substeps
    for a, d in zip(acc, steer):
        for _ in range(substeps):
            s = s + h * f(s + 0.5 * h * f(s, a, d), a, d)
        out.append(s)
    return np.array(out)


@pytest.fixture(scope="module")
def explained(tmp_path_factory):
    """`nsjax explain` of the first frame won by a non-default axiom (else frame 0) of the tiny run's val split."""
    import contextlib
    import io

    from nsjax import cli
    from nsjax.data import store as store_lib
    from nsjax.workdir import inputs
    from test_eval import TINY, load_traces, tiny_config, trained_run

    workdir = trained_run(tmp_path_factory)
    config = tiny_config(workdir)
    prepared = inputs.prepare(config, workdir)
    store = store_lib.open_store(prepared.val_store)
    traces = load_traces(prepared.val_decisions / "traces.jsonl")
    tokens = [str(t) for t in store.tokens]
    # A frame with a past pose: a scene's first keyframe starts from the learned speed (Planner.start_speed),
    # which the by-hand v0 below (from the history) does not model.
    has_past = [bool(np.asarray(store.sample(i).ego_history.valid)[-1]) for i in range(len(tokens))]
    won = [
        i
        for i, t in enumerate(tokens)
        if traces[t]["winner"]["source"] not in ("axiom:default",)
        and traces[t]["winner"]["source"].startswith("axiom:")
        and has_past[i]
    ]
    i = won[0] if won else next(i for i in range(len(tokens)) if has_past[i])
    out = workdir / "explain"
    base = ["explain", "--config", str(config_path()), "--workdir", str(workdir), "--out", str(out)]
    over = [f"inputs.data_dir={str(workdir / 'data')!r}", *TINY]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main([*base, "--sample", tokens[i], *over])
    assert rc == 0, buf.getvalue()
    stem = "explain_" + tokens[i]
    return {
        "workdir": workdir,
        "config": config,
        "store": store,
        "i": i,
        "token": tokens[i],
        "trace": traces[tokens[i]],
        "prepared": prepared,
        "json": out / f"{stem}.json",
        "png": out / f"{stem}.png",
        "stdout": buf.getvalue(),
        "base": base,
        "over": over,
    }


def config_path():
    from test_eval import SMOKE

    return SMOKE


def test_nsjax_explain_every_field_of_the_chain(explained):
    from nsjax.evaluate import predict
    from nsjax.model import initial_speed
    from nsjax.workdir import checkpoint
    from nsjax.data.decisions import load_decisions

    d = json.loads(explained["json"].read_text())
    explain.validate_explanation(d)  # every field present with its type, shapes, trajectory = baseline + residual
    assert explained["png"].stat().st_size > 50_000
    config, trace, i, tok = explained["config"], explained["trace"], explained["i"], explained["token"]
    sample = explained["store"].sample(i)
    mc = config.model
    assert d["token"] == tok and d["frame"]["index"] == int(sample.index) and d["frame"]["dt"] == mc.dt
    assert d["frame"]["command"] == vocab.COMMANDS[int(sample.command)]
    # 1. Perceived facts and 2.-3. fired axioms / suggestions: exactly the precomputed decision's trace.
    assert d["perception"]["facts"] == trace["facts"] and d["perception"]["objects"] == trace["objects"]
    assert len(d["perception"]["agents"]) == len(scene_from_sample(sample)["objects"])
    for f in ("fired_axioms", "suggestions", "rejected_rules", "timing_ms"):
        assert d["reasoning"][f] == trace[f], f
    assert "default" in d["reasoning"]["fired_axioms"]
    # 4. Arbitration: the winner of the trace; the decision the planner saw is the decisions store's entry.
    assert d["arbitration"]["winner"] == trace["winner"] and d["arbitration"]["overridden"] == trace["overridden"]
    action, speed, tier, found = load_decisions(explained["prepared"].val_decisions).lookup(np.array([tok]))
    assert d["arbitration"]["decision"] == {
        "action": vocab.ACTIONS[action[0]],
        "speed": vocab.SPEEDS[speed[0]],
        "tier": vocab.RULE_TYPES[tier[0]],
        "valid": bool(found[0]),
    }
    assert (d["arbitration"]["decision"]["action"], d["arbitration"]["decision"]["speed"]) == (
        trace["winner"]["action"],
        trace["winner"]["speed"],
    )
    # 5. Decision embedding: b_v and ||d|| from the embedder run on its own (eagerly, no jit), v0 from the history.
    planner, step = checkpoint.load_planner(config, explained["workdir"])
    batch = jax.tree.map(lambda x: np.asarray(x)[None], sample)
    dec = types.Decision(action=action, speed=speed, tier=tier, valid=found)
    v0 = float(np.asarray(initial_speed(batch, use_ego_status=mc.use_ego_status))[0])
    scene = np.asarray(planner.encoder(batch, deterministic=True))[:, 0].mean(axis=1)
    emb, b_v = planner.decision_embedder(dec, np.array([v0], np.float32), scene)
    e = d["decision_embedding"]
    assert e["used"] is True
    assert (
        e["velocity_bias"] == pytest.approx(float(b_v[0]), abs=1e-5) and abs(e["velocity_bias"]) <= mc.max_velocity_bias
    )
    assert e["measured_initial_speed"] == pytest.approx(v0, abs=1e-4)
    assert e["initial_speed"] == pytest.approx(v0 + float(b_v[0]), abs=1e-4)
    assert e["query_offset_norm"] == pytest.approx(float(np.linalg.norm(emb[0])), rel=1e-4)  # "add" fusion: ||d||
    assert e["relative_query_offset"] == pytest.approx(e["query_offset_norm"] / e["query_norm"])
    # Modes: the chosen one serves the frame's command and scores best among that command's modes.
    modes = d["modes"]
    k = mc.modes_per_command
    assert modes["chosen"] // k == int(sample.command) and modes["command"] == d["frame"]["command"]
    probs = np.asarray(modes["probabilities"])
    assert probs.sum() == pytest.approx(1.0) and modes["chosen"] == int(sample.command) * k + np.argmax(
        probs[int(sample.command) * k : (int(sample.command) + 1) * k]
    )
    # 6. Controls within their bounds; the physics baseline is the KBM rollout of exactly these controls.
    c = d["controls"]
    acc, steer = np.asarray(c["acceleration"]), np.asarray(c["steering"])
    assert c["mode"] == modes["chosen"] and c["has_kbm"] is True
    assert np.abs(acc).max() <= mc.a_max + 1e-6 and np.abs(steer).max() <= mc.delta_max + 1e-6
    assert (c["min_acceleration"], c["max_acceleration"]) == (pytest.approx(acc.min()), pytest.approx(acc.max()))
    assert c["max_abs_steering"] == pytest.approx(np.abs(steer).max())
    ref = _midpoint_rollout(e["initial_speed"], acc, steer, dt=mc.dt, wheelbase=mc.wheelbase, substeps=mc.kbm_substeps)
    np.testing.assert_allclose(d["baseline"], ref[:, :2], atol=2e-3)
    assert c["final_speed"] == pytest.approx(ref[-1, 2], abs=1e-3)
    # 7. Residual: lambda tanh(.) bounded per coordinate, norms as reported.
    r = np.asarray(d["residual"]["xy"])
    assert np.abs(r).max() <= mc.residual_scale + 1e-6
    assert d["residual"]["max_norm"] == pytest.approx(np.linalg.norm(r, axis=-1).max())
    assert d["residual"]["mean_norm"] == pytest.approx(np.linalg.norm(r, axis=-1).mean())
    # 8. Final trajectory = baseline + residual = the chosen mode = what the batched eval forward plans.
    traj = np.asarray(d["trajectory"])
    np.testing.assert_allclose(traj, np.asarray(d["baseline"]) + r, atol=1e-4)
    np.testing.assert_allclose(traj, np.asarray(modes["trajectories"])[modes["chosen"]], atol=1e-5)
    plan = predict.make_forward(planner)(batch, dec)
    np.testing.assert_allclose(traj, np.asarray(plan.chosen)[0], atol=1e-4)
    assert int(np.asarray(plan.chosen_mode)[0]) == modes["chosen"]
    gt = d["ground_truth"]
    np.testing.assert_allclose(gt["xy"], np.asarray(sample.future.xy), atol=1e-6)
    valid = np.asarray(gt["valid"])
    np.testing.assert_allclose(
        np.asarray(gt["l2"], float)[valid], np.linalg.norm(traj - gt["xy"], axis=-1)[valid], atol=1e-5
    )
    ap = d["action_prediction"]
    assert ap["action"] == max(ap["probabilities"], key=ap["probabilities"].get)
    assert d["provenance"]["checkpoint_step"] == step == 2 and d["provenance"]["store_index"] == i
    assert d["provenance"]["config"] == {"use_kbm": True, "use_asp": True}
    # The chain in words on stdout, and where the files went.
    out = explained["stdout"]
    w = trace["winner"]
    assert f"4. WINNER: {w['source']} -> {w['action']}/{w['speed']} [{w['tier']}]" in out
    assert f"b_v = {e['velocity_bias']:+.2f} m/s" in out
    assert f"wrote {explained['json']}" in out and f"wrote {explained['png']}" in out


def test_nsjax_explain_bad_sample(explained, capsys):
    from nsjax import cli

    n = len(explained["store"])
    assert cli.main([*explained["base"], "--sample", str(n), *explained["over"]]) == 2
    assert f"--sample {n}: index out of range for a store of {n} samples" in capsys.readouterr().err
    assert cli.main([*explained["base"], "--sample", "not-a-token", *explained["over"]]) == 2
    assert "not-a-token" in capsys.readouterr().err


def test_the_schema_doc_is_generated_from_the_one_definition():
    from nsjax.evaluate.explain import schema
    from tests.conftest import REPO_ROOT

    doc = (REPO_ROOT / "docs" / "explanation.md").read_text()
    assert doc == schema.schema_markdown(), (
        "docs/explanation.md is stale: python -m nsjax.evaluate.explain.schema > docs/explanation.md"
    )
    assert all(f"| `{f.path}` |" in doc for f in schema.FIELDS) and len(schema.FIELDS) == len(explain.REQUIRED_FIELDS)
