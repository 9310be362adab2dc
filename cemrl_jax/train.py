"""The entry points: `make_trainer(config)` and `make_train(config)` for any registered algorithm.

`make_trainer(config)` returns pure `init(key) -> state` and `step(state) -> (state, metrics)`,
one generation of `config.algo` (`cemrl_jax.core.Trainer`); the algorithm's spec builds it
(`cemrl_jax.algos`). `make_train(config)` returns `train(key)`, the whole run as one
`lax.while_loop` until `total_steps` counted steps, usable as `jax.jit(jax.vmap(train))(keys)`.
Library code never calls `jax.jit`: the caller chooses the jit boundary.

`num_seeds` is how many seeds the caller vmaps on one device: it decides the `auto` learner steps
(`Config.actor_step_impl`; `cemrl_jax.config.choose_step_impls`). Pass the count you vmap, or
None when it is not known.
"""

from __future__ import annotations

import jax

from cemrl_jax import algos, core
from cemrl_jax.config import Config, choose_step_impls
from cemrl_jax.core import Trainer


def on_hopper_gpu() -> bool:
    """JAX's first device is an NVIDIA card of compute capability 9.0 (Hopper) or newer."""
    device = jax.devices()[0]
    try:
        return device.platform == "gpu" and float(device.compute_capability) >= 9.0
    except (AttributeError, TypeError, ValueError):  # no CUDA capability (CPU, ROCm's gfx names)
        return False


def resolve(config: Config, num_seeds: int | None = 1) -> Config:
    """`config` with its `auto` learner steps decided for `num_seeds` seeds on this device."""
    return choose_step_impls(config, num_seeds, on_hopper_gpu())


def make_trainer(config: Config, num_seeds: int | None = 1) -> Trainer:
    """`config.algo`'s trainer for one seed (`resolve`d for `num_seeds` vmapped on one device);
    its environment is checked before anything compiles."""
    from cemrl_jax.envs import check_env  # Brax, where environments are made

    check_env(config.env, config.backend, config.physics)
    return algos.get(config.algo).make_trainer(resolve(config, num_seeds))


def make_train(config: Config, num_seeds: int | None = 1):
    """`train(key) -> (final_state, metrics)`; see `cemrl_jax.core.make_train`."""
    return core.make_train(config, make_trainer(config, num_seeds))
