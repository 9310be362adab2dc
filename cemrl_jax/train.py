"""The entry points: `make_trainer(config)` and `make_train(config)` for any registered algorithm.

`make_trainer(config)` returns pure `init(key) -> state` and `step(state) -> (state, metrics)`,
one generation of `config.algo` (`cemrl_jax.core.Trainer`); the algorithm's spec builds it
(`cemrl_jax.algos`). `make_train(config)` returns `train(key)`, the whole run as one
`lax.while_loop` until `total_steps` counted steps, usable as `jax.jit(jax.vmap(train))(keys)`.
Library code never calls `jax.jit`: the caller chooses the jit boundary.
"""

from __future__ import annotations

from cemrl_jax import algos, core
from cemrl_jax.config import Config
from cemrl_jax.core import Trainer


def make_trainer(config: Config) -> Trainer:
    """`config.algo`'s trainer for one seed; its environment is checked before anything compiles."""
    from cemrl_jax.envs import check_env  # Brax, where environments are made

    check_env(config.env, config.backend, config.physics)
    return algos.get(config.algo).make_trainer(config)


def make_train(config: Config):
    """`train(key) -> (final_state, metrics)`; see `cemrl_jax.core.make_train`."""
    return core.make_train(config, make_trainer(config))
