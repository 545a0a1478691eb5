"""Left-right mirroring (`nsjax.data.augment`): codes, geometry, physics and the train step's use of it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nsjax import config as config_lib, kbm, model as model_lib, vocab
from nsjax.config import ConfigError
from nsjax.data import augment, pipeline
from nsjax import optim
from nsjax.train import loop, step as step_lib
from nsjax.workdir import config as workdir_config, inputs, state as state_lib
from tests.conftest import REPO_ROOT

SMOKE = REPO_ROOT / "experiments" / "smoke.py"


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    data = tmp_path_factory.mktemp("augment-data")
    config = config_lib.load_config(SMOKE, [f"inputs.data_dir={str(data)!r}"])
    return config, inputs.prepare(config, data)


@pytest.fixture(scope="module")
def batch(prepared):
    config, prep = prepared
    it = iter(pipeline.make_dataset(prep.train_store, decisions_dir=prep.train_decisions, batch_size=8, seed=0))
    return jax.tree.map(np.asarray, next(it))


def test_codes_swap_sides_by_hand():
    a = vocab.ACTIONS.index
    assert augment.MIRRORED_COMMAND.tolist() == [vocab.COMMANDS.index(c) for c in ("right", "left", "straight")]
    want = {"keep_lane": "keep_lane", "change_lane_left": "change_lane_right", "change_lane_right": "change_lane_left",
            "turn_left": "turn_right", "turn_right": "turn_left", "nudge_left": "nudge_right",
            "nudge_right": "nudge_left", "yield": "yield", "emergency_stop": "emergency_stop"}  # fmt: skip
    assert augment.MIRRORED_ACTION.tolist() == [a(want[n]) for n in vocab.ACTIONS]


def test_mirror_negates_lateral_geometry_of_flipped_rows_only(batch):
    flip = np.arange(8) % 2 == 0
    mirror = jax.jit(augment.mirror)
    s, d = mirror(batch.sample, batch.decision, jnp.asarray(flip))
    s0 = batch.sample
    for got, src in ((s.ego_history.xy, s0.ego_history.xy), (s.future.xy, s0.future.xy),
                     (s.agents.boxes.center, s0.agents.boxes.center), (s.agents.velocity, s0.agents.velocity),
                     (s.future_boxes.center, s0.future_boxes.center), (s.map.points, s0.map.points)):  # fmt: skip
        got, src = np.asarray(got), np.asarray(src)
        np.testing.assert_array_equal(got[flip][..., 0], src[flip][..., 0])
        np.testing.assert_array_equal(got[flip][..., 1], -src[flip][..., 1])
        np.testing.assert_array_equal(got[~flip], src[~flip])
    np.testing.assert_array_equal(np.asarray(s.future.yaw)[flip], -s0.future.yaw[flip])
    np.testing.assert_array_equal(np.asarray(s.ego_state.yaw_rate)[flip], -s0.ego_state.yaw_rate[flip])
    np.testing.assert_array_equal(np.asarray(s.ego_state.speed), s0.ego_state.speed)
    np.testing.assert_array_equal(np.asarray(s.command)[flip], augment.MIRRORED_COMMAND[s0.command[flip]])
    np.testing.assert_array_equal(np.asarray(s.command)[~flip], s0.command[~flip])
    np.testing.assert_array_equal(np.asarray(d.action)[flip], augment.MIRRORED_ACTION[batch.decision.action[flip]])
    np.testing.assert_array_equal(np.asarray(d.speed), batch.decision.speed)
    # Twice is the identity (against the batch passed through jit, which keeps float64 timestamps as float32).
    s2, d2 = mirror(s, d, jnp.asarray(flip))
    for x, y in zip(jax.tree.leaves((s2, d2)), jax.tree.leaves(jax.jit(lambda t: t)((s0, batch.decision)))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_mirrored_history_gives_mirrored_kinematics_and_reachable_future(batch):
    """Independent of the mirror code: the bicycle model with negated steering drives the mirrored path."""
    flip = jnp.ones(8, bool)
    s, _ = augment.mirror(batch.sample, batch.decision, flip)
    k0, k1 = (
        jax.jit(model_lib.history_kinematics)(batch.sample.ego_history),
        jax.jit(model_lib.history_kinematics)(s.ego_history),
    )
    np.testing.assert_allclose(np.asarray(k1.speed), np.asarray(k0.speed), atol=1e-6)
    np.testing.assert_allclose(np.asarray(k1.acceleration), np.asarray(k0.acceleration), atol=1e-6)
    np.testing.assert_allclose(np.asarray(k1.yaw_rate), -np.asarray(k0.yaw_rate), atol=1e-6)
    controls = jnp.stack([jnp.linspace(-1.0, 1.0, 6), jnp.linspace(0.2, -0.1, 6)], axis=-1)
    start = jnp.asarray([0.0, 0.0, 8.0, 0.0])
    roll = jax.jit(kbm.rollout)
    ref, mirrored = roll(start, controls), roll(start, controls * jnp.asarray([1.0, -1.0]))
    np.testing.assert_allclose(np.asarray(mirrored[:, 1]), -np.asarray(ref[:, 1]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(mirrored[:, 3]), -np.asarray(ref[:, 3]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(mirrored[:, [0, 2]]), np.asarray(ref[:, [0, 2]]), atol=1e-5)


def test_train_step_mirrors_inside_the_step(prepared, batch):
    """mirror_probability=1 on a batch == no augmentation on the batch mirrored beforehand (same key)."""
    config, prep = prepared
    anchors = model_lib.fit_anchors(config, prep.train_store)
    tx = optim.make_optimizer(config.train)
    mesh = step_lib.make_mesh(1)
    graphdef, state = state_lib.init_state(model_lib.build_model(config, anchors), tx)
    key = jax.random.PRNGKey(0)
    always = config_lib.load_config(SMOKE, ["train.mirror_probability=1.0"])
    with_aug = step_lib.make_train_step(
        graphdef, tx, loop.make_loss_fn(config), mesh, augment=loop.make_augment(always)
    )
    plain = step_lib.make_train_step(graphdef, tx, loop.make_loss_fn(config), mesh)
    assert loop.make_augment(config) is None  # the default mirrors nothing
    sample, decision = augment.mirror(batch.sample, batch.decision, jnp.ones(8, bool))
    pre = batch.replace(sample=sample, decision=decision)
    copy = lambda st: jax.tree.map(jnp.copy, st)  # noqa: E731 (the steps donate their state)
    _, m_aug = with_aug(copy(state), step_lib.shard_batch(batch, mesh), key)
    _, m_pre = plain(copy(state), step_lib.shard_batch(pre, mesh), key)
    _, m_raw = plain(copy(state), step_lib.shard_batch(batch, mesh), key)
    np.testing.assert_allclose(float(m_aug["loss"]), float(m_pre["loss"]), rtol=1e-5)
    assert abs(float(m_aug["loss"]) - float(m_raw["loss"])) > 1e-4  # mirroring changed what the step saw


def test_mirror_probability_outside_0_1_is_refused():
    config = config_lib.load_config(SMOKE, ["train.mirror_probability=1.5"])
    with pytest.raises(ConfigError, match="train.mirror_probability=1.5"):
        workdir_config.check_config(config)
