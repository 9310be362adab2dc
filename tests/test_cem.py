"""sepCEM against an independent NumPy re-implementation of the reference update."""

from __future__ import annotations

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tiny_config
from hypothesis import given
from hypothesis import strategies as st

from cemrl_jax import cem as cem_lib

# Several leaves of different ranks, nested, like an actor's parameters.
SHAPES = {"a": (3, 4), "b": (5,), "c": {"d": (2, 2, 2), "e": ()}}


def random_tree(rng: np.random.Generator, lead: tuple[int, ...] = (), scale: float = 1.0):
    return jax.tree.map(
        lambda shape: (scale * rng.standard_normal(lead + shape)).astype(np.float32),
        SHAPES,
        is_leaf=lambda x: isinstance(x, tuple),
    )


def reference_tell(mean, var, damp, pop, fitness, config):
    """The reference's sepCEM.tell, in float64 NumPy (docs/faithfulness.md, 'variance update')."""
    num_elites = config.num_elites
    order = np.argsort(-np.asarray(fitness, np.float64))  # 1. rank, best first
    damp = config.damp_tau * damp + (1 - config.damp_tau) * config.damp_final  # 2. decay first
    if config.weights == "log":  # 3. w_i = log((K+1)/i), normalised
        w = np.log((num_elites + 1) / np.arange(1, num_elites + 1))
        w = w / w.sum()
    else:
        w = np.full(num_elites, 1.0 / num_elites)
    factor = 1.0 / num_elites if config.var_scale == "reference" else 1.0

    def leaf_mean(p):
        elites = np.asarray(p, np.float64)[order[:num_elites]]
        return np.einsum("k,k...->...", w, elites)

    def leaf_var(p, old_mean):  # 4. around the OLD mean, times 1/K in the reference
        z = np.asarray(p, np.float64)[order[:num_elites]] - np.asarray(old_mean, np.float64)
        return factor * np.einsum("k,k...->...", w, z * z) + damp

    new_mean = jax.tree.map(leaf_mean, pop)
    new_var = jax.tree.map(leaf_var, pop, mean)
    best = jax.tree.map(lambda p: np.asarray(p)[order[0]], pop)
    return new_mean, new_var, damp, best


def assert_trees_close(actual, expected, rtol=1e-5, atol=1e-7):
    assert jax.tree.structure(actual) == jax.tree.structure(expected)
    for a, e in zip(jax.tree.leaves(actual), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float64), e, rtol=rtol, atol=atol)


def test_log_weights_of_the_reference():
    np.testing.assert_allclose(
        cem_lib.elite_weights(5, "log"), [0.4295, 0.2634, 0.1662, 0.0972, 0.0437], atol=1e-4
    )
    np.testing.assert_allclose(cem_lib.elite_weights(4, "uniform"), [0.25] * 4)


@pytest.mark.parametrize(
    "overrides",
    [
        {},  # the reference: log weights, 1/K factor
        {"var_scale": "paper"},
        {"weights": "uniform"},
        {"num_elites": 3, "damp_tau": 0.5, "damp_final": 1e-2},
        {"pop_size": 8, "num_learners": 2, "num_elites": 8, "var_scale": "paper"},
    ],
)
def test_tell_matches_numpy_reference(overrides):
    config = tiny_config(**overrides)
    cem = cem_lib.make_cem(config)
    tell = jax.jit(cem.tell)
    rng = np.random.default_rng(0)
    state = cem.init(random_tree(rng))
    np.testing.assert_allclose(state.damp, config.damp_init)
    for leaf in jax.tree.leaves(state.var):
        np.testing.assert_array_equal(leaf, np.float32(config.sigma_init))
    mean = jax.tree.map(np.asarray, state.mean)
    var = jax.tree.map(np.asarray, state.var)
    damp = float(config.damp_init)
    for _ in range(3):  # a few generations: damp decays from one to the next
        pop = random_tree(rng, (config.pop_size,), scale=2.0)
        fitness = rng.permutation(config.pop_size).astype(np.float32) * 1.5 - 3.0  # no ties
        state = tell(state, pop, jnp.asarray(fitness))
        mean, var, damp, best = reference_tell(mean, var, damp, pop, fitness, config)
        assert_trees_close(state.mean, mean)
        assert_trees_close(state.var, var)
        np.testing.assert_allclose(state.damp, damp, rtol=1e-6)
        assert_trees_close(state.elite, best, rtol=0, atol=0)


def test_variance_is_around_the_old_mean():
    """All elites equal to x: var' = factor * (x - old mean)^2 + damp, not damp alone."""
    config = tiny_config()
    cem = cem_lib.make_cem(config)
    state = cem.init({"w": jnp.zeros((3,))})
    pop = {"w": jnp.ones((config.pop_size, 3))}
    new = jax.jit(cem.tell)(state, pop, jnp.arange(config.pop_size, dtype=jnp.float32))
    damp = config.damp_tau * config.damp_init + (1 - config.damp_tau) * config.damp_final
    np.testing.assert_allclose(new.mean["w"], 1.0, rtol=1e-6)
    np.testing.assert_allclose(new.var["w"], 1.0 / config.num_elites + damp, rtol=1e-6)


def ask_many(config, state, num_draws: int):
    """`num_draws` populations stacked: every leaf [num_draws, pop_size, ...]."""
    cem = cem_lib.make_cem(config)
    keys = jax.random.split(jax.random.key(7), num_draws)
    return jax.jit(jax.vmap(cem.ask, in_axes=(0, None)))(keys, state)


@pytest.fixture(scope="module")
def spread_state():
    """A CEM state whose variance differs from one parameter to the next (1e-4 .. 1)."""
    rng = np.random.default_rng(1)
    mean = random_tree(rng)
    var = jax.tree.map(lambda m: 10.0 ** rng.uniform(-4, 0, m.shape).astype(np.float32), mean)
    return cem_lib.CEMState(mean=mean, var=var, damp=jnp.float32(1e-3), elite=mean)


def test_mirrored_samples(spread_state):
    config = tiny_config()
    pop = jax.jit(cem_lib.make_cem(config).ask)(jax.random.key(3), spread_state)
    half = config.pop_size // 2
    for p, m, v in zip(
        *map(jax.tree.leaves, (pop, spread_state.mean, spread_state.var)), strict=True
    ):
        eps = np.asarray(p, np.float64) - m  # [pop_size, ...]
        scale = np.sqrt(v)
        np.testing.assert_allclose(eps[:half] / scale, -eps[half:] / scale, atol=1e-4)
        assert np.all(np.abs(eps[:half]) > 0)  # really perturbed


def test_ask_sample_statistics(spread_state):
    """Over many draws each parameter has mean ~ mean and std ~ sqrt(var), leaf by leaf."""
    num_draws = 400  # x pop_size 10 = 4000 samples, 2000 independent pairs
    for antithetic in (True, False):
        config = tiny_config(antithetic=antithetic)
        pops = ask_many(config, spread_state, num_draws)
        for p, m, v in zip(
            *map(jax.tree.leaves, (pops, spread_state.mean, spread_state.var)), strict=True
        ):
            samples = np.asarray(p, np.float64).reshape(-1, *np.shape(m))
            std = np.sqrt(v)
            z_mean = (samples.mean(0) - m) / std * np.sqrt(samples.shape[0])
            assert np.all(np.abs(z_mean) < 5.0)  # exact for mirrored samples, ~N(0,1) otherwise
            np.testing.assert_allclose(samples.std(0), std, rtol=0.1)


def test_leaves_get_independent_noise():
    """Two leaves of equal shape and variance must not receive the same eps."""
    config = tiny_config()
    cem = cem_lib.make_cem(config)
    state = cem.init({"x": jnp.zeros((50,)), "y": jnp.zeros((50,))})
    pops = ask_many(config, state, 20)
    x, y = (np.asarray(pops[k]).reshape(-1) for k in ("x", "y"))
    assert abs(np.corrcoef(x, y)[0, 1]) < 0.1
    # ... nor do different individuals of one population (beyond the mirrored pairs).
    pop = np.asarray(pops["x"][0])
    assert abs(np.corrcoef(pop[0], pop[1])[0, 1]) < 0.5


def test_elitism_puts_the_previous_best_in_the_last_slot():
    config = tiny_config(elitism=True)
    cem = cem_lib.make_cem(config)
    ask, tell = jax.jit(cem.ask), jax.jit(cem.tell)
    rng = np.random.default_rng(2)
    state = cem.init(random_tree(rng))
    pop = ask(jax.random.key(0), state)
    fitness = jnp.asarray(rng.standard_normal(config.pop_size), jnp.float32)
    best = int(jnp.argmax(fitness))
    state = tell(state, pop, fitness)
    new_pop = ask(jax.random.key(1), state)
    for p, q in zip(jax.tree.leaves(pop), jax.tree.leaves(new_pop), strict=True):
        np.testing.assert_array_equal(q[-1], p[best])
        assert not np.array_equal(q[0], p[best])
    # Without elitism, the last slot is an ordinary (mirrored) sample.
    plain = jax.jit(cem_lib.make_cem(tiny_config()).ask)(jax.random.key(1), state)
    for p, q in zip(jax.tree.leaves(pop), jax.tree.leaves(plain), strict=True):
        assert not np.array_equal(q[-1], p[best])


# --- properties ----------------------------------------------------------------------------------

_POP, _LEAF = 10, (6,)
_floats = st.floats(-1e3, 1e3, width=32, allow_nan=False)
_PROPERTY_CONFIG = tiny_config()
_PROPERTY_CEM = cem_lib.make_cem(_PROPERTY_CONFIG)
_tell = jax.jit(_PROPERTY_CEM.tell)
_ask = jax.jit(_PROPERTY_CEM.ask)


@given(
    mean=hnp.arrays(np.float32, _LEAF, elements=_floats),
    pop=hnp.arrays(np.float32, (_POP, *_LEAF), elements=_floats),
    fitness=hnp.arrays(np.float32, (_POP,), elements=_floats),
    damp=st.floats(0.0, 1.0, width=32),
)
def test_property_variance_never_below_damp(mean, pop, fitness, damp):
    state = cem_lib.CEMState(
        mean={"w": mean}, var={"w": np.ones(_LEAF, np.float32)}, damp=np.float32(damp), elite=None
    )
    new = _tell(state, {"w": pop}, fitness)
    assert np.all(np.asarray(new.var["w"]) >= np.asarray(new.damp))
    assert float(new.damp) >= min(damp, _PROPERTY_CONFIG.damp_final) * (1 - 1e-6)


@given(
    mean=hnp.arrays(np.float32, _LEAF, elements=_floats),
    log_var=hnp.arrays(np.float32, _LEAF, elements=st.floats(-8, 2, width=32)),
    seed=st.integers(0, 2**31 - 1),
)
def test_property_mirrored_samples_average_to_the_mean(mean, log_var, seed):
    var = (10.0**log_var).astype(np.float32)
    state = cem_lib.CEMState(mean={"w": mean}, var={"w": var}, damp=np.float32(0), elite=None)
    pop = np.asarray(_ask(jax.random.key(seed), state)["w"], np.float64)
    half = _POP // 2
    pair_mean = (pop[:half] + pop[half:]) / 2
    tol = 1e-6 * (np.abs(mean) + np.sqrt(var) * 10) + 1e-30
    assert np.all(np.abs(pair_mean - mean) <= tol)
    assert np.all(np.abs(pop.mean(0) - mean) <= tol)
