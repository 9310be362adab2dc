"""Every algorithm of the paper in the same machinery: it learns `toy`, honours the trainer
contract (counted steps, logs, `jax.jit(jax.vmap(train))`), and runs with every variant."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from conftest import compile_fast

from cemrl_jax import Config, make_train, make_trainer
from cemrl_jax.algos.erl import ERLState
from cemrl_jax.algos.multi_td3 import MultiTD3State

BASE = dict(
    env="toy",
    episode_length=20,
    start_steps=200,
    actor_hidden=(16,),
    critic_hidden=(32, 32),
    batch_size=32,
    buffer_size=4_000,
    num_eval_episodes=5,
    loop_unroll=1,  # compiles faster; test_unroll.py checks that unrolling changes nothing
)
# Tiny budgets that solve `toy` (optimum ~17.6; an untrained actor scores 2.9 on average, 8.9 at
# the 99th percentile, 11.5 at most over 2000 random initialisations; doing nothing scores 4.7).
# CEM alone searches slowly: a smaller actor and a larger, slower-decaying variance. CEM-TD3's
# own learning check is tests/test_train.py's (one compilation of it is enough per suite).
CASES = {
    "cem_ddpg": dict(total_steps=6_000, eval_every=500),  # generations of 200 steps: every 3rd
    "cem": dict(
        total_steps=40_000, actor_hidden=(4,), sigma_init=3e-2, damp_init=3e-2, damp_final=1e-2,
        eval_every=1_000,
    ),
    "td3": dict(total_steps=1_500, eval_every=70),  # rounds of 20 steps: every 4th evaluates
    "multi_td3": dict(total_steps=1_500, num_learners=3, eval_every=0),  # every round
    "erl": dict(total_steps=6_000),
}
SOLVED = 12.0  # mean final evaluation return over the seeds
NUM_SEEDS = 2
REQUIRED = ("generation", "env_steps", "eval_env_steps", "eval_return", "nonfinite")



def config_for(algo: str, **overrides) -> Config:
    return Config(algo=algo, **{**BASE, **CASES.get(algo, {}), **overrides})


@pytest.fixture(scope="module", params=sorted(CASES))
def run(request):
    """One compilation per algorithm: NUM_SEEDS seeds in one `jax.jit(jax.vmap(train))`."""
    config = config_for(request.param)
    keys = jax.random.split(jax.random.key(0), NUM_SEEDS)
    state, metrics = compile_fast(jax.vmap(make_train(config)), keys)(keys)
    return config, state, jax.tree.map(np.asarray, metrics)


def rows(metrics, seed, name):
    """A column over one seed's generations (the final evaluation's row left out)."""
    return metrics[name][seed][metrics["valid"][seed] & ~metrics["final_eval"][seed]]


def _eval_schedule(config, before):
    """NumPy model of the reference's evaluations (the first round, then once `eval_every`
    counted steps have passed since the last): the steps of the latest one, row by row."""
    latest, next_eval, out = 0, 0, []
    for steps in before:
        if steps >= next_eval:
            latest, next_eval = steps, steps + config.eval_every
        out.append(latest)
    return np.array(out)


def test_evaluations_come_only_when_due(run):
    """Every algorithm but ERL (whose champion is tested every generation, as in its code)
    evaluates on the reference's schedule and carries the latest evaluation between."""
    config, _, m = run
    assert ("evaluated" in m) == (config.algo != "erl")
    if config.algo == "erl":
        return
    for seed in range(NUM_SEEDS):
        before = np.concatenate([[0], rows(m, seed, "env_steps")[:-1]])
        evaluated = rows(m, seed, "evaluated").astype(bool)
        np.testing.assert_array_equal(evaluated, _eval_schedule(config, before) == before)
        if config.eval_every:
            assert 0 < evaluated.sum() < len(evaluated)
        returns = rows(m, seed, "eval_return")  # carried over between evaluations
        carried = ~evaluated[1:]
        np.testing.assert_array_equal(returns[1:][carried], returns[:-1][carried])


def test_learns_toy(run):
    config, _, m = run
    first = np.mean([rows(m, s, "eval_return")[0] for s in range(NUM_SEEDS)])
    final = np.mean([rows(m, s, "eval_return")[-3:].mean() for s in range(NUM_SEEDS)])
    assert first < SOLVED < final, f"{config.algo}: untrained {first:.2f}, trained {final:.2f}"


def test_trainer_contract(run):
    config, state, m = run
    assert set(REQUIRED) <= set(m)
    for seed in range(NUM_SEEDS):
        env_steps, eval_steps = rows(m, seed, "env_steps"), rows(m, seed, "eval_env_steps")
        num_rows = len(env_steps)
        assert int(state.generation[seed]) == num_rows
        assert int(state.total_steps[seed]) == env_steps[-1] >= config.total_steps
        np.testing.assert_array_equal(rows(m, seed, "generation"), np.arange(1, num_rows + 1))
        # The policy evaluated in a row is the one formed before that row's counted steps,
        # evaluated once eval_every steps have passed since the last evaluation (ERL: always).
        before = np.concatenate([[0], env_steps[:-1]])
        expected = _eval_schedule(config, before) if "evaluated" in m else before
        np.testing.assert_array_equal(eval_steps, expected)
        # `toy` never terminates: a step plays `episodes_per_generation` full, counted episodes.
        steps = np.diff(np.concatenate([[0], env_steps]))
        assert (steps == config.episodes_per_generation * config.episode_length).all()
        assert (rows(m, seed, "nonfinite") == 0).all()
        assert np.isfinite(rows(m, seed, "eval_return")).all()
        # Then the final policy's evaluation, uncounted, at the final step count.
        last = np.flatnonzero(m["valid"][seed])[-1]
        assert m["final_eval"][seed][last] and m["final_eval"][seed].sum() == 1
        assert m["generation"][seed][last] == num_rows and m["nonfinite"][seed][last] == 0
        assert m["env_steps"][seed][last] == m["eval_env_steps"][seed][last] == env_steps[-1]
        assert np.isfinite(m["eval_return"][seed][last])
        if "evaluated" in m:
            assert m["evaluated"][seed][last]
    if config.uses_critic:  # every counted transition is stored
        stored = np.minimum(np.asarray(state.total_steps), config.buffer_size)
        np.testing.assert_array_equal(np.asarray(state.replay.size), stored)


def test_baseline_specifics(run):
    config, state, m = run
    if config.algo == "cem_ddpg":  # DDPG: one critic head, no twin
        assert all(x.shape[1] == 1 for x in jax.tree.leaves(state.critic.params))
    if config.algo in ("td3", "multi_td3"):
        assert isinstance(state, MultiTD3State)
        num_actors = 1 if config.algo == "td3" else config.num_learners
        assert jax.tree.leaves(state.actors.params)[0].shape[:2] == (NUM_SEEDS, num_actors)
        for seed in range(NUM_SEEDS):  # uniformly random actions until start_steps
            random_phase = rows(m, seed, "random_phase")
            before = np.concatenate([[0], rows(m, seed, "env_steps")[:-1]])
            expected = before < config.start_steps
            np.testing.assert_array_equal(random_phase, expected)
            critic_steps = rows(m, seed, "critic_steps")  # as many iterations as steps, per actor
            assert (critic_steps == num_actors * num_actors * config.episode_length).all()
    if config.algo == "erl":
        assert isinstance(state, ERLState)
        for seed in range(NUM_SEEDS):
            generation, synced = rows(m, seed, "generation"), rows(m, seed, "synced")
            # learning from generation 1 on (220 transitions > 5 x 32); sync every 10th
            np.testing.assert_array_equal(synced, generation % config.erl_sync_period == 0)
            outcome = rows(m, seed, "learner_outcome")
            after_sync = np.concatenate([[False], synced[:-1]])
            assert (outcome[after_sync] >= 0).all() and (outcome[~after_sync] == -1).all()


# --- every variant with every algorithm where it applies -------------------------------------
VARIANTS = {
    "cem_td3": dict(
        actor_activation="relu",
        layer_norm=True,
        elitism=True,
        weights="uniform",
        var_scale="paper",
        importance_mixing=True,
        action_noise=True,
    ),
    "cem_ddpg": dict(actor_activation="relu", layer_norm=True, importance_mixing=True),
    "cem": dict(actor_activation="relu", layer_norm=True, elitism=True, importance_mixing=True),
    "td3": dict(actor_activation="relu", layer_norm=True),
    "multi_td3": dict(actor_activation="relu", layer_norm=True),
    "erl": dict(actor_activation="relu", layer_norm=True),
}


# Executed: CEM-TD3 with every switch at once runs all of the CEM family's variant code (plain CEM
# with importance mixing runs in tests/test_importance_mixing.py); the rest are traced.
RUN_VARIANTS = ("cem_td3",)


def variant_config(algo: str) -> Config:
    return config_for(algo, total_steps=600, start_steps=100, **VARIANTS[algo])


@pytest.mark.parametrize("algo", sorted(set(VARIANTS) - set(RUN_VARIANTS)))
def test_variants_build(algo):
    """Every switch that applies, at once: the whole run traces (shapes, parameters) for every
    algorithm. Tracing, not compiling, keeps this quick; the networks and CEM code it exercises
    are shared, and run for real in `test_variants_run`."""
    config = variant_config(algo)
    trainer = make_trainer(config)
    assert trainer.actor.activation == "relu" and trainer.actor.layer_norm
    state, metrics = jax.eval_shape(make_train(config), jax.random.key(1))
    params = config.spec.policy(state)
    paths = [str(path) for path, _ in jax.tree_util.tree_leaves_with_path(params)]
    assert any("LayerNorm" in p for p in paths)
    assert set(REQUIRED) <= set(metrics)
    assert ("num_reused" in metrics) == config.importance_mixing
    assert ("noisy_return" in metrics) == config.action_noise


@pytest.mark.parametrize("algo", RUN_VARIANTS)
def test_variants_run(algo):
    config = variant_config(algo)
    key = jax.random.key(1)
    state, m = compile_fast(make_train(config), key)(key)
    m = jax.tree.map(np.asarray, m)
    rows_run = m["valid"]  # the generations and the final evaluation
    assert (m["nonfinite"][rows_run] == 0).all() and np.isfinite(m["eval_return"][rows_run]).all()
    valid = m["valid"] & ~m["final_eval"]  # the generations
    # Reused individuals are neither counted nor stored; the noisy episodes are both.
    simulated = config.pop_size - m["num_reused"][valid]
    noisy = config.num_learners if config.action_noise else 0
    steps = np.diff(np.concatenate([[0], m["env_steps"][valid]]))
    np.testing.assert_array_equal(steps, (simulated + noisy) * config.episode_length)
    assert m["num_reused"][valid].sum() > 0
    if config.uses_critic:
        assert int(state.replay.size) == int(state.total_steps)
    learners = config.num_learners if config.uses_critic else 0
    # The elite is always simulated again; the learners are never reused.
    assert (m["num_reused"][valid] <= config.pop_size - learners - 1).all()
