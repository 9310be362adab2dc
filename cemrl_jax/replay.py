"""A pure-functional circular (FIFO) replay buffer of device arrays.

`add` takes a batch of transitions with any leading shape (e.g. `[pop_size, episode_length]`)
and a validity mask of that shape; only valid transitions are written, in row-major order, which
is the order the reference inserts them (individual by individual, step by step). `sample` draws
uniformly, with replacement, from the filled part only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    obs: jax.Array  # [..., obs_size]
    action: jax.Array  # [..., action_size]
    reward: jax.Array  # [...]
    next_obs: jax.Array  # [..., obs_size]
    done: jax.Array  # [...] 1.0 for a true termination; time-limit truncation stays 0.0


@struct.dataclass
class ReplayState:
    data: Transition  # every leaf [buffer_size, ...]
    insert_pos: jax.Array  # [] int32, the next slot to write (the oldest slot once full)
    size: jax.Array  # [] int32, number of filled slots

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]


def init(buffer_size: int, obs_size: int, action_size: int) -> ReplayState:
    f32 = jnp.float32
    data = Transition(
        obs=jnp.zeros((buffer_size, obs_size), f32),
        action=jnp.zeros((buffer_size, action_size), f32),
        reward=jnp.zeros((buffer_size,), f32),
        next_obs=jnp.zeros((buffer_size, obs_size), f32),
        done=jnp.zeros((buffer_size,), f32),
    )
    zero = jnp.zeros((), jnp.int32)
    return ReplayState(data=data, insert_pos=zero, size=zero)


def nbytes(buffer_size: int, obs_size: int, action_size: int) -> int:
    """Device bytes of one buffer (float32), without allocating it."""
    return 4 * buffer_size * (2 * obs_size + action_size + 2)


def add(state: ReplayState, batch: Transition, mask: jax.Array) -> ReplayState:
    """Writes the transitions where `mask` is true; if more than capacity, the last ones win."""
    capacity = state.capacity
    flat_mask = mask.reshape(-1).astype(jnp.int32)  # [n]
    lead = mask.ndim
    flat = jax.tree.map(lambda x: x.reshape((-1, *x.shape[lead:])), batch)
    num_valid = flat_mask.sum()
    rank = jnp.cumsum(flat_mask) - 1  # [n] position among valid transitions
    keep = (flat_mask == 1) & (rank >= num_valid - capacity)
    # Dropped rows get distinct out-of-range slots, so every index is unique (no write conflicts).
    dropped = capacity + jnp.arange(flat_mask.shape[0], dtype=jnp.int32)
    slots = jnp.where(keep, (state.insert_pos + rank) % capacity, dropped)
    data = jax.tree.map(
        lambda buf, x: buf.at[slots].set(x.astype(buf.dtype), mode="drop", unique_indices=True),
        state.data,
        flat,
    )
    return ReplayState(
        data=data,
        insert_pos=((state.insert_pos + num_valid) % capacity).astype(jnp.int32),
        size=jnp.minimum(state.size + num_valid, capacity).astype(jnp.int32),
    )


def sample_indices(key: jax.Array, state: ReplayState, batch_size: int) -> jax.Array:
    """`batch_size` slots drawn uniformly with replacement from the filled ones, [batch_size]."""
    return jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))


def take(state: ReplayState, idx: jax.Array) -> Transition:
    """The transitions at slots `idx` (any shape), every leaf [*idx.shape, ...]."""
    return jax.tree.map(lambda x: x[idx], state.data)


def sample(key: jax.Array, state: ReplayState, batch_size: int) -> Transition:
    """`batch_size` transitions drawn uniformly with replacement from the filled slots."""
    return take(state, sample_indices(key, state, batch_size))
