"""The registry of algorithms: one `AlgoSpec` per name, registered by the algorithm's module.

An algorithm is one module under `cemrl_jax/algos/` that calls `register(AlgoSpec(...))` at import
time, plus one preset `experiments/conf/algo/<name>.yaml` (`algo: <name>`) for the command line.
The spec owns everything about it: how to build its trainer, its defaults (applied by `Config`
from Python and the command line alike, under whatever the user sets), its own config checks,
how many episodes a generation plays, and which parameters of its state are the policy.

The built-in modules are imported on the first lookup, so that this package (and `Config`, which
looks specs up) imports no algorithm, and no Brax, until one is needed. A module registered from
outside the package (`register` from your own code) works the same way.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

BUILTIN_MODULES = ("cemrl_jax.algos.cem_rl", "cemrl_jax.algos.multi_td3", "cemrl_jax.algos.erl")


def _no_checks(config) -> None:
    return None


@dataclass(frozen=True)
class AlgoSpec:
    name: str
    summary: str  # one line, for --help and error messages
    make_trainer: Callable[[Any], Any]  # (Config) -> cemrl_jax.core.Trainer
    policy: Callable[[Any], Any]  # (state) -> the actor parameters to deploy
    episodes_per_generation: Callable[[Any], int]  # counted episodes one step plays, at least
    play_rows: Callable[[Any], int]  # episodes one step plays in its batch, counted or not
    uses_critic: Callable[[Any], bool]  # (Config) -> it keeps a critic and a replay buffer
    twin_critic: bool = True  # TD3's clipped double Q; False: DDPG's one critic
    defaults: Mapping[str, Any] = field(default_factory=dict)  # Config values unless the user's
    variants: tuple[str, ...] = ()  # the appendices' variants it implements (config.VARIANTS)
    check: Callable[[Any], None] = _no_checks  # (Config) -> raises ValueError naming the field
    pallas_steps: bool = False  # its gradient blocks can run the pallas steps (Config.*_step_impl)

    def __post_init__(self):
        object.__setattr__(self, "defaults", MappingProxyType(dict(self.defaults)))


_REGISTRY: dict[str, AlgoSpec] = {}
_loaded = False


def register(spec: AlgoSpec) -> AlgoSpec:
    """Adds `spec` under `spec.name` (a module registers its algorithms when imported)."""
    if spec.name in _REGISTRY and _REGISTRY[spec.name] is not spec:
        raise ValueError(f"algo={spec.name!r} is registered already")
    _REGISTRY[spec.name] = spec
    return spec


def _load_builtins() -> None:
    global _loaded
    if not _loaded:
        _loaded = True
        for module in BUILTIN_MODULES:
            importlib.import_module(module)


def names() -> tuple[str, ...]:
    _load_builtins()
    return tuple(_REGISTRY)


def get(name: str) -> AlgoSpec:
    """The spec of `name`; ValueError listing the registered ones if there is none."""
    _load_builtins()
    if name not in _REGISTRY:
        raise ValueError(f"algo={name!r} is unknown; choose one of {names()}")
    return _REGISTRY[name]


def defaults(name: str) -> Mapping[str, Any]:
    """The spec's defaults of `name`, or none for an unknown name (Config then refuses it)."""
    _load_builtins()
    spec = _REGISTRY.get(name)
    return spec.defaults if spec is not None else {}
