"""Speed options compute the same thing: `loop_unroll` (default 8), `flat_optimizer`,
`presample_draws`, and the actor loss evaluating head 1 of the critic only.

`loop_unroll` (fewer while-loop round trips on a GPU) computes the same steps.
The unrolled loop runs `unroll` steps per iteration for as many whole groups as the traced step
count holds, then the rest one at a time, so it runs exactly the steps of the plain loop. It is
the same computation, not the same program: XLA may order a reduction differently inside a
larger loop body, so a gradient can differ in its last bit (on CPU we see ~1e-9 in the Adam
moments of one bias); hence exact equality for the loop itself and a tight tolerance for whole
generations.
"""

from __future__ import annotations

import functools
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tiny_config

from cemrl_jax import make_trainer
from cemrl_jax.core import fori_loop


@pytest.mark.parametrize("unroll", [2, 3, 8])
def test_unrolled_fori_loop_runs_exactly_the_plain_loops_steps(unroll):
    def body(i, carry):
        x, count = carry
        return jnp.sin(x) * 1.5 + 0.01 * i, count + 1

    @jax.jit
    def both(num_steps):
        init = (jnp.linspace(-1.0, 1.0, 5), jnp.int32(0))
        plain = jax.lax.fori_loop(0, num_steps, body, init)
        return plain, fori_loop(num_steps, body, init, unroll)

    for num_steps in (0, 1, unroll - 1, unroll, unroll + 1, 3 * unroll + 2):
        (x, count), (x_u, count_u) = both(jnp.int32(num_steps))
        assert int(count) == int(count_u) == num_steps
        np.testing.assert_array_equal(np.asarray(x), np.asarray(x_u))


@functools.cache  # the plain loop's generations serve two tests
def _generations(algo: str, unroll: int, generations: int = 3):
    # start_steps=20: learning is on from the third generation on (10 episodes of <= 10 steps).
    trainer = make_trainer(tiny_config(algo=algo, loop_unroll=unroll, start_steps=20))
    state = trainer.init(jax.random.PRNGKey(0))
    step = jax.jit(trainer.step)
    rows = []
    for _ in range(generations):
        state, metrics = step(state)
        rows.append(metrics)
    return state, rows


@pytest.mark.parametrize("algo", ["cem_td3", "td3"])  # algos/cem_rl.py's loops; algos/common.py's
def test_unrolled_training_equals_the_plain_loop(algo):
    state_1, rows_1 = _generations(algo, unroll=1)
    state_u, rows_u = _generations(algo, unroll=3)  # 3: the step counts are not multiples
    assert int(state_1.total_steps) == int(state_u.total_steps)
    steps = [int(m["critic_steps"]) for m in rows_1]
    assert steps == [int(m["critic_steps"]) for m in rows_u] and max(steps) > 0
    leaves_1, leaves_u = jax.tree.leaves((state_1, rows_1)), jax.tree.leaves((state_u, rows_u))
    assert len(leaves_1) == len(leaves_u)
    for a, b in zip(leaves_1, leaves_u, strict=True):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        else:
            np.testing.assert_array_equal(a, b)


def test_flat_optimizer_is_the_same_adam():
    """optax.flatten runs Adam's elementwise update on one concatenated vector: same numbers."""
    from cemrl_jax.networks import make_actor, make_critic
    from cemrl_jax.replay import Transition
    from cemrl_jax.td3 import make_td3

    results, opt_leaves = [], []
    for flat in (False, True):
        config = tiny_config(flat_optimizer=flat)
        actor, critic_net = make_actor(config, 2), make_critic(config)
        td3 = make_td3(config, actor, critic_net)
        key = jax.random.PRNGKey(3)
        obs, act = jnp.zeros((2,)), jnp.zeros((2,))
        actor_params = actor.init(key, obs)
        critic = td3.init_critic(critic_net.init(key, obs, act))
        learner = td3.init_actor(actor_params)
        k = jax.random.split(key, 5)
        batch = Transition(
            obs=jax.random.normal(k[0], (16, 2)),
            action=jax.random.uniform(k[1], (16, 2), minval=-1, maxval=1),
            reward=jax.random.normal(k[2], (16,)),
            next_obs=jax.random.normal(k[3], (16, 2)),
            done=jnp.zeros((16,)),
        )
        for i in range(3):
            critic, _ = td3.update_critic(jax.random.fold_in(key, i), critic, actor_params, batch)
            learner, _ = td3.update_actor(learner, critic.params, batch)
        results.append(jax.tree.leaves((critic.params, critic.target_params, learner.params)))
        opt_leaves.append(len(jax.tree.leaves(critic.opt_state)))
    assert opt_leaves[1] < opt_leaves[0]  # the flat Adam keeps one vector per moment
    for a, b in zip(*results, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-8)


def _phase_inputs(config, num=200):
    from cemrl_jax import replay
    from cemrl_jax.networks import make_actor, make_critic
    from cemrl_jax.replay import Transition
    from cemrl_jax.td3 import make_td3

    actor, critic_net = make_actor(config, 2), make_critic(config)
    td3 = make_td3(config, actor, critic_net)
    k = jax.random.split(jax.random.PRNGKey(7), 6)
    data = Transition(
        obs=jax.random.normal(k[0], (num, 2)),
        action=jax.random.uniform(k[1], (num, 2), minval=-1, maxval=1),
        reward=jax.random.normal(k[2], (num,)),
        next_obs=jax.random.normal(k[3], (num, 2)),
        done=(jax.random.uniform(k[4], (num,)) < 0.1).astype(jnp.float32),
    )
    buffer = replay.add(replay.init(config.buffer_size, 2, 2), data, jnp.ones(num, bool))
    return td3, actor, critic_net, buffer, k[5]


def test_presampled_draws_are_the_step_by_step_draws():
    """block_draws: step i's indices and noise are the same bits drawn up front or in the loop."""
    from cemrl_jax.algos.gradient_schedule import block_draws

    config = tiny_config()
    td3, _, _, buffer, key = _phase_inputs(config)
    noise_fn = lambda k: td3.target_noise(k, config.batch_size)
    max_steps = 9

    @partial(jax.jit, static_argnums=0)
    def all_draws(presample):
        draw = block_draws(
            config.replace(presample_draws=presample), key, buffer, max_steps, noise_fn
        )
        return jax.lax.map(draw, jnp.arange(max_steps))

    (batch_a, noise_a), (batch_b, noise_b) = all_draws(False), all_draws(True)
    for a, b in zip(
        jax.tree.leaves((batch_a, noise_a)), jax.tree.leaves((batch_b, noise_b)), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # And the steps draw differently from one another (a draw that ignored i would pass above).
    assert not np.array_equal(np.asarray(batch_a.obs[0]), np.asarray(batch_a.obs[1]))
    assert not np.array_equal(np.asarray(noise_a[0]), np.asarray(noise_a[1]))
    assert float(jnp.abs(noise_a).max()) <= config.noise_clip


@pytest.mark.parametrize("algo", ["cem_td3"])  # twin critic: indices and target noise
def test_presampled_training_equals_the_plain_loop(algo):
    state_1, rows_1 = _generations(algo, unroll=3)
    trainer = make_trainer(
        tiny_config(algo=algo, loop_unroll=3, start_steps=20, presample_draws=True)
    )
    state_p = trainer.init(jax.random.PRNGKey(0))
    step = jax.jit(trainer.step)
    rows_p = []
    for _ in range(3):
        state_p, metrics = step(state_p)
        rows_p.append(metrics)
    assert max(int(m["critic_steps"]) for m in rows_p) > 0
    leaves_1, leaves_p = jax.tree.leaves((state_1, rows_1)), jax.tree.leaves((state_p, rows_p))
    for a, b in zip(leaves_1, leaves_p, strict=True):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype.kind == "f":  # the same arithmetic; XLA may fuse the loop body differently
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        else:
            np.testing.assert_array_equal(a, b)


def test_actor_loss_uses_head_one_only_and_matches_both_heads():
    """The Q1-only actor loss = -mean of head 1 of the full twin critic, value and gradient."""
    config = tiny_config()
    td3, actor, critic_net, buffer, key = _phase_inputs(config)
    from cemrl_jax import replay

    batch = replay.sample(key, buffer, 32)
    obs, act = jnp.zeros((2,)), jnp.zeros((2,))
    actor_params = actor.init(jax.random.PRNGKey(1), obs)
    critic_params = critic_net.init(jax.random.PRNGKey(2), obs, act)

    def both_heads(p):
        return -critic_net.apply(critic_params, batch.obs, actor.apply(p, batch.obs))[0].mean()

    loss, grads = jax.value_and_grad(td3.actor_loss)(actor_params, critic_params, batch)
    want, want_grads = jax.value_and_grad(both_heads)(actor_params)
    np.testing.assert_allclose(loss, want, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(want_grads), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)

    # Head 2 has no part in it: scrambling it leaves the loss unchanged; scrambling head 1 not.
    def scramble(head):
        return jax.tree.map(lambda p: p.at[head].multiply(-3.0), critic_params)

    assert float(td3.actor_loss(actor_params, scramble(1), batch)) == float(loss)
    assert float(td3.actor_loss(actor_params, scramble(0), batch)) != float(loss)
