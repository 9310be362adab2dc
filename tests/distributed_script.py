"""Run by tests/test_distributed.py in a subprocess started with forced CPU devices
(XLA_FLAGS=--xla_force_host_platform_device_count=N): `python distributed_script.py <check>`.
Each check prints `ok <check>` or fails with what differs."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from conftest import host_leaves, tiny_config  # noqa: E402

from cemrl_jax import distributed, make_train  # noqa: E402

SMALL = dict(total_steps=300, start_steps=60, pop_size=4, num_learners=2, num_elites=2)


def keys_of(seeds):
    return jax.vmap(jax.random.key)(jnp.asarray(seeds, dtype=jnp.uint32))


def differing(a, b) -> list[str]:
    """Paths of the leaves of `a` and `b` that are not bit for bit equal."""
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(a)[0]]
    assert jax.tree.structure(a) == jax.tree.structure(b)
    return [
        p
        for p, x, y in zip(paths, host_leaves(a), host_leaves(b), strict=True)
        if not np.array_equal(x, y, equal_nan=True)
    ]


def check_sharded_equals_groups(algo: str, num_devices: int, num_seeds: int) -> None:
    """Sharded over the mesh == one device running each device's share of the seeds."""
    config = tiny_config(algo=algo, **SMALL)
    keys = keys_of(range(num_seeds))
    mesh = distributed.seed_mesh(num_devices)
    out = distributed.make_train_sharded(config, mesh)(distributed.shard_seeds(keys, mesh))
    leaf = jax.tree.leaves(out)[0]
    assert leaf.sharding.spec == distributed.seed_sharding(mesh).spec, leaf.sharding
    assert len(leaf.sharding.device_set) == num_devices
    one = jax.jit(jax.vmap(make_train(config)))
    per = num_seeds // num_devices
    groups = [one(keys[i : i + per]) for i in range(0, num_seeds, per)]
    ref = jax.tree.map(lambda *xs: jnp.concatenate(xs), *groups)
    bad = differing(ref, out)
    assert not bad, f"{len(bad)} leaves differ from one device: {bad[:5]}"


def check_checkpoint_across_device_counts(directory: str) -> None:
    """A state sharded over 4 devices, checkpointed, restores onto 2 devices and onto 1, each
    leaf placed with the sharding asked for and bit for bit the saved one."""
    from cemrl_jax import make_trainer
    from cemrl_jax.checkpoint import Checkpointer

    trainer = make_trainer(tiny_config(**SMALL))
    keys = keys_of(range(4))
    mesh4 = distributed.seed_mesh(4)
    state = jax.jit(jax.vmap(trainer.init))(keys)
    state = distributed.shard_seeds(state, mesh4)
    ck = Checkpointer(directory, async_save=False)
    ck.save(0, state)
    abstract = jax.eval_shape(jax.vmap(trainer.init), keys)
    for count in (2, 1):
        mesh = distributed.seed_mesh(count)
        restored = ck.restore(distributed.sharded_shapes(abstract, mesh)).state
        for leaf in jax.tree.leaves(restored):
            assert leaf.sharding == distributed.seed_sharding(mesh), leaf.sharding
        bad = differing(state, restored)
        assert not bad, f"{len(bad)} leaves differ after a restore onto {count} devices: {bad[:5]}"
    plain = ck.restore(abstract).state  # no sharding asked: the default device
    assert jax.tree.leaves(plain)[0].sharding.device_set == {jax.devices()[0]}
    ck.close()


if __name__ == "__main__":
    check = sys.argv[1]
    if check == "seeds":
        check_sharded_equals_groups("cem_td3", 4, 4)
    elif check == "checkpoint":
        check_checkpoint_across_device_counts(sys.argv[2])
    else:
        raise SystemExit(f"unknown check {check}")
    print(f"ok {check}")
