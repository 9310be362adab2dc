"""Environments by name: a real Brax/MJX environment through `rollout`, and the toy ones."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tiny_config

from cemrl_jax.envs import TOY_ENVS, brax_env_names, env_names, make_env, observation_size
from cemrl_jax.networks import make_actor
from cemrl_jax.rollout import rollout


def test_names():
    names = env_names()
    assert {"toy", "toy_terminating", "toy_nan"} <= set(names)
    assert {"ant", "hopper", "halfcheetah", "walker2d", "humanoid", "swimmer"} <= set(names)
    assert "fast" not in brax_env_names()  # Brax's test environment is not a task
    assert set(TOY_ENVS) <= set(names)


@pytest.mark.parametrize("name", ["toy", "toy_terminating", "toy_nan"])
def test_toy_envs_have_the_brax_interface(name):
    env = make_env(name, backend="mjx")  # a toy env ignores the backend
    state = jax.jit(env.reset)(jax.random.key(0))
    assert state.obs.shape == (env.observation_size,)
    new = jax.jit(env.step)(state, jnp.ones(env.action_size))
    assert new.reward.shape == () and new.done.shape == ()
    np.testing.assert_allclose(new.obs, np.clip(state.obs + 0.1, -2, 2), rtol=1e-6)


def test_observation_size_is_traced_not_run():
    for name in ("toy", "toy_terminating"):
        env = make_env(name)
        assert observation_size(env) == env.observation_size == 2


def test_solver_options_replace_brax_s_iteration_limits():
    """hopper loads MuJoCo's XML solver limits (4, 50); the options replace them, 0 keeps them."""
    from cemrl_jax.envs import env_from_config

    loaded = make_env("hopper", "mjx").sys.opt
    assert (int(loaded.iterations), int(loaded.ls_iterations)) == (4, 50)
    opt = env_from_config(tiny_config(env="hopper", solver_ls_iterations=10)).sys.opt
    assert (int(opt.iterations), int(opt.ls_iterations)) == (4, 10)
    opt = make_env("hopper", "mjx", solver_iterations=1, solver_ls_iterations=4).sys.opt
    assert (int(opt.iterations), int(opt.ls_iterations)) == (1, 4)


@pytest.mark.slow
def test_hopper_on_mjx_through_rollout():
    """Brax hopper on MJX, a 3-step episode of a tiny actor (compiling MJX dominates)."""
    config = tiny_config(env="hopper", backend="mjx", episode_length=3, actor_hidden=(8,))
    env = make_env(config.env, config.backend)
    obs_size, action_size = observation_size(env), env.action_size
    assert (obs_size, action_size) == (11, 3)  # Brax hopper
    actor = make_actor(config, action_size)
    params = jax.jit(actor.init)(jax.random.key(0), jnp.zeros(obs_size))
    episode = jax.jit(lambda k: rollout(k, env, actor.apply, params, config.episode_length))(
        jax.random.key(1)
    )
    t = episode.transitions
    assert t.obs.shape == t.next_obs.shape == (3, obs_size)
    assert t.action.shape == (3, action_size)
    assert t.reward.shape == t.done.shape == episode.mask.shape == (3,)
    for leaf in jax.tree.leaves(t):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.abs(np.asarray(t.action)) <= 1.0)
    np.testing.assert_array_equal(t.next_obs[:-1], t.obs[1:])  # one continuous episode
    assert int(episode.length) >= 1 and np.isfinite(float(episode.episode_return))
    assert not np.allclose(t.obs[0], t.obs[-1])  # the physics moved


def test_old_clip_keywords_mean_what_numpy_meant():
    from cemrl_jax.envs import _OldClipKeywords

    x = np.array([-2.0, 0.0, 1e-20, 3.0], np.float32)
    compat = _OldClipKeywords()
    np.testing.assert_array_equal(compat.clip(x, a_min=1e-12), np.maximum(x, 1e-12))
    np.testing.assert_array_equal(compat.clip(x, a_max=1.0), np.minimum(x, 1.0))
    np.testing.assert_array_equal(compat.clip(x, -1.0, 1.0), np.clip(x, -1.0, 1.0))
    assert compat.sum is jnp.sum  # the rest is jax.numpy itself


@pytest.mark.slow
def test_swimmer_steps_with_its_fluid_forces_on_the_generalized_backend():
    """Brax's fluid model (swimmer's drag) calls jnp.clip(a_min=..); it steps, and the drag acts:
    the same action from the same state without the fluid gives another next state."""
    env = make_env("swimmer", backend="generalized")
    assert float(env.sys.viscosity) > 0 and float(env.sys.density) > 0
    state = jax.jit(env.reset)(jax.random.key(0))
    step = jax.jit(env.step)
    action = 0.5 * jnp.ones(env.action_size)
    for _ in range(3):
        state = step(state, action)
    assert np.all(np.isfinite(np.asarray(state.obs))) and np.isfinite(float(state.reward))
    dry = make_env("swimmer", backend="generalized")
    dry.sys = dry.sys.replace(viscosity=jnp.float32(0.0), density=jnp.float32(0.0))
    wet_next, dry_next = step(state, action), jax.jit(dry.step)(state, action)
    assert not np.allclose(wet_next.pipeline_state.qd, dry_next.pipeline_state.qd, atol=1e-6)
