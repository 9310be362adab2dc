"""Seeds over devices: a layer around `make_train` (and the runner's driver) that shards the seed
axis over a `jax.sharding.Mesh`.

Every leaf of a vmapped run has the seeds on its leading axis; here that axis is split over a
one-dimensional mesh (axis name `SEEDS`) with `NamedSharding(mesh, P("seeds"))`, and `jax.jit`
with those shardings compiles one SPMD program in which each device runs its share of the seeds
(`jax.shard_map` of the vmapped program; nothing else changes). `make_train(config)` is the
same function with or without it.

    from cemrl_jax import Config, distributed
    keys = jax.random.split(jax.random.key(0), 8)
    state, metrics = distributed.train_sharded(Config(env="hopper"), keys, devices=4)

The rule for a device count: it must be at most the number of devices JAX sees
(`jax.devices()`), and it must divide the number of seeds evenly, so that every device runs the
same number of seeds (there is no padding). A count that breaks the rule is a one-line ValueError,
raised before anything compiles. `choose_devices` is the runner's rule for `devices=auto`: every
device when the seeds divide evenly, else one.

What is equal. On CPU, each device runs exactly the program one device runs for its share of the
seeds, so a sharded run equals, bit for bit, the same seeds run on one device in groups of
`num_seeds // devices` (tests/test_distributed.py). Against all the seeds in one batch on one
device, algorithms without gradient steps (`algo=cem`) are bit for bit equal as well; in those
with a critic, XLA's CPU reductions round the gradients' sums differently for another batch shape,
so they agree to float32 rounding only (as with `retire_seeds`).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

SEEDS = "seeds"  # the mesh axis the seeds are sharded over
AUTO = "auto"


def check_devices(num_devices: int, num_seeds: int, available: int | None = None) -> None:
    """ValueError (one line) unless `num_devices` devices can run `num_seeds` seeds evenly."""
    available = len(jax.devices()) if available is None else available
    if isinstance(num_devices, bool) or not isinstance(num_devices, int) or num_devices < 1:
        raise ValueError(f"devices={num_devices!r} must be a count >= 1 (or auto)")
    if num_devices > available:
        raise ValueError(
            f"devices={num_devices} but JAX sees {available} device"
            f"{'s' if available != 1 else ''} ({jax.devices()[0].platform})"
        )
    if num_seeds % num_devices:
        raise ValueError(
            f"num_seeds={num_seeds} does not divide evenly over devices={num_devices}: "
            "every device runs the same number of seeds (choose num_seeds a multiple of devices)"
        )


def choose_devices(requested: int | str, num_seeds: int) -> tuple[int, str | None]:
    """(device count, a note or None) for `devices=requested` and `num_seeds` seeds.

    `auto` or 0: every device JAX sees when `num_seeds` divides evenly over them, else one (with
    a note saying so); a count is checked by `check_devices` (ValueError if it breaks the rule).
    """
    if requested in (AUTO, 0):
        available = len(jax.devices())
        if num_seeds % available == 0:
            return available, None
        note = (
            f"devices=auto: num_seeds={num_seeds} does not divide evenly over the {available} "
            f"devices, so one device runs them all (devices=<a divisor of {num_seeds}> shards them)"
        )
        return 1, note if available > 1 else None
    if isinstance(requested, str):
        raise ValueError(f"devices={requested!r} must be a count >= 1 or auto")
    check_devices(requested, num_seeds)
    return requested, None


def fallback_devices(num_devices: int, num_seeds: int) -> int:
    """The most devices, at most `num_devices`, over which `num_seeds` seeds divide evenly (the
    runner's count once finished seeds have left the batch)."""
    return max(d for d in range(1, num_devices + 1) if num_seeds % d == 0)


def seed_mesh(num_devices: int | None = None, devices=None) -> Mesh:
    """A one-axis mesh (`SEEDS`) of the first `num_devices` of `devices` (default: every device
    JAX sees, across processes in a multi-process run)."""
    devices = list(jax.devices() if devices is None else devices)
    num_devices = len(devices) if num_devices is None else num_devices
    if num_devices > len(devices):
        check_devices(num_devices, num_devices, len(devices))
    return Mesh(np.array(devices[:num_devices]), (SEEDS,))


def seed_sharding(mesh: Mesh) -> NamedSharding:
    """The leading (seed) axis split over the mesh, the rest of each leaf whole."""
    return NamedSharding(mesh, P(SEEDS))


def replicated(mesh: Mesh) -> NamedSharding:
    """A copy on every device of the mesh (scalars such as the budget)."""
    return NamedSharding(mesh, P())


def num_seeds_of(tree) -> int:
    """The length of the leading axis shared by every leaf."""
    sizes = {np.shape(x)[0] for x in jax.tree.leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"the leaves' leading axes differ ({sorted(sizes)}): not one seed axis")
    return sizes.pop()


def shard_seeds(tree, mesh: Mesh):
    """`tree` with every leaf's leading axis sharded over `mesh` (device_put; ValueError if the
    seeds do not divide evenly)."""
    check_devices(mesh.size, num_seeds_of(tree), len(jax.devices()))
    return jax.device_put(tree, seed_sharding(mesh))


def sharded_shapes(tree, mesh: Mesh):
    """`jax.ShapeDtypeStruct`s of `tree`'s leaves carrying the seed sharding (a restore target
    for `Checkpointer.restore`, which then places every leaf so)."""
    sharding = seed_sharding(mesh)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)


def jit_over_seeds(fn, mesh: Mesh, num_replicated: int = 0, donate_argnums=()):
    """`jax.jit(fn)` with its first argument and every output sharded over the seeds, and the
    next `num_replicated` arguments copied to every device.

    `fn` (vmapped over the seeds) runs under `jax.shard_map`: each device runs it on its own
    seeds, exactly the program one device would run for them. Left to the partitioner alone, the
    sharding of some intermediates (inside the loops) is its choice, and a choice that computes
    one over every seed rounds differently. A reduction over the seed axis inside `fn` (none of
    the training programs has one that changes a seed's result) would see the device's seeds
    only.
    """
    specs = (P(SEEDS), *([P()] * num_replicated))
    local = jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=P(SEEDS), check_vma=False)
    seeds, copies = seed_sharding(mesh), replicated(mesh)
    return jax.jit(
        local,
        in_shardings=(seeds, *([copies] * num_replicated)),
        out_shardings=seeds,
        donate_argnums=donate_argnums,
    )


def make_train_sharded(config, mesh: Mesh, trainer=None):
    """`train(keys) -> (state, metrics)`: `jax.vmap(make_train(config))` jitted over `mesh`, every
    output leaf `[num_seeds, ...]` sharded over the seeds. `keys` must be placed with
    `shard_seeds` (or be host values)."""
    from cemrl_jax import core
    from cemrl_jax.train import make_train

    train = make_train(config) if trainer is None else core.make_train(config, trainer)
    return jit_over_seeds(jax.vmap(train), mesh)


def train_sharded(config, keys: jax.Array, devices: int | str = AUTO) -> tuple[Any, Any]:
    """`jax.vmap(make_train(config))(keys)` with the seeds (`keys`' leading axis) over `devices`
    devices (`auto`: every device if they divide evenly, else one). The rule is checked before
    anything compiles."""
    num_devices, _ = choose_devices(devices, int(keys.shape[0]))
    mesh = seed_mesh(num_devices)
    return make_train_sharded(config, mesh)(shard_seeds(keys, mesh))
