"""A trained policy on disk: the actor's architecture and its parameters, one file per seed.

A policy directory holds `seed<k>.msgpack` per trained seed (flax serialization of the actor's
parameters) and `policy.json`: the actor's architecture (`actor`: hidden sizes, activation, layer
norm, max action), `obs_size`, `action_size`, `seeds`, and whatever the caller records with it
(the runner: environment, backend, episode length, solver options, algorithm, generation, ...).
`save_policy` writes every file atomically, so a reader sees a whole old policy file or a whole new
one; `load_policy` rebuilds the `Actor` from `policy.json` and checks the sizes it will act with.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cemrl_jax.networks import Actor

POLICY_INFO = "policy.json"
PyTree = Any


class Policy(NamedTuple):
    actor: Actor  # the module, rebuilt from policy.json
    params: PyTree  # the chosen seed's parameters (device arrays): actor.apply(params, obs)
    seed: int
    info: dict[str, Any]  # policy.json


def _atomic_write(path: Path, data: bytes) -> None:
    """Writes `data` to `path` so that a reader sees the old file or the new one, never a part."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_policy(
    directory: str | os.PathLike,
    actor: Actor,
    params_by_seed: dict[int, PyTree],
    obs_size: int,
    info: dict[str, Any] | None = None,
) -> None:
    """Writes `seed<k>.msgpack` per seed and `policy.json` (`info`, plus the architecture of
    `actor`, `obs_size`, `action_size` and the seeds)."""
    from flax import serialization

    directory = Path(directory)
    for seed, params in params_by_seed.items():
        host = jax.tree.map(np.asarray, jax.device_get(params))
        _atomic_write(directory / f"seed{seed}.msgpack", serialization.msgpack_serialize(host))
    info = {
        **(info or {}),
        "obs_size": int(obs_size),
        "action_size": int(actor.action_size),
        "actor": {
            "hidden": list(actor.hidden),
            "activation": actor.activation,
            "layer_norm": bool(actor.layer_norm),
            "max_action": float(actor.max_action),
            "precision": actor.precision,
        },
        "seeds": sorted(int(s) for s in params_by_seed),
    }
    _atomic_write(directory / POLICY_INFO, (json.dumps(info, indent=2) + "\n").encode())


def read_info(directory: str | os.PathLike) -> dict[str, Any]:
    """`policy.json` of a policy directory; ValueError if there is none."""
    path = Path(directory) / POLICY_INFO
    if not path.is_file():
        raise ValueError(f"no policy in {directory} ({POLICY_INFO} is missing)")
    return json.loads(path.read_text())


def load_policy(
    directory: str | os.PathLike,
    seed: int | None = None,
    obs_size: int | None = None,
    action_size: int | None = None,
) -> Policy:
    """The policy of `seed` (the first trained seed if None) written by `save_policy`.

    With `obs_size`/`action_size` (those of the environment it will act in), raises ValueError
    if the policy was trained for other sizes.
    """
    from flax import serialization

    directory = Path(directory)
    info = read_info(directory)
    for name, size in (("obs_size", obs_size), ("action_size", action_size)):
        if size is not None and size != info[name]:
            raise ValueError(
                f"the policy in {directory} was trained on env={info['env']!r} with "
                f"obs_size={info['obs_size']}, action_size={info['action_size']}; this "
                f"environment has {name}={size}"
            )
    seeds = info["seeds"]
    seed = seeds[0] if seed is None else seed
    if seed not in seeds:
        raise ValueError(f"no policy for seed={seed} in {directory}; seeds: {seeds}")
    params = serialization.msgpack_restore((directory / f"seed{seed}.msgpack").read_bytes())
    arch = info["actor"]
    actor = Actor(
        action_size=info["action_size"],
        hidden=tuple(arch["hidden"]),
        activation=arch["activation"],
        layer_norm=arch["layer_norm"],
        max_action=arch["max_action"],
        precision=arch.get("precision"),  # absent in policies written before it was stored
    )
    return Policy(actor, jax.tree.map(jnp.asarray, params), seed, info)
