"""TD3 losses and update steps for ONE learner, as CEM-RL's reference code runs them.

Critic step (shared critic, learner i's actor as sampled, *not* a target actor):
    a'  = clip(pi_i(s') + clip(N(0, policy_noise), -noise_clip, noise_clip), -1, 1)
    y   = r + discount * (1 - done) * min_j Q'_j(s', a')
    L_Q = sum_j mean((Q_j(s, a) - y)^2)                then Polyak: Q' <- tau Q + (1 - tau) Q'
Actor step (against a fixed critic, no policy delay):
    L_pi = -mean Q_1(s, pi(s))       (only head 1 is evaluated: Q_2 has no part in this loss)
DDPG variant (`twin_critic=False`): one critic, no target noise,
    y = r + discount (1-d) Q'(s', pi_i(s')).

Everything here acts on one learner; `algos/cem_rl.py` owns the vmap over learners.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from cemrl_jax.config import Config
from cemrl_jax.networks import Actor, Critic
from cemrl_jax.replay import Transition

Params = Any


@struct.dataclass
class CriticState:
    params: Params  # every leaf has a leading [num_critics] axis
    target_params: Params
    opt_state: Any  # the critic's Adam; persists for the whole run


@struct.dataclass
class ActorState:
    params: Params
    opt_state: Any  # a fresh Adam every generation, as in the reference


class TD3(NamedTuple):
    critic_loss: Any  # (critic_params, target_params, actor_params, batch, key) -> loss
    actor_loss: Any  # (actor_params, critic_params, batch) -> loss
    init_critic: Any  # (critic_params) -> CriticState
    init_actor: Any  # (actor_params) -> ActorState
    update_critic: Any  # (key, CriticState, actor_params, batch) -> (CriticState, loss)
    update_actor: Any  # (ActorState, critic_params, batch) -> (ActorState, loss)
    target_noise: Any  # (key, batch_size) -> the smoothing noise a critic step adds, [B, action]
    update_critic_with_noise: Any  # (noise, CriticState, actor_params, batch) -> as update_critic


def make_td3(config: Config, actor: Actor, critic: Critic) -> TD3:
    critic_opt = optax.adam(config.critic_lr)
    actor_opt = optax.adam(config.actor_lr)
    if config.flat_optimizer:  # the same elementwise Adam over one concatenated vector
        critic_opt, actor_opt = optax.flatten(critic_opt), optax.flatten(actor_opt)
    max_action = actor.max_action
    q1_net = critic.clone(num_critics=1)  # head 1 alone: its parameters are critic_params[:1]
    action_size = actor.action_size

    def target_noise(key, batch_size: int):
        """clip(N(0, policy_noise^2), -noise_clip, noise_clip), [batch_size, action_size]."""
        noise = config.policy_noise * jax.random.normal(key, (batch_size, action_size))
        return jnp.clip(noise, -config.noise_clip, config.noise_clip)

    def critic_loss_with_noise(critic_params, target_params, actor_params, batch, noise):
        next_action = actor.apply(actor_params, batch.next_obs)  # [B, action_size]
        if config.twin_critic:
            next_action = jnp.clip(next_action + noise, -max_action, max_action)
        next_q = critic.apply(target_params, batch.next_obs, next_action).min(axis=0)  # [B]
        target = batch.reward + config.discount * (1.0 - batch.done) * next_q
        target = jax.lax.stop_gradient(target)
        q = critic.apply(critic_params, batch.obs, batch.action)  # [num_critics, B]
        return jnp.mean(jnp.square(q - target), axis=-1).sum()

    def critic_loss(critic_params, target_params, actor_params, batch: Transition, key):
        noise = target_noise(key, batch.reward.shape[0]) if config.twin_critic else None
        return critic_loss_with_noise(critic_params, target_params, actor_params, batch, noise)

    def actor_loss(actor_params, critic_params, batch: Transition):
        q1_params = jax.tree.map(lambda p: p[:1], critic_params)
        q1 = q1_net.apply(q1_params, batch.obs, actor.apply(actor_params, batch.obs))  # [1, B]
        return -jnp.mean(q1[0])

    def init_critic(critic_params) -> CriticState:
        return CriticState(
            params=critic_params,
            target_params=critic_params,
            opt_state=critic_opt.init(critic_params),
        )

    def init_actor(actor_params) -> ActorState:
        return ActorState(params=actor_params, opt_state=actor_opt.init(actor_params))

    def update_critic_with_noise(noise, state: CriticState, actor_params, batch: Transition):
        loss, grads = jax.value_and_grad(critic_loss_with_noise)(
            state.params, state.target_params, actor_params, batch, noise
        )
        updates, opt_state = critic_opt.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        target = optax.incremental_update(params, state.target_params, config.tau)
        return CriticState(params=params, target_params=target, opt_state=opt_state), loss

    def update_critic(key, state: CriticState, actor_params, batch: Transition):
        noise = target_noise(key, batch.reward.shape[0]) if config.twin_critic else None
        return update_critic_with_noise(noise, state, actor_params, batch)

    def update_actor(state: ActorState, critic_params, batch: Transition):
        loss, grads = jax.value_and_grad(actor_loss)(state.params, critic_params, batch)
        updates, opt_state = actor_opt.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        return ActorState(params=params, opt_state=opt_state), loss

    return TD3(
        critic_loss,
        actor_loss,
        init_critic,
        init_actor,
        update_critic,
        update_actor,
        target_noise,
        update_critic_with_noise,
    )
