"""The `lax.scan` rollout against a plain Python loop over `env.step`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tiny_config
from hypothesis import given
from hypothesis import strategies as st

from cemrl_jax.envs import TOY_RADIUS, PointEnv, make_env
from cemrl_jax.networks import make_actor
from cemrl_jax.rollout import rollout, rollout_batch

LENGTH = 20


def linear_policy(params, obs):
    """a = gain * x + bias (clipped by the env): gain > 0 runs away from the origin."""
    return params["gain"] * obs + params["bias"]


def python_rollout(key, reset, step, policy, params, episode_length):
    """The reference loop: step until the first termination or the time limit; NumPy results."""
    state = reset(key)
    rows, returns, alive = [], 0.0, True
    mask = []
    for _ in range(episode_length):
        action = policy(params, state.obs)
        next_state = step(state, action)
        rows.append(
            dict(
                obs=np.asarray(state.obs),
                action=np.asarray(action),
                reward=np.asarray(next_state.reward),
                next_obs=np.asarray(next_state.obs),
                done=np.asarray(next_state.done),
            )
        )
        mask.append(alive)
        if alive:
            returns += float(next_state.reward)
            alive = float(next_state.done) == 0.0
        state = next_state
    stacked = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    return stacked, np.asarray(mask), returns, int(np.sum(mask))


def assert_same_episode(episode, reference, exact=True):
    transitions, mask, episode_return, length = reference
    for name, expected in transitions.items():
        actual = np.asarray(getattr(episode.transitions, name))
        if exact:
            np.testing.assert_array_equal(actual, expected, err_msg=name)
        else:
            np.testing.assert_allclose(actual, expected, rtol=1e-6, atol=1e-6, err_msg=name)
    np.testing.assert_array_equal(np.asarray(episode.mask), mask)
    assert int(episode.length) == length
    np.testing.assert_allclose(float(episode.episode_return), episode_return, rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def actor_setup():
    config = tiny_config()
    env = make_env("toy_terminating")
    actor = make_actor(config, env.action_size)
    params = jax.jit(actor.init)(jax.random.key(0), jnp.zeros(env.observation_size))
    jit_rollout = jax.jit(rollout, static_argnums=(1, 2, 4))
    return env, actor, params, jit_rollout


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scan_matches_python_loop_with_an_actor(actor_setup, seed):
    env, actor, params, jit_rollout = actor_setup
    key = jax.random.key(seed)
    episode = jit_rollout(key, env, actor.apply, params, LENGTH)
    reference = python_rollout(
        key, jax.jit(env.reset), jax.jit(env.step), jax.jit(actor.apply), params, LENGTH
    )
    assert_same_episode(episode, reference)


RUNAWAY = {"gain": jnp.float32(10.0), "bias": jnp.zeros(2)}
HOMING = {"gain": jnp.float32(-10.0), "bias": jnp.zeros(2)}


@pytest.fixture(scope="module")
def runaway_episodes():
    """Episodes of `toy_terminating` (radius 1.2) under a policy that runs to the border."""
    env = make_env("toy_terminating")
    keys = jax.random.split(jax.random.key(4), 16)
    play = jax.jit(jax.vmap(lambda k: rollout(k, env, linear_policy, RUNAWAY, LENGTH)))
    return env, keys, play(keys)


def test_runaway_terminates_and_mask_stops_right_after(runaway_episodes):
    env, keys, episodes = runaway_episodes
    lengths = np.asarray(episodes.length)
    assert np.all(lengths < LENGTH) and np.all(lengths >= 1)  # every episode terminates early
    assert len(set(lengths.tolist())) > 1  # ... at different steps
    done, mask = np.asarray(episodes.transitions.done), np.asarray(episodes.mask)
    reward = np.asarray(episodes.transitions.reward)
    for i, length in enumerate(lengths):
        np.testing.assert_array_equal(mask[i], np.arange(LENGTH) < length)
        assert done[i, length - 1] == 1.0  # the terminating transition is stored, done=1
        assert np.all(done[i, : length - 1] == 0.0)  # nothing terminated before it
        next_obs = np.asarray(episodes.transitions.next_obs[i, length - 1])
        assert np.linalg.norm(next_obs) > TOY_RADIUS  # it really left the radius at that step
        np.testing.assert_allclose(episodes.episode_return[i], reward[i, :length].sum(), rtol=1e-6)


def test_runaway_matches_python_loop(runaway_episodes):
    env, keys, episodes = runaway_episodes
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    policy = jax.jit(linear_policy)
    for i in range(4):
        reference = python_rollout(keys[i], reset, step, policy, RUNAWAY, LENGTH)
        assert_same_episode(jax.tree.map(lambda x, i=i: x[i], episodes), reference)


def test_truncation_at_the_time_limit_is_not_done():
    """A policy that stays inside the radius runs to the time limit: done stays 0."""
    env = make_env("toy_terminating")
    keys = jax.random.split(jax.random.key(5), 32)
    starts = jax.jit(jax.vmap(env.reset))(keys).obs
    keys = keys[np.linalg.norm(np.asarray(starts), axis=-1) < 1.0]  # start well inside
    play = jax.jit(jax.vmap(lambda k: rollout(k, env, linear_policy, HOMING, 5)))
    episodes = play(keys)
    np.testing.assert_array_equal(episodes.length, 5)
    assert np.all(np.asarray(episodes.mask))
    np.testing.assert_array_equal(episodes.transitions.done, 0.0)
    # The next observation of a step is the observation of the next step.
    np.testing.assert_array_equal(
        episodes.transitions.next_obs[:, :-1], episodes.transitions.obs[:, 1:]
    )


def test_first_step_termination():
    env = PointEnv(terminate_radius=0.0)  # any point off the origin terminates
    episode = jax.jit(lambda k: rollout(k, env, linear_policy, RUNAWAY, 6))(jax.random.key(0))
    assert int(episode.length) == 1
    np.testing.assert_array_equal(episode.mask, [True] + [False] * 5)
    assert float(episode.transitions.done[0]) == 1.0
    np.testing.assert_allclose(episode.episode_return, episode.transitions.reward[0])


def test_nan_after_termination_does_not_leak_into_the_return():
    """A masked step may hold NaN (physics after a fall); the return must ignore it."""

    class NanAfterDone(PointEnv):
        def step(self, state, action):
            new = super().step(state, action)
            return new.replace(reward=jnp.where(state.done > 0, jnp.nan, new.reward))

    env = NanAfterDone(terminate_radius=0.0)
    episode = jax.jit(lambda k: rollout(k, env, linear_policy, RUNAWAY, 4))(jax.random.key(1))
    assert np.isnan(np.asarray(episode.transitions.reward[1:])).all()
    assert np.isfinite(float(episode.episode_return)) and int(episode.length) == 1


# --- rollout_batch: one while_loop for a batch, stopping once every episode has ended -------------


def assert_batch_equals_rollouts(batch, singles):
    """Valid steps equal `rollout`'s exactly; slots after the batch stopped are zero."""
    np.testing.assert_array_equal(batch.mask, singles.mask)
    np.testing.assert_array_equal(batch.length, singles.length)
    np.testing.assert_array_equal(batch.episode_return, singles.episode_return)
    mask = np.asarray(batch.mask)
    stop = int(np.asarray(batch.length).max())  # the loop ran this many steps
    for name in ("obs", "action", "reward", "next_obs", "done"):
        b, s = (
            np.asarray(getattr(batch.transitions, name)),
            np.asarray(getattr(singles.transitions, name)),
        )
        np.testing.assert_array_equal(b[mask], s[mask], err_msg=name)
        assert not np.any(b[:, stop:]), name


def test_rollout_batch_equals_vmapped_rollouts_and_stops_early(runaway_episodes):
    env, keys, singles = runaway_episodes
    params = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(keys), *jnp.shape(x))), RUNAWAY)
    batch = jax.jit(lambda k, p: rollout_batch(k, env, linear_policy, p, LENGTH))(keys, params)
    assert int(np.asarray(batch.length).max()) < LENGTH  # every episode ended early
    assert_batch_equals_rollouts(batch, singles)


def test_inactive_episodes_are_empty_and_do_not_keep_the_loop_running(runaway_episodes):
    env, keys, singles = runaway_episodes
    params = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(keys), *jnp.shape(x))), RUNAWAY)
    lengths = np.asarray(singles.length)
    active = jnp.asarray(lengths < lengths.max())  # the longest episodes sit out
    batch = jax.jit(lambda k, p, a: rollout_batch(k, env, linear_policy, p, LENGTH, active=a))(
        keys, params, active
    )
    on = np.asarray(active)
    assert on.any() and not on.all()
    np.testing.assert_array_equal(np.asarray(batch.length), np.where(on, lengths, 0))
    assert not np.asarray(batch.mask)[~on].any()
    np.testing.assert_array_equal(np.asarray(batch.episode_return)[~on], 0.0)
    # The loop ran only as long as the longest active episode: later slots were never written.
    last = int(lengths[on].max())
    np.testing.assert_array_equal(np.asarray(batch.transitions.obs)[:, last:], 0.0)
    for i in np.flatnonzero(on):  # the active ones are exactly their own episodes
        n = lengths[i]
        np.testing.assert_array_equal(
            np.asarray(batch.transitions.obs)[i, :n], np.asarray(singles.transitions.obs)[i, :n]
        )


def test_rollout_batch_with_an_actor_and_step_inputs(actor_setup):
    env, actor, params, _ = actor_setup
    keys = jax.random.split(jax.random.key(8), 6)
    batch_params = jax.tree.map(lambda x: jnp.stack([x * (1 + i) for i in range(6)]), params)
    noise = jax.random.normal(jax.random.key(9), (6, LENGTH, env.action_size))

    def policy(p, obs, noise_t):
        return jnp.clip(actor.apply(p, obs) + noise_t, -1.0, 1.0)

    @jax.jit
    def both(keys, batch_params, noise):
        singles = jax.vmap(lambda k, p, n: rollout(k, env, policy, p, LENGTH, n))(
            keys, batch_params, noise
        )
        return rollout_batch(keys, env, policy, batch_params, LENGTH, noise), singles

    assert_batch_equals_rollouts(*both(keys, batch_params, noise))


# --- property: masked rollouts count exactly the real steps ---------------------------------------

_PROPERTY_LENGTH = 12


@jax.jit
def _property_rollout(key, radius, params):
    return rollout(key, PointEnv(terminate_radius=radius), linear_policy, params, _PROPERTY_LENGTH)


_reset = jax.jit(PointEnv().reset)
_policy = jax.jit(linear_policy)
_step = jax.jit(lambda state, action, radius: PointEnv(terminate_radius=radius).step(state, action))


@given(
    seed=st.integers(0, 2**31 - 1),
    radius=st.floats(0.0, 1.5, width=32),
    gain=st.floats(-3.0, 3.0, width=32),
    bias=st.tuples(st.floats(-1, 1, width=32), st.floats(-1, 1, width=32)),
)
def test_property_masked_rollout_counts_exactly_the_real_steps(seed, radius, gain, bias):
    key = jax.random.key(seed)
    params = {"gain": jnp.float32(gain), "bias": jnp.asarray(bias, jnp.float32)}
    radius = jnp.float32(radius)
    episode = _property_rollout(key, radius, params)
    reference = python_rollout(
        key, _reset, lambda s, a: _step(s, a, radius), _policy, params, _PROPERTY_LENGTH
    )
    assert_same_episode(episode, reference)
    # The counted steps are the steps before (and including) the first termination.
    done = np.asarray(episode.transitions.done)
    first = np.flatnonzero(done)
    expected_length = first[0] + 1 if first.size else _PROPERTY_LENGTH
    assert int(episode.length) == expected_length
