"""Pieces the baselines share: noisy episodes in one vmapped batch, and TD3's delayed iterations.

Everything acts on one seed; the baselines' `step` functions vmap over actors where the schedule
allows it, and `make_train` / the caller vmap over seeds.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from brax.envs.base import Env
from flax import struct

from cemrl_jax import replay
from cemrl_jax.config import Config
from cemrl_jax.envs import env_from_config, observation_size
from cemrl_jax.memory import check_fits
from cemrl_jax.networks import Actor, Critic, make_actor, make_critic
from cemrl_jax.rollout import Episode, rollout_batch
from cemrl_jax.td3 import TD3, ActorState, CriticState, make_td3
from cemrl_jax.train import fori_loop

Params = Any


class Setup(NamedTuple):
    """What a baseline's trainer is built from."""

    env: Env
    obs_size: int
    action_size: int
    actor: Actor
    critic: Critic
    td3: TD3  # DDPG losses where config.twin_critic is False (erl)


def setup(config: Config) -> Setup:
    """The environment, networks and TD3 steps of a run; the memory check runs first."""
    env = env_from_config(config)
    obs_size, action_size = observation_size(env), env.action_size
    check_fits(config, obs_size, action_size)
    actor, critic = make_actor(config, action_size), make_critic(config)
    return Setup(env, obs_size, action_size, actor, critic, make_td3(config, actor, critic))


@struct.dataclass
class _Behaviour:
    actor: Params  # the actor's parameters
    random: jax.Array  # [] bool: uniformly random actions instead of the actor's


def play(
    key: jax.Array,
    env: Env,
    actor: Actor,
    episode_length: int,
    params: Params,
    noise: jax.Array,
    random: jax.Array | None = None,
    active: jax.Array | None = None,
) -> Episode:
    """B episodes in one batch (`rollout_batch`); each action is clip(pi(s) + noise_t, -max, max).

    Args:
      params: every leaf [B, ...], one actor per episode.
      noise: [B, episode_length, action_size] additive action noise (zeros: deterministic).
      random: [B] bool: play uniformly random actions in [-max, max] instead (start steps);
        None: never.
      active: [B] bool: episodes to play; the others are empty (see `rollout_batch`).
    Returns:
      `Episode`, every leaf [B, ...]; the actions stored are the ones played.
    """
    max_action = actor.max_action
    num = noise.shape[0]
    key_reset, key_uniform = jax.random.split(key)
    if random is None:
        random = jnp.zeros((num,), bool)
        uniform = jnp.zeros_like(noise)
    else:
        uniform = jax.random.uniform(
            key_uniform, noise.shape, minval=-max_action, maxval=max_action
        )  # [B, T, action_size]

    def policy(behaviour: _Behaviour, obs, inputs_t):
        noise_t, uniform_t = inputs_t
        action = jnp.clip(actor.apply(behaviour.actor, obs) + noise_t, -max_action, max_action)
        return jnp.where(behaviour.random, uniform_t, action)

    behaviour = _Behaviour(actor=params, random=random)  # every leaf [B, ...]
    keys = jax.random.split(key_reset, num)
    return rollout_batch(keys, env, policy, behaviour, episode_length, (noise, uniform), active)


def broadcast(tree: Params, num: int) -> Params:
    """`num` copies of one pytree along a new leading axis."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (num, *x.shape)), tree)


def concat(*trees: Params) -> Params:
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)


def take(tree: Params, index) -> Params:
    return jax.tree.map(lambda x: x[index], tree)


def td3_iterations(
    td3: TD3,
    config: Config,
    key: jax.Array,
    critic: CriticState,
    actor: ActorState,
    target_actor: Params,
    buffer: replay.ReplayState,
    num_steps: jax.Array,
    policy_delay: int,
) -> tuple[CriticState, ActorState, Params, dict[str, jax.Array]]:
    """`num_steps` iterations of one TD3 actor with a target actor (sfujim/TD3; CEM-RL's DTD3).

    Iteration it: a critic step on a fresh batch, target actions from the *target actor*; then,
    if it % policy_delay == 0, an actor step on the same batch (loss -Q1, persistent Adam) and
    the Polyak updates of the target critic and the target actor. policy_delay=1 is DDPG's
    schedule (ERL's learner). Iterations run in groups of `policy_delay` (no `lax.cond`): the
    critic steps of a group past `num_steps` are computed and discarded. A group draws its
    `policy_delay` batches in one `replay.sample` (independent uniform draws either way).
    """
    d = policy_delay

    def group(g, carry):
        critic, actor, target_actor, key, critic_sum, actor_sum = carry
        key, key_batch, *keys_noise = jax.random.split(key, 2 + d)
        batches = replay.sample(key_batch, buffer, d * config.batch_size)
        batches = jax.tree.map(lambda x: x.reshape(d, config.batch_size, *x.shape[1:]), batches)
        batch = take(batches, 0)
        critic, critic_loss = td3.update_critic(keys_noise[0], critic, target_actor, batch)
        actor, actor_loss = td3.update_actor(actor, critic.params, batch)
        target_actor = optax.incremental_update(actor.params, target_actor, config.tau)
        critic_sum, actor_sum = critic_sum + critic_loss, actor_sum + actor_loss
        for j in range(1, d):  # off the delay tick: critic steps only, no target update
            batch = take(batches, j)
            new, loss = td3.update_critic(keys_noise[j], critic, target_actor, batch)
            new = new.replace(target_params=critic.target_params)
            keep = g * d + j < num_steps
            critic = jax.tree.map(lambda a, b, k=keep: jnp.where(k, a, b), new, critic)
            critic_sum = critic_sum + jnp.where(keep, loss, 0.0)
        return critic, actor, target_actor, key, critic_sum, actor_sum

    num_groups = (num_steps + d - 1) // d
    zero = jnp.zeros(())
    init = (critic, actor, target_actor, key, zero, zero)
    critic, actor, target_actor, _, critic_sum, actor_sum = fori_loop(
        num_groups, group, init, config.loop_unroll
    )
    metrics = {
        "critic_loss": critic_sum / jnp.maximum(num_steps, 1),
        "actor_loss": actor_sum / jnp.maximum(num_groups, 1),
    }
    return critic, actor, target_actor, metrics
