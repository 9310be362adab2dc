"""Run by tests/test_distributed.py in a subprocess started with forced CPU devices
(XLA_FLAGS=--xla_force_host_platform_device_count=N): `python distributed_script.py <check>`.
Each check prints `ok <check>` or fails with what differs."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from conftest import host_leaves, tiny_config  # noqa: E402

from cemrl_jax import distributed, make_train  # noqa: E402

SMALL = dict(total_steps=300, start_steps=60, pop_size=4, num_learners=2, num_elites=2)
POPULATION = dict(total_steps=600, start_steps=80, num_learners=4, num_elites=4)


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


def check_sharded_equals_groups(num_devices: int, num_seeds: int) -> list:
    """CEM-TD3 sharded over the mesh == one device running each device's share of the seeds;
    returns that share-by-share result's leaves."""
    config = tiny_config(**SMALL)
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
    return host_leaves(ref)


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


def check_population_over_devices(num_devices: int) -> None:
    """CEM-TD3 with each population split over `num_devices` devices: the program is partitioned
    (the play batch's physics states hold pop/devices rows a device), its counters equal the
    unsharded run's and every float leaf agrees to float32 rounding."""
    config = tiny_config(**{**POPULATION, "pop_size": 2 * num_devices})
    keys = keys_of(range(2))
    mesh = distributed.population_mesh(num_devices)
    with tempfile.TemporaryDirectory() as cache:  # the split program's text, compiled once
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        out = distributed.make_train_over_population(config, mesh)(keys)
        with jax.set_mesh(mesh):  # what each device holds in the rollout loop
            text = jax.jit(jax.vmap(make_train(config))).lower(keys).compile().as_text()
        ref = jax.jit(jax.vmap(make_train(config)))(keys)
    rows = -(-(config.pop_size + config.num_eval_episodes) // num_devices)  # padded share
    obs = f"f32[2,{rows},{trainer_obs_size(config)}]"
    assert obs in text, f"no {obs} (2 seeds x a device's share of the play batch) in the program"
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(ref)[0]]
    for path, a, b in zip(paths, host_leaves(ref), host_leaves(out), strict=True):
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5, equal_nan=True, err_msg=path)
        else:
            assert np.array_equal(a, b), path
    assert int(np.asarray(out[1]["valid"]).sum()) > 8  # several generations, learning included


def check_processes(process_id: int, num_processes: int, port: str, out: str) -> None:
    """One of `num_processes` processes (each with its forced CPU devices) of one run: CEM-TD3's
    seeds sharded over every process's devices. Process 0 writes the gathered result to `out`
    (`.npz`), which the test holds against one process."""
    distributed.initialize(f"localhost:{port}", num_processes, process_id)
    assert jax.process_count() == num_processes
    num_seeds = len(jax.devices())  # one seed a device, over both processes
    config = tiny_config(**SMALL)
    mesh = distributed.seed_mesh()
    keys = distributed.shard_seeds(keys_of(range(num_seeds)), mesh)
    assert not keys.is_fully_addressable  # the other process holds some seeds
    state, metrics = distributed.to_host(distributed.make_train_sharded(config, mesh)(keys))
    if process_id == 0:
        leaves = host_leaves((state, metrics))
        np.savez(out, *leaves)


def check_one_process_matches(out: str, num_devices: int) -> None:
    """One process: CEM-TD3's seeds (one a device) sharded over its `num_devices` devices, and
    each device's seed run on one device, bit for bit each other and `out`'s."""
    ref = check_sharded_equals_groups(num_devices, num_devices)
    saved = np.load(out)
    got = [saved[f"arr_{i}"] for i in range(len(saved.files))]
    assert len(got) == len(ref)
    pairs = enumerate(zip(ref, got, strict=True))
    bad = [i for i, (a, b) in pairs if not np.array_equal(a, b, equal_nan=True)]
    assert not bad, f"{len(bad)} of {len(ref)} leaves differ from one process"


def check_refusals(cases_json: str) -> None:
    """`python -m experiments.run <args>` in this process for every case of `cases_json` (a list
    of argument lists), one after another: prints one JSON line a case with the exit status and
    what it wrote (one process for all of them: the forced devices and the imports once)."""
    import contextlib
    import io
    import json

    from hydra.core.global_hydra import GlobalHydra

    from experiments import run

    for args in json.loads(cases_json):
        out, err, status = io.StringIO(), io.StringIO(), 0
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                run.main(args)
            except SystemExit as e:
                status = e.code
        GlobalHydra.instance().clear()
        print(json.dumps({"status": status, "stdout": out.getvalue(), "stderr": err.getvalue()}))


def trainer_obs_size(config) -> int:
    from cemrl_jax import make_trainer

    return make_trainer(config).obs_size


if __name__ == "__main__":
    check = sys.argv[1]
    if check == "process":
        check_processes(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5])
    elif check == "one_process":
        check_one_process_matches(sys.argv[2], int(sys.argv[3]))
    elif check == "population":
        check_population_over_devices(4)
    elif check == "refusals":
        check_refusals(sys.argv[2])
    elif check == "checkpoint":
        check_checkpoint_across_device_counts(sys.argv[2])
    else:
        raise SystemExit(f"unknown check {check}")
    print(f"ok {check}")
