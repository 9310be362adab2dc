"""The whole trainer: it learns, it is reproducible, it vmaps over seeds, it counts steps right."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import (
    EDGE_CONFIG,
    TINY,
    buffer_rows,
    check_generation,
    edge_done_rule,
    tiny_config,
)

from cemrl_jax import Config, make_train, make_trainer
from cemrl_jax.rollout import rollout

# Calibration (16 seeds, this config, these XLA flags): the initial mean actor scores -2.6..7.7;
# after 30 generations plain CEM (algo=cem) scores -1.5..7.7 (mean 3.6), CEM-TD3 with a critic
# that cannot learn (critic_lr=1e-9) -13..5.3, and CEM-TD3 10.6..16.8 (mean 14.1; the optimal
# policy scores ~17.6). The thresholds sit between.
LEARN_CONFIG = tiny_config(
    episode_length=20,
    total_steps=6_000,  # 30 generations
    start_steps=200,
    batch_size=32,
    buffer_size=10_000,
    num_eval_episodes=10,
)
LEARN_THRESHOLD = 8.5  # every seed
LEARN_MEAN_THRESHOLD = 10.0  # mean over the seeds
LEARN_SEEDS = jax.random.split(jax.random.key(2024), 3)

# Episodes of varying length, all ending early (conftest's toy_edge), a buffer of 97 transitions
# that wraps, and a budget (613) no generation hits exactly.
COUNT_CONFIG = EDGE_CONFIG
COUNT_SEEDS = jax.random.split(jax.random.key(7), 2)


def valid_rows(metrics, seed=None):
    """NumPy metrics restricted to the generations that ran (of one seed if vmapped); the final
    evaluation's row is left out (test_the_last_row_evaluates_the_final_mean)."""
    metrics = jax.tree.map(np.asarray, metrics)
    if seed is not None:
        metrics = jax.tree.map(lambda x: x[seed], metrics)
    valid = metrics["valid"] & ~metrics["final_eval"]
    return {k: v[valid] for k, v in metrics.items()}


@pytest.fixture(scope="module")
def learn_runs():
    train = jax.jit(jax.vmap(make_train(LEARN_CONFIG)))
    return train, train(LEARN_SEEDS)


@pytest.fixture(scope="module")
def count_runs(edge_trainer):
    """Two seeds of COUNT_CONFIG through `jax.vmap(make_train)`, split per seed, and the same two
    seeds as single runs: a Python loop over the jitted generation step (shared with other tests)
    with train()'s stopping rule."""
    batched = jax.jit(jax.vmap(make_train(COUNT_CONFIG)))(COUNT_SEEDS)
    runs = [jax.tree.map(lambda x, i=i: x[i], batched) for i in range(len(COUNT_SEEDS))]
    _, init, step, _ = edge_trainer
    singles = []
    for key in COUNT_SEEDS:
        state, rows = init(key), []
        while state.total_steps < COUNT_CONFIG.total_steps:
            state, metrics = step(state)
            rows.append(metrics)
        singles.append((state, jax.tree.map(lambda *xs: np.stack(xs), *rows)))
    return runs, singles


def test_cem_td3_learns_the_toy_task(learn_runs):
    _, (_, metrics) = learn_runs
    finals = []
    for seed in range(len(LEARN_SEEDS)):
        rows = valid_rows(metrics, seed)
        assert len(rows["eval_return"]) == 30
        finals.append(rows["eval_return"][-3:].mean())  # the mean actor of the last generations
        assert finals[-1] >= LEARN_THRESHOLD, rows["eval_return"]
    assert np.mean(finals) >= LEARN_MEAN_THRESHOLD, finals


def test_same_key_is_bit_identical(learn_runs):
    train, (state, metrics) = learn_runs
    state_again, metrics_again = train(LEARN_SEEDS)
    for a, b in zip(jax.tree.leaves(metrics), jax.tree.leaves(metrics_again), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(
        jax.tree.leaves(state.cem), jax.tree.leaves(state_again.cem), strict=True
    ):  # final mean, variance, damp, elite
        np.testing.assert_array_equal(a, b)
    for a, b in zip(
        jax.tree.leaves(state.critic), jax.tree.leaves(state_again.critic), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    # ... and different seeds give different runs.
    assert not np.array_equal(metrics["eval_return"][0], metrics["eval_return"][1])


def test_healthy_runs_flag_nothing_nonfinite(learn_runs, count_runs):
    _, (_, metrics) = learn_runs
    assert np.all(np.asarray(metrics["nonfinite"]) == 0)
    runs, _ = count_runs
    for _, m in runs:
        assert np.all(np.asarray(m["nonfinite"])[np.asarray(m["valid"])] == 0)


def test_metrics_rows_are_exactly_the_generations_run(learn_runs, count_runs):
    _, (state, metrics) = learn_runs
    runs, _ = count_runs
    for final_state, m in [
        (jax.tree.map(lambda x: x[0], state), jax.tree.map(lambda x: x[0], metrics))
    ] + runs:
        m = jax.tree.map(np.asarray, m)
        num = int(final_state.generation)
        rows = np.arange(len(m["valid"]))
        np.testing.assert_array_equal(m["valid"], rows <= num)  # and the final evaluation's
        np.testing.assert_array_equal(m["final_eval"], rows == num)
        np.testing.assert_array_equal(m["generation"][: num + 1], [*range(1, num + 1), num])
        for name, column in m.items():  # rows never reached stay zero
            assert not np.any(column[num + 1 :]), name
        assert m["env_steps"][num - 1] == m["env_steps"][num] == int(final_state.total_steps)


def test_toy_generations_count_every_step(learn_runs):
    """No termination in `toy`: every generation counts pop_size * episode_length steps."""
    _, (_, metrics) = learn_runs
    rows = valid_rows(metrics, 0)
    per_generation = LEARN_CONFIG.pop_size * LEARN_CONFIG.episode_length
    np.testing.assert_array_equal(np.diff(rows["env_steps"], prepend=0), per_generation)
    np.testing.assert_array_equal(rows["env_steps"][-1], LEARN_CONFIG.total_steps)


def test_gradient_steps_follow_the_previous_generation(learn_runs):
    """actor_steps = the previous generation's counted steps, once total_steps > start_steps."""
    _, (_, metrics) = learn_runs
    rows = valid_rows(metrics, 0)
    before = np.concatenate([[0], rows["env_steps"][:-1]])  # counted steps when a generation starts
    previous = np.diff(before, prepend=0)  # steps of the previous generation
    learning = before > LEARN_CONFIG.start_steps
    np.testing.assert_array_equal(rows["actor_steps"], np.where(learning, previous, 0))
    num_learners = LEARN_CONFIG.num_learners
    np.testing.assert_array_equal(
        rows["critic_steps"], rows["actor_steps"] // num_learners * num_learners
    )
    assert learning.sum() == 28  # 200 < 400: generations 3..30 learn (strict >)
    assert np.all(rows["critic_loss"][~learning] == 0) and np.all(rows["critic_loss"][learning] > 0)


def test_eval_is_logged_against_the_mean_that_generated_the_population(learn_runs, count_runs):
    _, (_, metrics) = learn_runs
    runs, _ = count_runs
    for rows in [valid_rows(metrics, 0)] + [valid_rows(m) for _, m in runs]:
        np.testing.assert_array_equal(
            rows["eval_env_steps"], np.concatenate([[0], rows["env_steps"][:-1]])
        )


def test_counted_steps_and_the_crossing_generation(count_runs):
    runs, _ = count_runs
    config = COUNT_CONFIG
    for state, metrics in runs:
        rows = valid_rows(metrics)
        steps = rows["env_steps"]
        per_generation = np.diff(steps, prepend=0)
        assert len(set(per_generation.tolist())) > 1  # lengths really vary
        assert np.all(per_generation >= config.pop_size)
        assert np.all(per_generation <= config.pop_size * config.episode_length)
        # The generation that crosses the budget completes, and it is the last one.
        assert steps[-1] >= config.total_steps > steps[-2]
        assert steps[-1] > config.total_steps  # 613 is not hit exactly: it was crossed
        # The buffer holds the last buffer_size counted steps; the last generation's rows are
        # its population's episodes (tests/test_edge_cases.py checks every generation).
        capacity = config.buffer_size
        assert int(state.replay.size) == min(steps[-1], capacity)
        assert int(state.replay.insert_pos) == steps[-1] % capacity
        last = int(per_generation[-1])
        rows_last = buffer_rows(state.replay, (steps[-1] - last) % capacity, last)
        last_metrics = {k: v[-1] for k, v in rows.items()}
        check_generation(config, last_metrics, rows_last, edge_done_rule)


def test_vmap_over_seeds_equals_single_runs(count_runs):
    runs, singles = count_runs
    for (state, metrics), (single_state, single_metrics) in zip(runs, singles, strict=True):
        num = int(single_state.generation)
        assert int(state.generation) == num == len(single_metrics["generation"])
        assert set(metrics) == set(single_metrics) | {"valid", "final_eval"}
        rows = {
            k: np.asarray(v)[:num] for k, v in metrics.items() if k not in ("valid", "final_eval")
        }
        for a, b in zip(
            jax.tree.leaves((state, rows)),
            jax.tree.leaves((single_state, single_metrics)),
            strict=True,
        ):
            if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
                np.testing.assert_array_equal(jax.random.key_data(a), jax.random.key_data(b))
            elif jnp.issubdtype(a.dtype, jnp.floating):
                np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
            else:
                np.testing.assert_array_equal(a, b)
    # The two seeds really ran different numbers of steps (vmapped while_loop, batched predicate).
    assert runs[0][0].total_steps != runs[1][0].total_steps


def test_second_call_of_the_jitted_step_does_not_compile_again(edge_trainer):
    _, init, step, traces = edge_trainer
    state = init(jax.random.key(0))
    num_traces = len(traces)  # another test may have traced it already (a shared fixture)
    for _ in range(3):
        state, _ = step(state)
    assert len(traces) == max(num_traces, 1)
    assert step._cache_size() == 1


def test_eval_plays_the_mean_that_generated_the_population():
    """From a fixed start the mean actor's return is deterministic: it must be the old mean's."""
    config = tiny_config(env="toy_fixed_start", algo="cem", num_learners=0, sigma_init=0.1)
    trainer = make_trainer(config)
    step = jax.jit(trainer.step)

    @jax.jit
    def mean_return(params):
        env, policy, length = trainer.env, trainer.actor.apply, config.episode_length
        return rollout(jax.random.key(0), env, policy, params, length).episode_return

    state = jax.jit(trainer.init)(jax.random.key(0))
    for _ in range(3):
        new_state, metrics = step(state)
        old, new = float(mean_return(state.cem.mean)), float(mean_return(new_state.cem.mean))
        assert abs(old - new) > 1e-3  # the two candidates differ
        np.testing.assert_allclose(float(metrics["eval_return"]), old, rtol=1e-5)
        assert float(metrics["eval_return_std"]) < 1e-5  # every evaluation episode is the same
        state = new_state


def test_the_last_row_evaluates_the_final_mean():
    """Once the budget is reached the final mean (after the last tell) is evaluated, uncounted:
    the last row stands at the final step count. From a fixed start a mean's return is
    deterministic, so it is checked against an independent rollout of that mean."""
    config = tiny_config(env="toy_fixed_start", algo="cem", num_learners=0, sigma_init=0.1)
    config = config.replace(total_steps=300)  # 3 generations of 100 counted steps
    trainer = make_trainer(config)
    state, m = jax.jit(make_train(config))(jax.random.key(0))
    m = jax.tree.map(np.asarray, m)
    rows = np.flatnonzero(m["valid"])
    last, crossing = rows[-1], rows[-2]
    assert m["final_eval"][last] and m["final_eval"].sum() == 1
    assert m["generation"][last] == m["generation"][crossing] == int(state.generation) == 3
    assert m["env_steps"][last] == m["eval_env_steps"][last] == int(state.total_steps) == 300
    assert m["eval_env_steps"][crossing] == 200  # that row evaluated the mean before it

    @jax.jit
    def mean_return(params):
        env, policy, length = trainer.env, trainer.actor.apply, config.episode_length
        return rollout(jax.random.key(5), env, policy, params, length).episode_return

    final = float(mean_return(state.cem.mean))
    np.testing.assert_allclose(m["eval_return"][last], final, rtol=1e-5)
    assert abs(m["eval_return"][crossing] - final) > 1e-3  # the crossing row's mean is older
    assert m["eval_return_std"][last] < 1e-5 and m["nonfinite"][last] == 0
    assert np.isnan(m["fitness_mean"][last])  # no population was played in that row


def test_a_seed_past_the_budget_keeps_its_state_without_batching_the_steps_constants():
    """step_within_budget under a vmap over seeds: the seed below the budget steps, the one past
    it keeps its state and logs zeros, and what the step closes over (MuJoCo Warp's model, in a
    `custom_vmap` that refuses batched constants) is not broadcast over the seeds."""
    from cemrl_jax.core import step_within_budget

    table = jnp.arange(3.0)  # a constant of the step, like a physics model

    @jax.custom_batching.custom_vmap
    def lookup(x):
        return x + table

    @lookup.def_vmap
    def _lookup_rule(axis_size, in_batched, x):
        return x + table, in_batched[0]

    class State(NamedTuple):
        x: jax.Array
        total_steps: jax.Array

    def step(state, active=True):
        moved = {"moved": state.x.sum() + 1.0, "told": jnp.asarray(active, jnp.float32) + 1.0}
        return State(lookup(state.x), state.total_steps + 5), moved

    states = State(jnp.ones((2, 3)), jnp.array([0, 10], jnp.int32))
    new, metrics, active = jax.jit(jax.vmap(lambda s: step_within_budget(step, s, 10)))(states)
    np.testing.assert_array_equal(np.asarray(active), [True, False])
    np.testing.assert_array_equal(np.asarray(new.x), [[1.0, 2.0, 3.0], [1.0, 1.0, 1.0]])
    np.testing.assert_array_equal(np.asarray(new.total_steps), [5, 10])
    np.testing.assert_array_equal(np.asarray(metrics["moved"]), [4.0, 0.0])
    np.testing.assert_array_equal(np.asarray(metrics["told"]), [2.0, 0.0])  # the step knew


@pytest.mark.parametrize("algo", ["cem_td3", "td3", "erl"])
def test_an_inactive_step_plays_nothing_and_learns_nothing(algo):
    """`step(state, active=False)` (a seed past its budget, whose result is discarded): no
    episode holds the play batch and no gradient step runs (that an active one is the plain step
    is what test_vmap_over_seeds_equals_single_runs and tests/test_driver.py check)."""
    config = Config(**{**TINY, "algo": algo, "start_steps": 20, "total_steps": 400})
    trainer = make_trainer(config)
    step = jax.jit(trainer.step)  # `active` traced: one program for both (the driver's way)
    state = jax.jit(trainer.init)(jax.random.key(0))
    for _ in range(3):  # past start_steps: the next generation would learn
        state, _ = step(state, True)
    _, plain = step(state, True)
    idle_state, idle = step(state, False)
    assert int(plain["play_steps" if "play_steps" in plain else "env_steps"]) > 0
    assert int(idle_state.total_steps) == int(state.total_steps)  # nothing counted
    if "play_steps" in idle:
        assert int(idle["play_steps"]) == 0
    steps = [k for k in ("actor_steps", "critic_steps") if k in plain]
    assert steps and all(int(plain[k]) > 0 for k in steps), plain.keys()
    assert all(int(idle[k]) == 0 for k in steps)
