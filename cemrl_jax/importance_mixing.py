"""Importance mixing (Sun et al. 2009) as the CEM-RL paper's Algorithm 2 states it, on device.

The previous generation's CEM-only individuals z_i ~ p_old (with the fitness they scored) are
mixed with fresh samples z'_i ~ p_new, both diagonal Gaussians over the actor's parameters:

    for i = 1..N:                                                     (N = CEM-only slots)
        keep z_i      if min(1, p_new(z_i)  / p_old(z_i))  > rand1    (reused: not played)
        accept z'_i   if max(0, 1 - p_old(z'_i) / p_new(z'_i)) > rand2
        stop as soon as N individuals are gathered
    more than N (N + 1): drop one of them uniformly at random;  fewer: fill with fresh samples.

Everything is fixed-shape: the 2N candidates are laid out in the algorithm's order
(z_1, z'_1, z_2, z'_2, ...), acceptance is computed for all of them at once, and the
"stop at N" rule becomes a cumulative count. Densities are compared in log space, leaf by leaf,
as log p_new(z) - log p_old(z) = sum_j [log N(z_j; m1, v1) - log N(z_j; m0, v0)] (the 2*pi
terms cancel), so nothing under- or overflows on ~1e5-dimensional genomes.

The reference implementation pairs reused fitness with the wrong individuals and applies the
mechanism to the learners too; we follow the paper: only CEM-only individuals enter the archive,
and a reused individual keeps its own fitness and is not played again: it is an inactive slot
of the play batch (cemrl_jax/algos/cem_rl.py), so it is neither counted nor re-stored and never
keeps the batch running. The next generation's gradient budget (`actor_steps`) is the steps actually
played, so a generation that reuses individuals trains less; the reference's es_grad_im.py
instead trains for
`actor_steps + reused_steps` (and re-inserts the reused transitions), i.e. as if nothing had been
reused. We keep the critic trained pro rata to new experience, as in every other generation.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

Params = Any


@struct.dataclass
class MixingState:
    samples: Params  # every leaf [num_mixed, ...]: the last generation's CEM-only individuals
    fitness: jax.Array  # [num_mixed] the fitness each of them scored
    valid: jax.Array  # [num_mixed] bool: may be reused (all False before the first generation)
    mean: Params  # the distribution they were drawn from (p_old)
    var: Params


class Mixed(NamedTuple):
    samples: Params  # every leaf [num_mixed, ...]: the new CEM-only individuals
    fitness: jax.Array  # [num_mixed] the old fitness where reused (0 elsewhere)
    reused: jax.Array  # [num_mixed] bool: an old individual, not to be played again


def init(mean: Params, var: Params, num_mixed: int) -> MixingState:
    """An empty archive (nothing reusable yet) shaped like `num_mixed` individuals."""
    return MixingState(
        samples=jax.tree.map(lambda m: jnp.broadcast_to(m, (num_mixed, *m.shape)), mean),
        fitness=jnp.zeros((num_mixed,), jnp.float32),
        valid=jnp.zeros((num_mixed,), bool),
        mean=mean,
        var=var,
    )


def log_density_ratio(
    z: Params, mean_num: Params, var_num: Params, mean_den: Params, var_den: Params
) -> jax.Array:
    """log N(z; mean_num, diag var_num) - log N(z; mean_den, diag var_den), one individual."""

    def leaf(x, m1, v1, m0, v0):
        return jnp.sum(
            -0.5 * (jnp.square(x - m1) / v1 - jnp.square(x - m0) / v0) - 0.5 * jnp.log(v1 / v0)
        )

    return sum(jax.tree.leaves(jax.tree.map(leaf, z, mean_num, var_num, mean_den, var_den)))


def acceptance_probabilities(
    old_samples: Params, candidates: Params, state: MixingState, mean: Params, var: Params
) -> tuple[jax.Array, jax.Array]:
    """[N] min(1, p_new/p_old) at the old samples and [N] max(0, 1 - p_old/p_new) at the new."""
    ratio = jax.vmap(log_density_ratio, in_axes=(0, None, None, None, None))
    log_keep = ratio(old_samples, mean, var, state.mean, state.var)  # log p_new/p_old at z_i
    log_inv = ratio(candidates, state.mean, state.var, mean, var)  # log p_old/p_new at z'_i
    return jnp.minimum(1.0, jnp.exp(log_keep)), jnp.maximum(0.0, -jnp.expm1(log_inv))


def assemble(
    accept_old: jax.Array, accept_new: jax.Array, drop_uniform: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Which candidates form the new generation, following Algorithm 2's order and stop rule.

    Args:
      accept_old, accept_new: [N] bool acceptance of z_i and of z'_i.
      drop_uniform: [] uniform in [0, 1): picks the individual dropped when N + 1 are gathered.
    Returns:
      picked: [N] int32 index into the interleaved candidates (2i: z_i, 2i + 1: z'_i) for each
        of the first `count` slots (the rest: unspecified);
      count: [] int32 how many slots are filled by candidates (<= N); the rest get fresh samples.
    """
    n = accept_old.shape[0]
    accepted = jnp.stack([accept_old, accept_new], axis=1).reshape(2 * n)  # z_1, z'_1, z_2, ...
    gathered = jnp.cumsum(accepted.astype(jnp.int32))  # [2N] size of g_new after each candidate
    full = gathered[1::2] >= n  # [N] the loop stops after iteration i
    last = jnp.where(full.any(), jnp.argmax(full), n - 1)  # the last iteration that ran
    taken = accepted & (jnp.arange(2 * n) // 2 <= last)  # [2N]
    size = taken.sum()  # <= N + 1
    # "size > N: remove a randomly chosen sample": the k-th taken one, k uniform in [0, size).
    rank = jnp.cumsum(taken.astype(jnp.int32)) - 1
    k = jnp.floor(drop_uniform * size).astype(jnp.int32)
    taken = taken & ~((size > n) & (rank == k))
    count = jnp.minimum(size, n).astype(jnp.int32)
    # Taken candidates first, in order (stable sort on "not taken").
    picked = jnp.argsort(~taken, stable=True)[:n].astype(jnp.int32)
    return picked, count


def sample(key: jax.Array, mean: Params, var: Params, num: int) -> Params:
    """`num` independent samples of N(mean, diag var), every leaf [num, ...] (no mirroring)."""
    leaves, treedef = jax.tree.flatten(mean)
    keys = jax.tree.unflatten(treedef, list(jax.random.split(key, len(leaves))))
    return jax.tree.map(
        lambda k, m, v: m + jax.random.normal(k, (num, *m.shape), m.dtype) * jnp.sqrt(v),
        keys,
        mean,
        var,
    )


def mix(key: jax.Array, state: MixingState, mean: Params, var: Params) -> Mixed:
    """The new CEM-only individuals: reused old ones, accepted new ones, then fresh ones.

    Args:
      key: PRNG key.
      state: the previous generation's CEM-only individuals and their distribution (p_old).
      mean, var: the current distribution p_new.
    Returns:
      `Mixed`, every leaf [N, ...] with N = len(state.fitness).
    """
    n = state.fitness.shape[0]
    key_u1, key_u2, key_cand, key_fill, key_drop = jax.random.split(key, 5)
    candidates = sample(key_cand, mean, var, n)  # z'_i ~ p_new
    fresh = sample(key_fill, mean, var, n)  # fill-ups ~ p_new
    p_keep, p_accept = acceptance_probabilities(state.samples, candidates, state, mean, var)
    # min(1, r) > rand1 and max(0, 1 - 1/r') > rand2, rand ~ U[0, 1)
    accept_old = state.valid & (p_keep > jax.random.uniform(key_u1, (n,)))
    accept_new = p_accept > jax.random.uniform(key_u2, (n,))
    picked, count = assemble(accept_old, accept_new, jax.random.uniform(key_drop))

    filled = jnp.arange(n) < count  # [N] the slot holds a candidate (else a fresh sample)
    reused = filled & (picked % 2 == 0)

    def choose(old, cand, new):
        pool = jnp.stack([old, cand], axis=1).reshape((2 * n, *old.shape[1:]))  # z_1, z'_1, ...
        mask = filled.reshape((n,) + (1,) * (old.ndim - 1))
        return jnp.where(mask, pool[picked], new)

    samples = jax.tree.map(choose, state.samples, candidates, fresh)
    fitness = jnp.where(reused, state.fitness[picked // 2], 0.0)
    return Mixed(samples=samples, fitness=fitness, reused=reused)
