"""The vectorised gradient phase equals the reference's sequential loop over the learners.

Reference (docs/faithfulness.md, 'gradient schedule'): for learner i = 0..L-1 in turn,
actor_steps // L critic steps with target actions from learner i as sampled, then actor_steps
actor steps of learner i from a fresh Adam against the critic as it is now.
`gradient_schedule.gradient_phase` runs the critic blocks in a `lax.scan` and the actor blocks at
once under `jax.vmap`. Step i of a block draws its minibatch (and target noise) from
fold_in(block key, i).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tiny_config

from cemrl_jax import cem as cem_lib
from cemrl_jax import replay
from cemrl_jax.algos.gradient_schedule import gradient_phase
from cemrl_jax.networks import make_actor, make_critic
from cemrl_jax.replay import Transition
from cemrl_jax.td3 import make_td3


def sequential_phase(td3, config, key, learners, critic, buffer, actor_steps, final_critic=None):
    """Plain Python loops over learners and steps, with gradient_phase's key schedule.

    With `final_critic`, every actor block trains against it instead (a wrong schedule).
    """
    num_learners = config.num_learners
    key_critic, key_actor = jax.random.split(key)
    critic_keys = jax.random.split(key_critic, num_learners)
    actor_keys = jax.random.split(key_actor, num_learners)
    update_critic, update_actor = jax.jit(td3.update_critic), jax.jit(td3.update_actor)
    sample = jax.jit(replay.sample, static_argnums=2)
    fold_in, split = jax.jit(jax.random.fold_in), jax.jit(jax.random.split)
    trained = []
    for i in range(num_learners):
        learner = jax.tree.map(lambda x, i=i: x[i], learners)
        key_batch, key_noise = split(critic_keys[i])
        for step in range(actor_steps // num_learners):  # critic block i
            batch = sample(fold_in(key_batch, step), buffer, config.batch_size)
            # learner i as sampled
            critic, _ = update_critic(fold_in(key_noise, step), critic, learner, batch)
        against = critic.params if final_critic is None else final_critic
        actor = td3.init_actor(learner)  # a fresh Adam
        key_batch, _ = split(actor_keys[i])
        for step in range(actor_steps):  # actor block i, against the critic after block i
            batch = sample(fold_in(key_batch, step), buffer, config.batch_size)
            actor, _ = update_actor(actor, against, batch)
        trained.append(actor.params)
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trained), critic


@pytest.fixture(scope="module")
def phase_inputs():
    config = tiny_config(actor_lr=3e-3, critic_lr=3e-3)
    obs_size = action_size = 2
    actor, critic_net = make_actor(config, action_size), make_critic(config)
    td3 = make_td3(config, actor, critic_net)
    rng = np.random.default_rng(0)
    num = 300
    data = Transition(
        obs=rng.uniform(-1, 1, (num, obs_size)).astype(np.float32),
        action=rng.uniform(-1, 1, (num, action_size)).astype(np.float32),
        reward=rng.standard_normal(num).astype(np.float32),
        next_obs=rng.uniform(-1, 1, (num, obs_size)).astype(np.float32),
        done=(rng.uniform(size=num) < 0.1).astype(np.float32),
    )
    cem = cem_lib.make_cem(config.replace(sigma_init=1e-2))

    @jax.jit  # one compilation for all the inputs
    def make_inputs(key):
        key_actor, key_critic, key_pop = jax.random.split(key, 3)
        mean = actor.init(key_actor, jnp.zeros(obs_size))
        learners = jax.tree.map(
            lambda x: x[: config.num_learners], cem.ask(key_pop, cem.init(mean))
        )
        critic = td3.init_critic(
            critic_net.init(key_critic, jnp.zeros(obs_size), jnp.zeros(action_size))
        )
        buffer = replay.add(
            replay.init(config.buffer_size, obs_size, action_size), data, jnp.ones(num, bool)
        )
        return learners, critic, buffer

    learners, critic, buffer = make_inputs(jax.random.key(0))
    phase = jax.jit(lambda *args: gradient_phase(td3, config, *args))
    return config, td3, learners, critic, buffer, phase


def assert_trees_close(actual, expected):
    assert jax.tree.structure(actual) == jax.tree.structure(expected)
    for a, e in zip(jax.tree.leaves(actual), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(e), rtol=2e-5, atol=2e-6)


def test_vectorised_phase_equals_the_sequential_loop(phase_inputs):
    config, td3, learners, critic, buffer, phase = phase_inputs
    actor_steps = 12  # not a multiple of num_learners: 12 // 5 = 2 critic steps per learner
    key = jax.random.key(42)
    trained, new_critic, metrics = phase(key, learners, critic, buffer, jnp.int32(actor_steps))
    expected_trained, expected_critic = sequential_phase(
        td3, config, key, learners, critic, buffer, actor_steps
    )
    assert_trees_close(new_critic.params, expected_critic.params)
    assert_trees_close(new_critic.target_params, expected_critic.target_params)
    assert_trees_close(new_critic.opt_state, expected_critic.opt_state)
    assert_trees_close(trained, expected_trained)
    assert int(new_critic.opt_state[0].count) == 2 * config.num_learners
    assert int(metrics["critic_steps"]) == 2 * config.num_learners
    # Everything moved: learners differ from their sampled selves and from one another.
    for t, s in zip(jax.tree.leaves(trained), jax.tree.leaves(learners), strict=True):
        assert not np.allclose(t, s)
    # Actor blocks all against the *final* critic would give other learners: the test can tell.
    wrong, _ = sequential_phase(
        td3, config, key, learners, critic, buffer, actor_steps, final_critic=new_critic.params
    )
    assert not all(
        np.allclose(a, b, rtol=2e-5, atol=2e-6)
        for a, b in zip(jax.tree.leaves(wrong), jax.tree.leaves(expected_trained), strict=True)
    )


def test_zero_actor_steps_is_a_no_op(phase_inputs):
    """Before start_steps the phase runs with actor_steps = 0: nothing may change."""
    config, td3, learners, critic, buffer, phase = phase_inputs
    trained, new_critic, metrics = phase(jax.random.key(1), learners, critic, buffer, jnp.int32(0))
    before, after = jax.tree.leaves((learners, critic)), jax.tree.leaves((trained, new_critic))
    for a, b in zip(after, before, strict=True):
        np.testing.assert_array_equal(a, b)
    assert float(metrics["critic_loss"]) == 0.0 and float(metrics["actor_loss"]) == 0.0
