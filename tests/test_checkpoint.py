"""cemrl_jax.checkpoint: whole-state round trips, shape checks, crash safety; cemrl_jax.policy:
saved policies.

States are built from `jax.eval_shape(init)` and filled with random values, so nothing compiles.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cemrl_jax import Config, make_trainer
from cemrl_jax.checkpoint import Checkpointer
from cemrl_jax.policy import load_policy, save_policy

TINY = dict(
    env="toy",
    episode_length=20,
    actor_hidden=(16,),
    critic_hidden=(32, 32),
    pop_size=4,
    num_learners=2,
    num_elites=2,
    batch_size=16,
    buffer_size=64,
    start_steps=40,
    total_steps=400,
    num_eval_episodes=2,
)


def abstract_state(num_seeds=2, **changes):
    trainer = make_trainer(Config(**{**TINY, **changes}))
    keys = jax.vmap(jax.random.key)(jnp.arange(num_seeds, dtype=jnp.uint32))
    return jax.eval_shape(jax.vmap(trainer.init), keys)


def random_state(abstract, seed=0):
    """A state shaped like `abstract` with random contents (keys from real key data)."""
    rng = np.random.default_rng(seed)

    def fill(leaf):
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            data = rng.integers(0, 2**32, (*leaf.shape, 2), dtype=np.uint32)
            return jax.random.wrap_key_data(data, impl=leaf.dtype._impl)
        if jnp.issubdtype(leaf.dtype, jnp.integer):
            return jnp.asarray(rng.integers(0, 1000, leaf.shape), leaf.dtype)
        return jnp.asarray(rng.standard_normal(leaf.shape), leaf.dtype)

    return jax.tree.map(fill, abstract)


def assert_same(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("algo", ["cem_td3", "cem"])  # cem: critic and replay are None
def test_round_trip_is_exact(tmp_path, algo):
    abstract = abstract_state(algo=algo)
    state = random_state(abstract)
    if algo == "cem":
        assert state.critic is None and state.replay is None
    extra = {"eval_return": np.array([1.5, np.nan], np.float32), "seed": np.array([0, 1])}
    ck = Checkpointer(tmp_path / "ck", max_to_keep=2)
    ck.save(7, state, extra, {"note": "hi", "wall_time": 1.25})
    ck.close()
    restored = Checkpointer(tmp_path / "ck").restore(abstract)
    assert restored.generation == 7 and restored.meta == {"note": "hi", "wall_time": 1.25}
    assert_same(restored.state, state)
    np.testing.assert_array_equal(restored.arrays["eval_return"], extra["eval_return"])
    assert restored.arrays["seed"].dtype == extra["seed"].dtype


def test_keeps_the_last_k(tmp_path):
    abstract = abstract_state(num_seeds=1)
    ck = Checkpointer(tmp_path / "ck", max_to_keep=2)
    for generation in (1, 2, 3, 4):
        ck.save(generation, random_state(abstract, generation))
    ck.wait()
    assert ck.all() == [3, 4]
    assert_same(ck.restore(abstract, 3).state, random_state(abstract, 3))
    ck.close()


def test_a_config_that_changes_shapes_is_named(tmp_path):
    ck = Checkpointer(tmp_path / "ck")
    ck.save(1, random_state(abstract_state()))
    ck.wait()
    with pytest.raises(
        ValueError,
        match=r"replay\.data\.obs: checkpoint has float32\[2, 64, 2\], "
        r"this config needs float32\[2, 128, 2\]",
    ):
        ck.restore(abstract_state(buffer_size=128))
    with pytest.raises(ValueError, match=r"critic\.params.* is in the checkpoint but not in"):
        ck.restore(abstract_state(algo="cem"))
    ck.close()


def test_a_bogus_temporary_directory_is_ignored_and_removed(tmp_path):
    abstract = abstract_state(num_seeds=1)
    ck = Checkpointer(tmp_path / "ck")
    ck.save(1, random_state(abstract))
    ck.close()
    junk = tmp_path / "ck" / "2.orbax-checkpoint-tmp-1234"
    (junk / "arrays").mkdir(parents=True)
    (junk / "arrays" / "garbage").write_bytes(b"\0" * 100)
    ck = Checkpointer(tmp_path / "ck")
    assert ck.all() == [1] and not junk.exists()
    ck.close()


KILL_DURING_SAVE = textwrap.dedent(
    """
    import os, signal, sys
    import numpy as np
    from orbax.checkpoint._src.path import atomicity
    from cemrl_jax.checkpoint import Checkpointer

    state = {"w": np.arange(1000, dtype=np.float32), "n": np.int32(1)}
    ck = Checkpointer(sys.argv[1])  # asynchronous, as the runner uses it
    ck.save(1, state)
    ck.wait()

    async def die(*args, **kwargs):  # every byte of generation 2 is written; it is not renamed
        os.kill(os.getpid(), signal.SIGKILL)

    atomicity.async_path.rename = die
    ck.save(2, {"w": state["w"] * 2, "n": np.int32(2)})
    ck.wait()
    print("not killed")
    """
)


def test_sigkill_while_writing_leaves_the_previous_checkpoint(tmp_path):
    """The child dies after writing every byte of generation 2 but before orbax renames it."""
    directory = tmp_path / "ck"
    child = subprocess.run(
        [sys.executable, "-c", KILL_DURING_SAVE, str(directory)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert child.returncode == -9, child.stdout + child.stderr
    leftovers = [p.name for p in directory.iterdir() if "orbax-checkpoint-tmp" in p.name]
    assert leftovers, "the killed save should have left its temporary directory"
    ck = Checkpointer(directory)
    assert ck.all() == [1]  # the half-written generation 2 is not a checkpoint
    restored = ck.restore({"w": np.zeros(1000, np.float32), "n": np.int32(0)})
    np.testing.assert_array_equal(restored.state["w"], np.arange(1000, dtype=np.float32))
    assert int(restored.state["n"]) == 1
    ck.close()
    assert not any("orbax-checkpoint-tmp" in p.name for p in directory.iterdir())


def test_policy_round_trip_and_size_checks(tmp_path):
    from cemrl_jax.networks import Actor

    actor = Actor(action_size=2, hidden=(16,), activation="relu", max_action=2.0)
    params = {s: actor.init(jax.random.key(s), jnp.zeros(3)) for s in (4, 5)}
    save_policy(tmp_path, actor, params, obs_size=3, info={"env": "toy"})
    loaded_actor, loaded, seed, loaded_info = load_policy(
        tmp_path, seed=5, obs_size=3, action_size=2
    )
    assert loaded_info["seeds"] == [4, 5] and seed == 5
    assert_same(jax.tree.map(jnp.asarray, loaded), params[5])
    assert loaded_actor == actor  # rebuilt from policy.json
    obs = jnp.ones(3)
    np.testing.assert_array_equal(loaded_actor.apply(loaded, obs), actor.apply(params[5], obs))
    assert json.loads((tmp_path / "policy.json").read_text())["env"] == "toy"
    assert load_policy(tmp_path).seed == 4  # the first seed by default
    with pytest.raises(
        ValueError,
        match="trained on env='toy' with obs_size=3, action_size=2; "
        "this environment has obs_size=27",
    ):
        load_policy(tmp_path, obs_size=27, action_size=8)
    with pytest.raises(ValueError, match="no policy for seed=9"):
        load_policy(tmp_path, seed=9)
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]
