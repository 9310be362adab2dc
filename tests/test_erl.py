"""ERL's operators (tournament, crossover, mutation, epoch) against hand-worked cases and NumPy
replays of the reference's sequential, in-place loops (core/mod_neuro_evo.py)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import compile_fast, tiny_config

from cemrl_jax.algos import erl, ga

# Jitted once per shape: eager dispatch op by op is slower than one compilation.
crossover_leaf = jax.jit(ga.crossover_leaf)
mutate_leaf = jax.jit(ga.mutate_leaf, static_argnums=(2, 3))
plan_epoch = jax.jit(ga.plan_epoch, static_argnums=(2,))


# --- NumPy replays of the reference loops ---------------------------------------------------------


def numpy_crossover(w1, w2, unit, to_first, count):
    """crossover_inplace on one leaf: operation k copies unit `unit[k]` into the receiver."""
    w1, w2 = np.array(w1, np.float64), np.array(w2, np.float64)
    for k in range(count):
        u = unit[k]
        if to_first[k]:  # receiver_choice < 0.5: W1 receives
            w1[..., u] = w2[..., u]
        else:
            w2[..., u] = w1[..., u]
    return w1, w2


def numpy_mutate(w, index, kind, noise, count, std, super_std):
    """mutate_inplace on one kernel, operation by operation, with the +-1e6 hard limit."""
    flat = np.array(w, np.float64).reshape(-1)
    for k in range(count):
        i = index[k]
        if kind[k] == ga.SUPER:
            flat[i] += noise[k] * super_std * flat[i]  # random.gauss(0, super_std * W)
        elif kind[k] == ga.RESET:
            flat[i] = noise[k]  # random.gauss(0, 1)
        else:
            flat[i] += noise[k] * std * flat[i]
        flat[i] = np.clip(flat[i], -ga.WEIGHT_LIMIT, ga.WEIGHT_LIMIT)
    return flat.reshape(np.shape(w))


# --- tournament ---------------------------------------------------------------------------------


def test_tournament_by_hand():
    order = jnp.array([3, 1, 0, 2])  # individual 3 is the best, then 1, 0, 2
    draws = jnp.array([[2, 0, 3], [1, 3, 2], [3, 3, 3]])  # best ranks drawn: 0, 1, 3
    np.testing.assert_array_equal(ga.tournament(order, draws), [3, 1, 2])


# --- crossover ----------------------------------------------------------------------------------


def test_crossover_by_hand():
    # unit 2: gene 1 receives (1), then gene 2 receives (already equal); unit 0: gene 2 receives.
    ops = ga.CrossoverOps(
        unit=jnp.array([2, 2, 0, 1]), to_first=jnp.array([True, False, False, True]), count=3
    )
    c1, c2 = crossover_leaf(jnp.zeros(4), jnp.ones(4), ops)  # the 4th operation is not made
    np.testing.assert_array_equal(c1, [0, 0, 1, 0])
    np.testing.assert_array_equal(c2, [0, 1, 1, 1])


@pytest.mark.parametrize("shape", [(3, 5), (5,)])
def test_crossover_replays_the_sequential_loop(shape):
    rng = np.random.default_rng(0)
    max_ops = ga.crossover_max_ops(shape)
    for _ in range(30):
        w1, w2 = rng.standard_normal(shape), rng.standard_normal(shape)
        unit = rng.integers(0, shape[-1], max_ops)  # few units: many repeated hits
        to_first = rng.random(max_ops) < 0.5
        count = int(rng.integers(0, max_ops))
        ops = ga.CrossoverOps(jnp.array(unit), jnp.array(to_first), jnp.int32(count))
        got = crossover_leaf(jnp.array(w1, jnp.float32), jnp.array(w2, jnp.float32), ops)
        want = numpy_crossover(w1, w2, unit, to_first, count)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-6)


def test_crossover_ops_follow_the_reference_draws():
    # A [2, 4] kernel: 4 units, up to 2 * 4 operations: u = [count, unit x 8, receiver x 8].
    count = [0.55]  # randint(0, 8) -> floor(0.55 * 8) = 4
    units = [0.0, 0.3, 0.99, 0.5, 0.6, 0.2, 0.1, 0.9]  # randint(0, 4) -> floor(u * 4)
    sides = [0.4, 0.7, 0.49, 0.51, 0.0, 0.99, 0.3, 0.6]  # < 0.5: gene 1 receives
    assert ga.crossover_num_uniforms((2, 4)) == 17
    ops = ga.crossover_ops(jnp.array(count + units + sides), (2, 4))
    assert int(ops.count) == 4
    np.testing.assert_array_equal(ops.unit, [0, 1, 3, 2, 2, 0, 0, 3])
    np.testing.assert_array_equal(ops.to_first, [1, 0, 1, 0, 1, 0, 1, 0])


# --- mutation -----------------------------------------------------------------------------------


def test_mutation_by_hand():
    w = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    ops = ga.MutationOps(
        index=jnp.array([0, 0, 3, 1]),
        kind=jnp.array([ga.NORMAL, ga.RESET, ga.SUPER, ga.NORMAL]),
        noise=jnp.array([0.5, -2.0, 0.1, 1.0]),
        count=jnp.int32(3),
    )
    # w0: 1 -> 1 (1 + 0.1 * 0.5) = 1.05 -> reset to -2;  w3: 4 (1 + 10 * 0.1) = 8;  4th not made.
    np.testing.assert_allclose(mutate_leaf(w, ops, 0.1, 10.0), [[-2.0, 2.0], [3.0, 8.0]])
    # A normal mutation after a reset scales the reset value: -2 (1 + 0.1 * 0.5) = -2.1.
    ops = ga.MutationOps(
        jnp.array([0, 0]), jnp.array([ga.RESET, ga.NORMAL]), jnp.array([-2.0, 0.5]), jnp.int32(2)
    )
    np.testing.assert_allclose(mutate_leaf(w, ops, 0.1, 10.0)[0, 0], -2.1, rtol=1e-6)


def test_mutation_replays_the_sequential_loop():
    rng = np.random.default_rng(1)
    for _ in range(30):
        w = rng.standard_normal((3, 4))
        max_ops = 30  # many more operations than weights: repeated hits and resets
        index = rng.integers(0, w.size, max_ops)
        kind = rng.choice([ga.NORMAL, ga.SUPER, ga.RESET], max_ops, p=[0.6, 0.2, 0.2])
        noise = rng.standard_normal(max_ops)
        count = int(rng.integers(0, max_ops))
        ops = ga.MutationOps(
            jnp.array(index), jnp.array(kind), jnp.array(noise, jnp.float32), jnp.int32(count)
        )
        got = mutate_leaf(jnp.array(w, jnp.float32), ops, 0.1, 10.0)
        want = numpy_mutate(w, index, kind, noise, count, 0.1, 10.0)
        np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-6)


def test_mutation_ops_follow_the_reference_draws():
    # size 20, frac 0.1 -> max_ops = 2: u = [gate, prob, count, index x2, kind x2]
    u = jnp.array([0.3, 0.2, 0.75, 0.5, 0.99, 0.04, 0.07])
    ops = ga.mutation_ops(u, jnp.array([1.0, 2.0]), 20, 0.1, 0.05, 0.05)
    assert int(ops.count) == 1  # gate: 0.3 < 2 * 0.2; count = floor(0.75 * 2)
    np.testing.assert_array_equal(ops.index, [10, 19])
    np.testing.assert_array_equal(ops.kind, [ga.SUPER, ga.RESET])  # 0.04 < 0.05 <= 0.07 < 0.1
    closed = ga.mutation_ops(u.at[0].set(0.5), jnp.zeros(2), 20, 0.1, 0.05, 0.05)
    assert int(closed.count) == 0  # 0.5 >= 2 * 0.2: this kernel is not mutated


def test_mutate_leaves_biases_and_layer_norm_alone():
    gene = {"kernel": jnp.ones((6, 5)), "bias": jnp.ones(5), "ln": {"scale": jnp.ones(5)}}
    keys = jax.random.split(jax.random.key(0), 20)
    out = compile_fast(jax.vmap(lambda k: ga.mutate(k, gene, 0.5, 0.1, 0.05, 10.0, 0.05)), keys)(
        keys
    )
    np.testing.assert_array_equal(out["bias"], 1.0)
    np.testing.assert_array_equal(out["ln"]["scale"], 1.0)
    changed = (np.asarray(out["kernel"]) != 1.0).reshape(20, -1).sum(axis=1)
    assert changed.max() <= np.ceil(0.5 * 30) and changed.max() > 0


# --- the epoch plan -----------------------------------------------------------------------------


def draws(**values):
    base = dict(
        offspring_dup=0.0,
        shuffle=jnp.zeros(6),
        unselect_dup=0.0,
        elite_pick=jnp.zeros(6),
        offspring_pick=jnp.zeros(6),
        cross_coin=jnp.ones(6),
    )
    base.update(values)
    return ga.EpochDraws(**{k: jnp.asarray(v) for k, v in base.items()})


FITNESS = jnp.array([5.0, 0.0, 3.0, 1.0, 4.0, 2.0])  # ranks: 0, 4, 2, 5, 3, 1 (best first)


def test_epoch_plan_by_hand():
    # Tournament best ranks [1, 1, 2, 1, 2] -> winners 4, 4, 2, 4, 2 -> offsprings [2, 4].
    # Unselects {1, 3, 5} shuffled by priorities (0.7, 0.1, 0.4) -> [3, 5, 1]; elite 0 -> slot 3.
    # Pair (5, 1): first parent the elite (0), second parent offspring [2, 4][floor(0.6 * 2)] = 4;
    # slot 5 takes the child on the elite's side, slot 1 the other.
    # Selected pair (2, 4) crosses (coin 0.3 < 0.5): slot 2 child A, slot 4 child B.
    tour = jnp.array([[1, 3, 5], [1, 1, 4], [2, 2, 5], [5, 1, 3], [2, 4, 3]])
    shuffle = jnp.array([0.0, 0.7, 0.0, 0.1, 0.0, 0.4])
    plan = plan_epoch(
        FITNESS,
        draws(
            tournament=tour,
            shuffle=shuffle,
            offspring_pick=jnp.full(6, 0.6),
            cross_coin=jnp.full(6, 0.3),
        ),
        num_elites=1,
        crossover_prob=0.5,
    )
    np.testing.assert_array_equal(plan.parent_a, [0, 0, 2, 0, 2, 0])
    np.testing.assert_array_equal(np.asarray(plan.parent_b)[[1, 2, 4, 5]], [4, 4, 4, 4])
    np.testing.assert_array_equal(plan.cross, [False, True, True, False, True, True])
    np.testing.assert_array_equal(np.asarray(plan.take_b)[[1, 2, 4, 5]], [1, 0, 1, 0])
    assert plan.pair[1] == plan.pair[5] and plan.pair[2] == plan.pair[4] != plan.pair[1]
    np.testing.assert_array_equal(plan.mutate, [True, True, True, False, True, True])
    np.testing.assert_array_equal(plan.is_elite, [True, False, False, False, False, False])
    np.testing.assert_array_equal(plan.is_selected, [False, False, True, False, True, False])


def test_epoch_plan_odd_counts_by_hand():
    # Winners 4, 4, 2, 4, 3 -> offsprings [2, 3, 4] + a duplicate ([2, 3, 4][1] = 3).
    # Unselects {1, 5} -> [5, 1] (priorities 0.7, 0.2); elite 0 -> slot 5; left: [1], odd ->
    # duplicated: the pair (1, 1) ends as a plain copy of offspring [2, 3, 4, 3][floor(0.6 * 4)]
    # = 4 (the reference clones the elite, then the offspring into slot 1; crossing a slot with
    # itself changes nothing). No selected pair crosses (crossover_prob 0).
    tour = jnp.array([[1, 5, 5], [1, 1, 4], [2, 2, 5], [5, 1, 3], [4, 4, 5]])
    shuffle = jnp.array([0.0, 0.7, 0.0, 0.0, 0.0, 0.2])
    plan = plan_epoch(
        FITNESS,
        draws(tournament=tour, shuffle=shuffle, offspring_dup=0.5, offspring_pick=jnp.full(6, 0.6)),
        num_elites=1,
        crossover_prob=0.0,
    )
    np.testing.assert_array_equal(plan.parent_a, [0, 4, 2, 3, 4, 0])
    np.testing.assert_array_equal(plan.cross, [False] * 6)
    np.testing.assert_array_equal(plan.mutate, [True, True, True, True, True, False])


def test_apply_plan_children_and_elites():
    # kernel of individual i, row r: 10 i + r (every unit, a column, tells its parent)
    rows = jnp.arange(3.0)[None, :, None]
    pop = {"kernel": 10 * jnp.arange(6.0)[:, None, None] + rows + jnp.zeros((6, 3, 4))}
    plan = ga.Plan(
        parent_a=jnp.array([0, 0, 2, 0, 2, 0]),
        parent_b=jnp.array([0, 4, 4, 3, 4, 4]),
        cross=jnp.array([False, True, True, False, True, True]),
        take_b=jnp.array([False, True, False, False, True, False]),
        pair=jnp.array([0, 0, 6, 3, 6, 0]),
        mutate=jnp.array([True, True, True, False, True, True]),
        is_elite=jnp.zeros(6, bool),
        is_selected=jnp.zeros(6, bool),
    )
    kwargs = dict(frac=0.1, std=0.1, super_prob=0.05, super_std=10.0, reset_prob=0.05)
    key = jax.random.key(3)
    out = compile_fast(lambda k: ga.apply_plan(k, pop, plan, 0.0, kwargs), key)(key)
    kernel, old = np.asarray(out["kernel"]), np.asarray(pop["kernel"])
    np.testing.assert_array_equal(kernel[0], old[0])  # a copy of itself
    np.testing.assert_array_equal(kernel[3], old[0])  # the elite's copy
    for (a, b), (pa, pb) in (((5, 1), (0, 4)), ((2, 4), (2, 4))):  # one crossover's children
        for unit in range(4):
            col_a, col_b = kernel[a][:, unit], kernel[b][:, unit]
            kept = np.array_equal(col_a, old[pa][:, unit]) and np.array_equal(
                col_b, old[pb][:, unit]
            )
            # touched: both children share one parent's unit; untouched: each keeps its side's
            shared = np.array_equal(col_a, col_b) and any(
                np.array_equal(col_a, old[p][:, unit]) for p in (pa, pb)
            )
            assert kept or shared


def test_evolve_keeps_the_elite_and_mutates_the_rest():
    config = tiny_config(algo="erl")
    pop = jax.vmap(lambda k: {"kernel": jax.random.normal(k, (8, 6)), "bias": jnp.zeros(6)})(
        jax.random.split(jax.random.key(0), config.pop_size)
    )
    fitness = jnp.arange(config.pop_size, dtype=jnp.float32)  # individual 9 is the best
    key = jax.random.key(1)
    new, plan = compile_fast(lambda k: erl.evolve(k, config, pop, fitness), key)(key)
    old_k, new_k = np.asarray(pop["kernel"]), np.asarray(new["kernel"])
    same_as_elite = [np.array_equal(new_k[i], old_k[9]) for i in range(config.pop_size)]
    assert any(same_as_elite)  # the elite survives, untouched, in some slot
    assert np.asarray(plan.is_elite).sum() == erl.num_elites(config) == 1
    unchanged = sum(any(np.array_equal(new_k[i], old_k[j]) for j in range(10)) for i in range(10))
    assert unchanged < config.pop_size  # mutation and crossover happened


def test_learner_output_layer_starts_at_a_tenth():
    """ERL's `Actor(args, init=True)`: output weight and bias x 0.1; hidden layers untouched."""
    from cemrl_jax.networks import make_actor

    config = tiny_config(algo="erl", actor_hidden=(16, 8))
    actor = make_actor(config, 2)
    params = actor.init(jax.random.key(0), jnp.zeros(3))
    scaled = erl.scale_output_layer(params, len(config.actor_hidden))
    mlp, new = params["params"]["MLP_0"], scaled["params"]["MLP_0"]
    for name in ("TorchDense_0", "TorchDense_1"):
        for leaf in ("kernel", "bias"):
            np.testing.assert_array_equal(new[name][leaf], mlp[name][leaf])
    for leaf in ("kernel", "bias"):
        np.testing.assert_allclose(new["TorchDense_2"][leaf], 0.1 * mlp["TorchDense_2"][leaf])
    state = erl.make_trainer(config).init(jax.random.key(1))
    out = state.learner.params["params"]["MLP_0"]["TorchDense_2"]["kernel"]
    pop_out = state.pop["params"]["MLP_0"]["TorchDense_2"]["kernel"]
    bound = 1 / np.sqrt(8)  # PyTorch's default: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
    assert np.abs(out).max() <= 0.1 * bound < np.abs(pop_out).max()  # learner scaled, pop. not


def test_the_documented_erl_settings_are_the_code_s():
    """docs/faithfulness.md's ERL tables and erl.py's note name the values the code uses."""
    import re
    from pathlib import Path

    from conftest import compose

    text = (Path(__file__).parents[1] / "docs" / "faithfulness.md").read_text()
    section = text[text.index("## ERL") :]
    default = compose("env=halfcheetah", "algo=erl")  # a task without settings of its own
    settings = dict(re.findall(r"`(erl_\w+)=([0-9.]+)`", section))
    assert settings.get("erl_mutation_std") == "0.1"  # their released mutate_inplace
    for name, value in settings.items():
        assert getattr(default, name) == float(value), name
    rows = re.findall(r"^\| (\w+) \| ([0-9.]+) \| (\d+) \| (\d+) \|$", section, re.M)
    assert {env for env, *_ in rows} >= {"hopper", "ant", "walker2d", "reacher"}
    for env, fraction, period, evals in rows:
        config = compose(f"env={env}", "algo=erl")
        got = (config.erl_elite_fraction, config.erl_sync_period, config.erl_num_evals)
        assert got == (float(fraction), int(period), int(evals)), env
    # The docstring's note on the mutation strength: the released code's value, our default.
    stated = re.findall(r"mut_strength = ([0-9.]+)", erl.__doc__)
    assert stated and all(float(v) == default.erl_mutation_std for v in stated), stated
