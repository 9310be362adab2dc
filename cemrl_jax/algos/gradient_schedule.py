"""The reference's gradient schedule of one CEM-RL generation, for the learning half.

With actor_steps = the previous generation's counted steps: critic block i (actor_steps // L
critic steps, target actions from learner i as sampled) runs for i = 0..L-1 in turn, keeping a
critic snapshot after each; then all L actor blocks (actor_steps steps each, a fresh Adam, loss
-Q1) run at once, vmapped, learner i against snapshot i. That is exactly the reference's
sequential loop, since actor steps never touch the critic (tests/test_schedule.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cemrl_jax import replay
from cemrl_jax.config import Config
from cemrl_jax.core import Metrics, Params, fori_loop
from cemrl_jax.distributed import constrain_population
from cemrl_jax.td3 import TD3, CriticState


def block_step_bound(config: Config) -> int:
    """Most steps an actor block can run: the counted steps one generation can play."""
    return config.episodes_per_generation * config.episode_length


def block_draws(config: Config, key, buffer, max_steps: int, noise_fn=None):
    """`draw(i) -> (batch, noise)`: gradient step i's minibatch and target noise (or None).

    Step i draws from `fold_in(key, i)`, so a block's draws do not depend on how they are made:
    step by step inside the loop, or (`config.presample_draws`) all `max_steps` of them at once
    before it (indices [max_steps, batch_size], noise [max_steps, batch_size, action_size]),
    which takes the random-number kernels out of the loop body. The buffer does not change
    during a gradient phase, so only the gather stays in the loop.
    """
    key_batch, key_noise = jax.random.split(key)

    def indices_at(i):
        return replay.sample_indices(jax.random.fold_in(key_batch, i), buffer, config.batch_size)

    def noise_at(i):
        return None if noise_fn is None else noise_fn(jax.random.fold_in(key_noise, i))

    if not config.presample_draws:
        return lambda i: (replay.take(buffer, indices_at(i)), noise_at(i))
    steps = jnp.arange(max_steps)
    indices, noise = jax.vmap(indices_at)(steps), jax.vmap(noise_at)(steps)
    return lambda i: (replay.take(buffer, indices[i]), None if noise is None else noise[i])


def run_block(config: Config, draw, num_steps, init, step, finish=lambda state: state):
    """`num_steps` steps of a gradient block: state <- step(state, batch, noise) on draw(i)'s;
    (finish(state), the mean loss)."""

    def body(i, carry):
        state, loss_sum = carry
        batch, noise = draw(i)
        state, loss = step(state, batch, noise)
        return state, loss_sum + loss

    state, loss_sum = fori_loop(num_steps, body, (init, jnp.zeros(())), config.loop_unroll)
    return finish(state), loss_sum / jnp.maximum(num_steps, 1)


def critic_block(
    td3: TD3, config: Config, key, critic: CriticState, buffer, actor_params, num_steps, max_steps
) -> tuple[CriticState, jax.Array]:
    """`num_steps` (<= max_steps) critic updates, target actions from one learner; mean loss."""
    noise_fn = None
    if config.twin_critic:
        noise_fn = lambda k: td3.target_noise(k, config.batch_size)
    draw = block_draws(config, key, buffer, max_steps, noise_fn)
    if config.critic_step_impl == "pallas":
        from cemrl_jax.kernels import critic_step

        steps = critic_step.critic_block_steps(config, critic, actor_params)
    else:
        steps = (critic, lambda c, batch, noise: td3.update_critic_with_noise(
            noise, c, actor_params, batch))
    return run_block(config, draw, num_steps, *steps)


def actor_block(
    td3: TD3, config: Config, key, actor_params, critic_params, buffer, num_steps, max_steps
) -> tuple[Params, jax.Array]:
    """`num_steps` (<= max_steps) actor updates from a fresh Adam against a fixed critic."""
    draw = block_draws(config, key, buffer, max_steps)
    if config.actor_step_impl == "pallas":
        from cemrl_jax.kernels import actor_step

        steps = actor_step.actor_block_steps(config, actor_params, critic_params)
    else:
        steps = (td3.init_actor(actor_params),
                 lambda actor, batch, _: td3.update_actor(actor, critic_params, batch),
                 lambda actor: actor.params)
    return run_block(config, draw, num_steps, *steps)


def gradient_phase(
    td3: TD3, config: Config, key, learners, critic: CriticState, buffer, actor_steps
) -> tuple[Params, CriticState, Metrics]:
    """The reference schedule for `learners` (every leaf [num_learners, ...]).

    Critic blocks run one learner after another (a `lax.scan`); the actor blocks then run at the
    same time (`jax.vmap`), learner i against the critic snapshot taken after block i.
    `actor_steps` is at most `block_step_bound(config)`, what one generation can count.
    """
    num_learners = config.num_learners
    key_critic, key_actor = jax.random.split(key)
    num_critic_steps = actor_steps // num_learners
    max_actor_steps = block_step_bound(config)
    max_critic_steps = max_actor_steps // num_learners

    def one_critic_block(critic, inputs):
        key_i, actor_i = inputs
        critic, loss = critic_block(
            td3, config, key_i, critic, buffer, actor_i, num_critic_steps, max_critic_steps
        )
        return critic, (critic.params, loss)

    critic, (snapshots, critic_losses) = jax.lax.scan(
        one_critic_block, critic, (jax.random.split(key_critic, num_learners), learners)
    )  # snapshots: every leaf [num_learners, num_critics, ...]
    # The actor blocks over a population mesh's devices, if there is one (else no-op).
    learners, snapshots = constrain_population((learners, snapshots))
    trained, actor_losses = jax.vmap(
        lambda k, a, c: actor_block(td3, config, k, a, c, buffer, actor_steps, max_actor_steps)
    )(jax.random.split(key_actor, num_learners), learners, snapshots)
    metrics = {
        "critic_loss": critic_losses.mean(),
        "actor_loss": actor_losses.mean(),
        "critic_steps": num_critic_steps * num_learners,
        "actor_steps": actor_steps,
    }
    return trained, critic, metrics
