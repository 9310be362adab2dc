"""TD3's delayed iterations with a target actor, shared by the td3/multi_td3 and erl baselines.

Everything acts on one seed; the baselines' `step` functions vmap over actors where the schedule
allows it, and `make_train` / the caller vmap over seeds.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from cemrl_jax import replay
from cemrl_jax.config import Config
from cemrl_jax.core import fori_loop, take
from cemrl_jax.td3 import TD3, ActorState, CriticState

Params = Any


def check_step_impls(config: Config) -> None:
    """These baselines step their learners inside TD3's iterations (a persistent actor Adam
    interleaved with critic steps), which the `pallas` steps (CEM-RL's blocks) do not cover."""
    if config.kernel_steps:
        name = config.kernel_steps[0]
        raise ValueError(
            f"{name}='pallas' covers CEM-RL's gradient blocks (cem_td3, cem_ddpg); "
            f"algo={config.algo} needs {name}=xla"
        )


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
