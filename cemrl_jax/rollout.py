"""One deterministic episode of one policy: a fixed-length `lax.scan` with a validity mask.

The scan always runs `episode_length` steps so that a whole population (and the mean actor's
evaluation episodes) can be vmapped together; steps after the first termination are masked out
and never count, score or enter the buffer. Only observations, actions, rewards and done flags
leave the scan: never the stacked physics states.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import Env
from flax import struct

from cemrl_jax.replay import Transition

Params = Any
PolicyFn = Callable[[Params, jax.Array], jax.Array]  # (params, obs [obs_size]) -> [action_size]


@struct.dataclass
class Episode:
    transitions: Transition  # every leaf [episode_length, ...]
    mask: jax.Array  # [episode_length] bool: the step happened (no termination before it)
    episode_return: jax.Array  # [] undiscounted sum of the valid rewards
    length: jax.Array  # [] int32 number of valid steps (what counts toward the budget)


def rollout(
    key: jax.Array, env: Env, policy: PolicyFn, params: Params, episode_length: int
) -> Episode:
    """Plays one episode of `policy(params, .)` from `env.reset(key)`, without action noise."""

    def step(carry, _):
        state, alive = carry
        action = policy(params, state.obs)
        next_state = env.step(state, action)
        transition = Transition(
            obs=state.obs,
            action=action,
            reward=next_state.reward,
            next_obs=next_state.obs,
            done=next_state.done,
        )
        still_alive = alive & (next_state.done == 0)
        return (next_state, still_alive), (transition, alive)

    init = (env.reset(key), jnp.bool_(True))
    _, (transitions, mask) = jax.lax.scan(step, init, length=episode_length)
    # `where`, not a product: a masked step may hold NaN (e.g. physics after a fall).
    episode_return = jnp.where(mask, transitions.reward, 0.0).sum()
    return Episode(
        transitions=transitions,
        mask=mask,
        episode_return=episode_return,
        length=mask.sum().astype(jnp.int32),
    )
