"""A cheap non-finite detector for the jitted generation step.

`nonfinite_mask` reduces each named quantity to one bit (one `isfinite(...).all()` per leaf), so
a generation's metrics carry a single int32 that says which quantities hold a NaN or an Inf:
0 means everything is finite, bit i is set when `QUANTITIES[i]` is not. The runner stops on a
non-zero mask and names the culprits with `describe`. Bit positions are fixed by `QUANTITIES`, so a
mask means the same thing for every algorithm and every run.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

QUANTITIES = (
    "mean_params",  # the CEM mean (the actor that is evaluated)
    "variance",  # the CEM variance
    "population",  # the population's parameters after the gradient phase
    "critic_params",  # the shared critic
    "target_critic_params",  # its target
    "critic_loss",  # mean critic loss of the generation
    "actor_loss",  # mean actor loss of the generation
    "fitness",  # the population's returns
    "eval_return",  # the mean actor's evaluation returns
    "transitions",  # the valid transitions that enter the replay buffer
    "physics_overflow",  # bool flags: MuJoCo Warp ran out of contact or constraint slots
)


def _any_nonfinite(tree: Any) -> jax.Array:
    """[] bool: some inexact leaf of `tree` holds a NaN or an Inf, or some bool leaf is set.

    Integer leaves are skipped; a bool leaf is a flag that is bad when set (physics_overflow).
    """
    flags = [
        jnp.logical_not(jnp.isfinite(x).all())
        for x in jax.tree.leaves(tree)
        if jnp.issubdtype(jnp.result_type(x), jnp.inexact)
    ] + [jnp.any(x) for x in jax.tree.leaves(tree) if jnp.result_type(x) == jnp.bool_]
    if not flags:
        return jnp.bool_(False)
    return jnp.stack(flags).any()


def nonfinite_mask(named: dict[str, Any]) -> jax.Array:
    """[] int32 bitmask over `QUANTITIES`: bit i is set if `named[QUANTITIES[i]]` is not finite.

    Args:
        named: quantity name (one of `QUANTITIES`) -> pytree of arrays; `None` values and absent
            names leave their bit at 0.
    Returns:
        [] int32, 0 when every given quantity is finite.
    """
    unknown = sorted(set(named) - set(QUANTITIES))
    if unknown:
        raise ValueError(f"unknown quantities {unknown}; valid ones are {QUANTITIES}")
    mask = jnp.zeros((), jnp.int32)
    for bit, name in enumerate(QUANTITIES):
        if named.get(name) is not None:
            mask = mask | (_any_nonfinite(named[name]).astype(jnp.int32) << bit)
    return mask


def describe(mask: int) -> list[str]:
    """The names of the quantities whose bit is set in `mask` (in `QUANTITIES` order)."""
    mask = int(mask)
    if mask < 0 or mask >= 1 << len(QUANTITIES):
        raise ValueError(f"mask={mask} is not a bitmask over {len(QUANTITIES)} quantities")
    return [name for bit, name in enumerate(QUANTITIES) if mask & (1 << bit)]


def valid_only(tree: Any, mask: jax.Array) -> Any:
    """`tree` with the entries where `mask` (a prefix of every leaf's shape) is false set to 0."""

    def select(x):
        m = mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))
        return jnp.where(m, x, jnp.zeros((), x.dtype))

    return jax.tree.map(select, tree)
