"""Seeds over devices, a population over devices, and runs over several processes (hosts): a
layer around `make_train` (and the runner's driver) built on `jax.sharding` and `jax.distributed`.

Seeds (`seed_mesh`, `make_train_sharded`, `train_sharded`) are below; a population
(`population_mesh`, `constrain_population`, `make_train_over_population`) and several processes
(`initialize`, `place`, `to_host`) follow it.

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
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

SEEDS = "seeds"  # the mesh axis the seeds are sharded over
POP = "pop"  # the mesh axis a population is sharded over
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
    """`tree` with every leaf's leading axis sharded over `mesh` (ValueError if the seeds do not
    divide evenly). In a run of several processes (`initialize`) every process passes the same
    values (host arrays, or its own device copies) and keeps the shards of its own devices."""
    check_devices(mesh.size, num_seeds_of(tree), len(jax.devices()))
    return place(tree, seed_sharding(mesh))


def place(tree, sharding: NamedSharding):
    """`jax.device_put(tree, sharding)`, also onto a mesh spanning several processes: there each
    process builds its own devices' shards from its copy of the whole value."""
    if sharding.is_fully_addressable:
        return jax.device_put(tree, sharding)

    def one(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            data = one(jax.random.key_data(x))
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
        value = np.asarray(x)
        return jax.make_array_from_callback(value.shape, sharding, lambda index: value[index])

    return jax.tree.map(one, tree)


def to_host(tree):
    """Host (NumPy) copies of every leaf, whole: `jax.device_get`, or in a run of several
    processes an all-gather of the shards (every process must call it, and gets the same)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    def one(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return jax.device_get(x)
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            data = one(jax.random.key_data(x))
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))

    return jax.tree.map(one, tree)


# --- several processes (hosts) -----------------------------------------------------------------


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> tuple[int, int]:
    """Joins this process to a run of several (`jax.distributed.initialize`); (index, count).

    With no arguments JAX detects the cluster (SLURM, Open MPI, Kubernetes and the like) from the
    environment; otherwise give all three (`coordinator` is `host:port` of process 0, which every
    process can reach). Call it first, before anything touches a device: afterwards
    `jax.devices()` lists every process's devices, `seed_mesh` spans them all, and each process
    runs the same program on its own devices' seeds. On CPUs the processes exchange data through
    Gloo.
    """
    given = [coordinator is not None, num_processes is not None, process_id is not None]
    if any(given) and not all(given):
        raise ValueError("coordinator, num_processes and process_id go together (or none of them)")
    if num_processes is not None and not 0 <= process_id < num_processes:
        raise ValueError(f"process_id={process_id} must be in [0, num_processes={num_processes})")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPUs only; GPUs use NCCL
    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
    )
    return jax.process_index(), jax.process_count()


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
    `shard_seeds` (or be host values). Without a `trainer`, `auto` learner steps are XLA's
    unless `config` was `cemrl_jax.train.resolve`d for the seeds a device holds."""
    from cemrl_jax import core
    from cemrl_jax.train import make_train

    train = make_train(config, None) if trainer is None else core.make_train(config, trainer)
    return jit_over_seeds(jax.vmap(train), mesh)


def train_sharded(config, keys: jax.Array, devices: int | str = AUTO) -> tuple[Any, Any]:
    """`jax.vmap(make_train(config))(keys)` with the seeds (`keys`' leading axis) over `devices`
    devices (`auto`: every device if they divide evenly, else one). The rule is checked before
    anything compiles."""
    from cemrl_jax.train import resolve

    num_devices, _ = choose_devices(devices, int(keys.shape[0]))
    mesh = seed_mesh(num_devices)
    config = resolve(config, int(keys.shape[0]) // num_devices)
    return make_train_sharded(config, mesh)(shard_seeds(keys, mesh))


# --- a population over devices -----------------------------------------------------------------
#
# Seeds are independent programs (`shard_map` above); a population is not: its individuals share
# one critic and one replay buffer, and the CEM update ranks all of them. So the population layer
# leaves the program as it is and lets XLA's SPMD partitioner lay it out, with one hint at each
# point where the population axis is explicit (`constrain_population`: the sampled population,
# the play batch and its physics states, the learners and their critic snapshots). Each device
# then plays and trains its share of the individuals; the critic's blocks, which run one learner
# after another, and the replay buffer are replicated (every device computes the same critic);
# the fitness and the transitions are gathered for the CEM update and the buffer.


def population_mesh(num_devices: int | None = None, devices=None) -> Mesh:
    """A one-axis mesh (`POP`) of the first `num_devices` of `devices` (default: all), laid out
    by the partitioner (`AxisType.Auto`)."""
    devices = list(jax.devices() if devices is None else devices)
    num_devices = len(devices) if num_devices is None else num_devices
    if num_devices > len(devices):
        check_devices(num_devices, num_devices, len(devices))
    return Mesh(np.array(devices[:num_devices]), (POP,), axis_types=(AxisType.Auto,))


def check_population_devices(num_devices: int, config, available: int | None = None):
    """ValueError (one line) unless `config`'s population divides evenly over `num_devices`,
    and its gradient steps can be split over them (XLA's, not the pallas kernels)."""
    try:
        check_devices(num_devices, num_devices, available)
    except ValueError as e:
        raise ValueError(f"pop_{e}") from None  # "pop_devices=8 but JAX sees 4 devices (cpu)"
    if config.pop_size % num_devices:
        raise ValueError(
            f"pop_size={config.pop_size} does not divide evenly over pop_devices={num_devices}: "
            "every device plays the same number of individuals"
        )
    if num_devices > 1 and config.kernel_steps:
        name = config.kernel_steps[0]
        raise ValueError(
            f"{name}=pallas runs on one device; a population over pop_devices={num_devices} "
            f"needs {name}=xla (seeds over devices can use it)"
        )


def _under_population_mesh() -> bool:
    """Traced under a mesh (`jax.set_mesh`) with the population's `POP` axis."""
    mesh = jax.sharding.get_abstract_mesh()
    return not mesh.empty and POP in mesh.axis_names


def constrain_population(tree, axis: int = 0):
    """`tree` with every leaf's `axis` (the population, or a batch of its episodes) split over the
    `POP` axis of the mesh being traced under (`jax.set_mesh`); unchanged without one.

    Call it where that axis is explicit, never inside a `jax.vmap` over it (there the axis is
    hidden and the hint would say "whole on every device"). A length that does not divide evenly
    (the play batch with its evaluation episodes) is padded by the partitioner.
    """
    if not _under_population_mesh():
        return tree
    spec = P(*([None] * axis), POP)
    return jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, spec), tree)


def whole_population(tree):
    """`tree` whole on every device of the population mesh being traced under (`jax.set_mesh`);
    unchanged without one. For state computed from the split play batch that must leave a
    generation as the state came in, replicated (the latest evaluation's returns)."""
    if not _under_population_mesh():
        return tree
    return jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, P()), tree)


def make_train_over_population(config, mesh: Mesh, trainer=None):
    """`train(keys) -> (state, metrics)`: `jax.vmap(make_train(config))` with every population
    split over `mesh` (`population_mesh`); the seeds (`keys`' leading axis) stay on every device.

    The result is the unsharded program's up to float32 rounding: the CEM update's sums over the
    elites and the episodes' physics run in another order once split
    (tests/test_distributed.py).
    """
    from cemrl_jax import core
    from cemrl_jax.train import make_train

    check_population_devices(mesh.size, config, len(jax.devices()))
    # `auto` learner steps: XLA's (the pallas steps run on one device)
    train = make_train(config, None) if trainer is None else core.make_train(config, trainer)
    jitted = jax.jit(jax.vmap(train))

    def run(keys):
        with jax.set_mesh(mesh):
            return jitted(keys)

    return run


def train_population_sharded(config, keys: jax.Array, pop_devices: int) -> tuple[Any, Any]:
    """`jax.vmap(make_train(config))(keys)` with each population over `pop_devices` devices."""
    check_population_devices(pop_devices, config)
    return make_train_over_population(config, population_mesh(pop_devices))(keys)
