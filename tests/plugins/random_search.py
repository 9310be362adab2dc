"""A tiny algorithm registered from outside the package: random search around the best actor.

Each generation samples `pop_size` actors from N(best, sigma_init) (the parameter noise of CEM's
first generation), plays them once (core.play), and keeps the best actor seen so far. It uses
only the framework (`cemrl_jax.core`) and the registry, as a user's own algorithm would.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from cemrl_jax import core, guards
from cemrl_jax.algos import AlgoSpec, register

NAME = "random_search_test"


@struct.dataclass
class State:
    best: Any  # the best actor's parameters so far
    best_return: jax.Array  # [] its return
    key: jax.Array
    total_steps: jax.Array  # [] int32
    generation: jax.Array  # [] int32


def make_trainer(config) -> core.Trainer:
    env, obs_size, _, actor, _, _ = core.setup(config)
    std = jnp.sqrt(config.sigma_init)

    def init(key):
        key, key_actor = jax.random.split(key)
        zero = jnp.zeros((), jnp.int32)
        best = actor.init(key_actor, jnp.zeros((obs_size,)))
        return State(best, jnp.float32(-jnp.inf), key, zero, zero)

    def step(state: State):
        key, key_noise, key_play = jax.random.split(state.key, 3)
        leaves, tree = jax.tree.flatten(state.best)
        keys = jax.random.split(key_noise, len(leaves))
        pop = jax.tree.unflatten(
            tree,
            [
                x + std * jax.random.normal(k, (config.pop_size, *x.shape))
                for x, k in zip(leaves, keys, strict=True)
            ],
        )  # every leaf [pop_size, ...]
        episodes = core.play(key_play, env, actor, config.episode_length, pop)
        returns = episodes.episode_return  # [pop_size]
        winner = jnp.argmax(returns)
        better = returns[winner] > state.best_return
        best = jax.tree.map(
            lambda new, old: jnp.where(better, new, old), core.take(pop, winner), state.best
        )
        new = State(
            best=best,
            best_return=jnp.maximum(returns[winner], state.best_return),
            key=key,
            total_steps=state.total_steps + episodes.length.sum(),
            generation=state.generation + 1,
        )
        metrics = {
            **core.metrics_header(new, state.total_steps, returns),
            "best_return": new.best_return,
            "nonfinite": guards.nonfinite_mask({"fitness": returns, "population": pop}),
        }
        return new, metrics

    return core.Trainer(init=init, step=step, env=env, actor=actor, obs_size=obs_size)


SPEC = register(
    AlgoSpec(
        name=NAME,
        summary="random search around the best actor (a test plugin)",
        make_trainer=make_trainer,
        policy=lambda state: state.best,
        episodes_per_generation=lambda c: c.pop_size,
        play_rows=lambda c: c.pop_size,
        uses_critic=lambda c: False,
        defaults={"pop_size": 6, "num_learners": 0, "num_elites": 3},
    )
)
