"""Baselines of the paper that are not CEM-RL variants (td3, multi_td3, erl).

Each module exposes `make_trainer(config) -> cemrl_jax.train.Trainer` whose state has
`total_steps` and `generation` fields, so `make_train` and the runner drive it like CEM-RL.
"""

from __future__ import annotations

from cemrl_jax.config import Config

_MODULES: dict[str, str] = {  # algo name -> module under cemrl_jax.algos
    "td3": "multi_td3",  # one actor
    "multi_td3": "multi_td3",
    "erl": "erl",
}


def make_algo_trainer(config: Config):
    import importlib

    if config.algo not in _MODULES:
        raise ValueError(f"algo={config.algo!r} has no trainer; available: {sorted(_MODULES)}")
    module = importlib.import_module(f"cemrl_jax.algos.{_MODULES[config.algo]}")
    return module.make_trainer(config)
