"""One deterministic episode of one policy: a fixed-length `lax.scan` with a validity mask.

The scan always runs `episode_length` steps so that a whole population (and the mean actor's
evaluation episodes) can be vmapped together; steps after the first termination are masked out
and never count, score or enter the buffer. Only observations, actions, rewards and done flags
leave the scan: never the stacked physics states.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
from flax import struct

from cemrl_jax.distributed import constrain_population
from cemrl_jax.replay import Transition

if TYPE_CHECKING:
    from brax.envs.base import Env

Params = Any
PolicyFn = Callable[[Params, jax.Array], jax.Array]  # (params, obs [obs_size]) -> [action_size]


# MuJoCo Warp's overflow bits for "solver iteration limit reached": not a loss of contacts or
# constraints (Brax's ant runs one Newton iteration by design), so never an overflow here.
SOLVER_LIMIT_BITS = (1 << 9) | (1 << 10)


def pipeline_overflow(pipeline_state) -> jax.Array:
    """[] bool: MuJoCo Warp dropped contacts or constraints in this physics state (else False).

    Reads the Warp data's `overflow` bits (`cemrl_jax.envs.WarpPipeline`); MJX's JAX physics and
    the toy tasks have none.
    """
    impl = getattr(pipeline_state, "_impl", None)
    overflow = getattr(impl, "overflow", None)
    if overflow is None:
        return jnp.bool_(False)
    return jnp.any((overflow & ~SOLVER_LIMIT_BITS) != 0)


def physics_overflow(state) -> jax.Array:
    """`pipeline_overflow` of a Brax `State`."""
    return pipeline_overflow(state.pipeline_state)


@struct.dataclass
class Episode:
    transitions: Transition  # every leaf [episode_length, ...]
    mask: jax.Array  # [episode_length] bool: the step happened (no termination before it)
    episode_return: jax.Array  # [] undiscounted sum of the valid rewards
    length: jax.Array  # [] int32 number of valid steps (what counts toward the budget)
    # [] bool: the physics dropped contacts or constraints in a valid step (MuJoCo Warp's fixed
    # buffers; always False for MJX's JAX physics and the toy tasks)
    physics_overflow: jax.Array


def rollout(
    key: jax.Array,
    env: Env,
    policy: PolicyFn,
    params: Params,
    episode_length: int,
    step_inputs: Any = None,
) -> Episode:
    """Plays one episode of `policy(params, .)` from `env.reset(key)`, without action noise.

    `step_inputs`, when given, is a pytree whose leaves are `[episode_length, ...]` (e.g.
    pre-sampled exploration noise); the policy is then called as `policy(params, obs, inputs_t)`
    and the action it returns is what is played and stored.
    """

    def step(carry, inputs_t):
        state, alive, overflow = carry
        if step_inputs is None:
            action = policy(params, state.obs)
        else:
            action = policy(params, state.obs, inputs_t)
        next_state = env.step(state, action)
        transition = Transition(
            obs=state.obs,
            action=action,
            reward=next_state.reward,
            next_obs=next_state.obs,
            done=next_state.done,
        )
        still_alive = alive & (next_state.done == 0)
        overflow = overflow | (alive & physics_overflow(next_state))
        return (next_state, still_alive, overflow), (transition, alive)

    init = (env.reset(key), jnp.bool_(True), jnp.bool_(False))
    (_, _, overflow), (transitions, mask) = jax.lax.scan(
        step, init, xs=step_inputs, length=episode_length
    )
    # `where`, not a product: a masked step may hold NaN (e.g. physics after a fall).
    episode_return = jnp.where(mask, transitions.reward, 0.0).sum()
    return Episode(
        transitions=transitions,
        mask=mask,
        episode_return=episode_return,
        length=mask.sum().astype(jnp.int32),
        physics_overflow=overflow,
    )


def rollout_batch(
    keys: jax.Array,
    env: Env,
    policy: PolicyFn,
    batch_params: Params,
    episode_length: int,
    step_inputs: Any = None,
    active: jax.Array | None = None,
) -> Episode:
    """`jax.vmap(rollout)` over a batch of policies that stops once every episode has ended.

    One `lax.while_loop` over time steps for the whole batch (the env step vmapped inside), with
    `episode_length` as the time limit: a generation whose episodes all end after 80 steps costs
    80 physics steps, not `episode_length`. The valid part of the result equals the fixed-length
    `rollout` exactly; the slots after the loop stopped are zeros and masked out.

    Args:
      keys: [batch] reset keys. batch_params: every leaf [batch, ...].
      step_inputs: optional pytree with leaves [batch, episode_length, ...] (see `rollout`).
      active: optional [batch] bool; an inactive episode is over before it starts (length 0,
        return 0, nothing valid) and never keeps the loop running. None: all active.
    Returns:
      An `Episode` whose leaves have a leading [batch] axis.
    """
    # The batch axis over the devices of a population mesh, if traced under one (else no-op).
    batch_params, step_inputs = constrain_population((batch_params, step_inputs))
    states = constrain_population(jax.vmap(env.reset)(keys))
    batch = keys.shape[0]

    def act(params, obs, inputs_t):
        if step_inputs is None:
            return policy(params, obs)
        return policy(params, obs, inputs_t)

    def take_t(t):
        if step_inputs is None:
            return None
        return jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, t, 1, False), step_inputs)

    def transition_of(states, params, t):
        action = jax.vmap(act)(params, states.obs, take_t(t))
        next_states = jax.vmap(env.step)(states, action)
        transition = Transition(
            obs=states.obs,
            action=action,
            reward=next_states.reward,
            next_obs=next_states.obs,
            done=next_states.done,
        )
        return next_states, transition

    # Output buffers, time-major ([episode_length, batch, ...]) so each step writes one slab.
    example = jax.eval_shape(lambda s: transition_of(s, batch_params, 0)[1], states)
    outputs = jax.tree.map(lambda x: jnp.zeros((episode_length, *x.shape), x.dtype), example)
    outputs = constrain_population(outputs, axis=1)
    mask = jnp.zeros((episode_length, batch), bool)

    def running(carry):
        t, _, alive, _, _, _ = carry
        return (t < episode_length) & alive.any()

    def body(carry):
        t, states, alive, outputs, mask, overflow = carry
        next_states, transition = transition_of(states, batch_params, t)
        next_states = constrain_population(next_states)
        outputs = jax.tree.map(lambda buf, x: buf.at[t].set(x), outputs, transition)
        mask = mask.at[t].set(alive)
        overflow = overflow | (alive & jax.vmap(physics_overflow)(next_states))
        return t + 1, next_states, alive & (next_states.done == 0), outputs, mask, overflow

    alive = jnp.ones((batch,), bool) if active is None else active.astype(bool)
    init = (jnp.int32(0), states, alive, outputs, mask, jnp.zeros((batch,), bool))
    _, _, _, outputs, mask, overflow = jax.lax.while_loop(running, body, init)
    transitions = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), outputs)  # [batch, T, ...]
    mask = mask.T  # [batch, episode_length]
    episode_return = jnp.where(mask, transitions.reward, 0.0).sum(axis=1)
    return Episode(
        transitions=transitions,
        mask=mask,
        episode_return=episode_return,
        length=mask.sum(axis=1).astype(jnp.int32),
        physics_overflow=overflow,
    )
