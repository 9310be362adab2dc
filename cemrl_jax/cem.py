"""Diagonal-Gaussian CEM over a parameter pytree ("sepCEM" of the reference code).

The distribution is N(mean, diag(var)) over every leaf of the actor's parameters; all arithmetic is
leaf by leaf with `jax.tree.map` (no flattening). Fitness is a *return*: higher is better.

Update (paper, Eq. 1-2; reference order and constants):
    damp  <- damp_tau * damp + (1 - damp_tau) * damp_final                (decayed before use)
    mean' =  sum_i w_i x_(i)                                               top K by fitness
    var'  =  s * sum_i w_i (x_(i) - mean)^2 + damp        (around the OLD mean; s = 1/K in the
                                                           reference, s = 1 with var_scale=paper)
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from cemrl_jax.config import Config

Params = Any  # a pytree of arrays


@struct.dataclass
class CEMState:
    mean: Params  # like the actor's parameters
    var: Params  # like the actor's parameters: per-parameter variance
    damp: jax.Array  # [] the extra variance epsilon, decayed each tell
    elite: Params  # the best individual of the last generation (used when elitism=True)


class CEM(NamedTuple):
    init: Any  # (mean_params) -> CEMState
    ask: Any  # (key, state) -> pop_params, every leaf [pop_size, ...]
    tell: Any  # (state, pop_params, fitness [pop_size]) -> CEMState


def elite_weights(num_elites: int, kind: str) -> jax.Array:
    """[num_elites] weights, best first, summing to 1."""
    if kind == "uniform":
        return jnp.full((num_elites,), 1.0 / num_elites)
    ranks = jnp.arange(1, num_elites + 1, dtype=jnp.float32)
    w = jnp.log((num_elites + 1) / ranks)
    return w / w.sum()


def make_cem(config: Config) -> CEM:
    pop_size, num_elites = config.pop_size, config.num_elites
    weights = elite_weights(num_elites, config.weights)  # [num_elites]
    var_factor = 1.0 / num_elites if config.var_scale == "reference" else 1.0

    def init(mean_params: Params) -> CEMState:
        return CEMState(
            mean=mean_params,
            var=jax.tree.map(lambda m: jnp.full_like(m, config.sigma_init), mean_params),
            damp=jnp.asarray(config.damp_init, jnp.float32),
            # The reference starts the elite at sqrt(sigma_init) * U(0, 1), an actor unrelated to
            # the mean; we start it at the mean (matters only for elitism's first generation).
            elite=mean_params,
        )

    def ask(key: jax.Array, state: CEMState) -> Params:
        leaves, treedef = jax.tree.flatten(state.mean)
        keys = jax.tree.unflatten(treedef, list(jax.random.split(key, len(leaves))))

        def sample(k, mean, var):
            if config.antithetic:
                half = jax.random.normal(k, (pop_size // 2, *mean.shape), mean.dtype)
                eps = jnp.concatenate([half, -half])  # [pop_size, ...] mirrored pairs i, i+P/2
            else:
                eps = jax.random.normal(k, (pop_size, *mean.shape), mean.dtype)
            return mean + eps * jnp.sqrt(var)

        pop = jax.tree.map(sample, keys, state.mean, state.var)
        if config.elitism:
            pop = jax.tree.map(lambda p, e: p.at[-1].set(e), pop, state.elite)
        return pop

    def tell(state: CEMState, pop_params: Params, fitness: jax.Array) -> CEMState:
        order = jnp.argsort(-fitness)  # best first
        elites = jax.tree.map(lambda p: p[order[:num_elites]], pop_params)  # [K, ...]
        damp = config.damp_tau * state.damp + (1.0 - config.damp_tau) * config.damp_final

        def weighted(x):  # sum_i w_i x_i over the leading axis
            return jnp.tensordot(weights, x, axes=1)

        mean = jax.tree.map(weighted, elites)
        var = jax.tree.map(
            lambda e, m: var_factor * weighted(jnp.square(e - m)) + damp, elites, state.mean
        )
        elite = jax.tree.map(lambda p: p[order[0]], pop_params)
        return CEMState(mean=mean, var=var, damp=damp, elite=elite)

    return CEM(init=init, ask=ask, tell=tell)


def tree_mean(tree: Params) -> jax.Array:
    """Mean over every scalar of a pytree (e.g. the mean CEM variance)."""
    leaves = jax.tree.leaves(tree)
    total = sum(jnp.sum(x) for x in leaves)
    return total / sum(x.size for x in leaves)
