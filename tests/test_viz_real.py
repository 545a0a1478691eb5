"""Explanation JSON and figure for a real nuScenes-mini frame (scene-0061) with a physics-only KBM plan."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.colors import to_rgb

from nsjax import kbm, model, types, vocab, viz
from nsjax.data import scenarionet, scene, schema
from nsjax.evaluate import explain
from nsjax.reasoning import Reasoner, scene_from_sample

SCENE = "sd_nuscenes_v1.0-mini_scene-0061.pkl"
FRAME = 20  # keyframe 10 s into the scene: the ego drives ~5 m/s among parked cars and pedestrians
DT = 0.5  # s
STEERS = np.linspace(-0.3, 0.3, 6)  # rad, the constant front-wheel angle of each command's 6 modes


@pytest.fixture(scope="module")
def real_frame(shared_data):
    path = shared_data / "nuscenes-mini-scenarionet" / SCENE
    log = scenarionet.scene_from_scenario(scenarionet.load_pickle(path), where=str(path))
    record = scene.scene_records(log, 0, scene.Shapes())[FRAME]
    return schema.sample_from_arrays(record, FRAME), log.sample_tokens[FRAME]


@jax.jit
def physics_plan(sample: types.Sample, decision: types.Decision) -> types.Plan:
    """Constant speed and constant steering per mode (a = 0), decided velocity bias with a half-open gate."""
    v0 = model.estimate_initial_speed(sample.ego_history)
    targets = model.speed_target_table(model.SPEED_TARGETS)
    b_v = model.velocity_bias(0.0, decision.speed, v0, decision.valid, targets=targets, max_bias=4.0)
    steer = jnp.tile(jnp.asarray(STEERS, jnp.float32), vocab.NUM_COMMANDS)
    controls = jnp.stack([jnp.zeros((18, 6)), jnp.broadcast_to(steer[:, None], (18, 6))], -1)
    state0 = jnp.broadcast_to(jnp.stack([0.0, 0.0, v0 + b_v, 0.0]), (18, 4))
    baseline = kbm.rollout(state0, controls, dt=DT)[..., :2]
    return model.make_plan(
        controls=controls,
        baseline=baseline,
        residual=jnp.zeros_like(baseline),
        mode_logits=-jnp.abs(steer),
        action_logits=jnp.zeros(vocab.NUM_ACTIONS),
        command=sample.command,
        initial_speed=v0 + b_v,
        velocity_bias=b_v,
    )


def test_real_frame_explanation_and_figure(real_frame, tmp_path):
    sample, token = real_frame
    decision = Reasoner().decide(scene_from_sample(sample))
    a, s, t = decision.codes
    dec = types.Decision(action=np.int32(a), speed=np.int32(s), tier=np.int32(t), valid=np.bool_(True))
    plan = jax.tree.map(np.asarray, physics_plan(sample, dec))
    ex = explain.build_explanation(sample, decision.trace, plan, token=token, extras={"dt": DT, "use_asp": True})
    (tmp_path / "explain.json").write_text(json.dumps(ex))

    n_agents = int(np.asarray(sample.agents.valid).sum())
    assert len(ex["perception"]["agents"]) == n_agents > 10 and ex["perception"]["facts"] == decision.trace["facts"]
    assert ex["arbitration"]["winner"]["action"] == decision.action and ex["reasoning"]["fired_axioms"]
    # b_v = sigmoid(0) * clip(target - v0, +-4), v0 from the real ego history.
    v0 = ex["decision_embedding"]["measured_initial_speed"]
    target = model.speed_target_table(model.SPEED_TARGETS)[s]
    want = 0.0 if vocab.SPEEDS[s] == "current" else 0.5 * float(np.clip(target - v0, -4.0, 4.0))
    assert ex["decision_embedding"]["velocity_bias"] == pytest.approx(want, abs=1e-5)
    assert 2.0 < v0 < 8.0  # the ego moves at city speed here
    # The command's least-steering mode wins; KBM with a = 0: the RK2 chord per step is exactly v0' dt,
    # so the finite-difference speed equals the integrated speed on every mode.
    assert ex["modes"]["chosen"] // (18 // vocab.NUM_COMMANDS) == int(sample.command)
    prof = viz.profiles(plan, sample, dt=DT)
    v0p = ex["decision_embedding"]["initial_speed"]
    np.testing.assert_allclose(prof["kbm_speed"], v0p, rtol=1e-6)
    np.testing.assert_allclose(prof["plan_speed"], v0p, rtol=1e-4)
    assert ex["residual"]["max_norm"] == 0.0
    np.testing.assert_allclose(ex["trajectory"], ex["baseline"])
    assert np.count_nonzero(np.isfinite(prof["gt_speed"])) >= 5

    cfg = viz.get_section()
    cfg.dpi = 50
    path = viz.save_figure(
        viz.explanation_figure(ex, sample, plan, chain=explain.describe(ex), config=cfg),
        tmp_path / "explain.png",
        quiet=True,
    )
    img = mpimg.imread(path)[..., :3]
    assert img.shape == (450, 900, 3)
    close = lambda c, tol: bool((np.abs(img - np.asarray(to_rgb(c))).max(axis=-1) < tol).any())  # noqa: E731
    assert close(viz.MAP_STYLES["road_boundary"][0], 0.03)  # the real map is drawn
    assert close(1.0 - 0.35 * (1.0 - np.asarray(to_rgb(viz.CATEGORY_COLORS["vehicle"]))), 0.02)  # real cars
