"""Episode edge cases: first-step terminations, a whole population ending early, a buffer size
that no episode length divides. Counted steps and buffer contents must stay exact."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from conftest import (
    EDGE_CONFIG,
    EDGE_MAX_STEPS,
    buffer_rows,
    check_generation,
    edge_done_rule,
    tiny_config,
)

from cemrl_jax import make_train

NUM_GENERATIONS = 14  # ~40 steps each: crosses start_steps=150 and wraps the 97-slot buffer


@pytest.fixture(scope="module")
def edge_generations(edge_trainer):
    """[(state before, state after, metrics)] for NUM_GENERATIONS steps of EDGE_CONFIG."""
    _, init, step, _ = edge_trainer
    state = init(jax.random.key(3))
    history = []
    for _ in range(NUM_GENERATIONS):
        new_state, metrics = step(state)
        history.append((state, new_state, jax.tree.map(np.asarray, metrics)))
        state = new_state
    return history


def test_every_generation_stores_exactly_its_episodes(edge_generations):
    config = EDGE_CONFIG
    lengths = []
    for before, after, metrics in edge_generations:
        counted = int(after.total_steps) - int(before.total_steps)
        assert int(metrics["env_steps"]) == int(after.total_steps)
        start = int(before.replay.insert_pos)
        assert int(after.replay.insert_pos) == (start + counted) % config.buffer_size
        rows = buffer_rows(after.replay, start, counted)
        episodes = check_generation(config, metrics, rows, edge_done_rule)
        lengths += [e.stop - e.start for e in episodes]
        assert sum(e.stop - e.start for e in episodes) == counted  # counted = sum of lengths
    lengths = np.asarray(lengths)
    assert EDGE_MAX_STEPS < config.episode_length
    assert np.all(lengths <= EDGE_MAX_STEPS)  # every population ends early, every generation
    assert np.mean(lengths == 1) > 0.1  # many episodes end at their first step


def test_buffer_holds_the_last_transitions_across_wraps(edge_generations):
    config = EDGE_CONFIG
    log = []  # every stored transition, in order, read right after its generation
    for before, after, _ in edge_generations:
        counted = int(after.total_steps) - int(before.total_steps)
        log.append(buffer_rows(after.replay, int(before.replay.insert_pos), counted))
    final = edge_generations[-1][1]
    total = int(final.total_steps)
    capacity = config.buffer_size
    assert total > 3 * capacity  # wrapped several times
    assert total % capacity != 0
    assert int(final.replay.size) == capacity
    assert int(final.replay.insert_pos) == total % capacity
    # Slot s holds transition number n with n % capacity == s, for the last `capacity` ones.
    newest = {k: np.concatenate([rows[k] for rows in log])[-capacity:] for k in log[0]}
    slots = (np.arange(total - capacity, total)) % capacity
    for name, values in newest.items():
        np.testing.assert_array_equal(np.asarray(getattr(final.replay.data, name))[slots], values)


def test_learning_starts_strictly_after_start_steps(edge_generations):
    for before, _, metrics in edge_generations:
        steps_before = int(before.total_steps)
        expected = int(before.actor_steps) if steps_before > EDGE_CONFIG.start_steps else 0
        assert int(metrics["actor_steps"]) == expected
    assert any(int(m["actor_steps"]) > 0 for _, _, m in edge_generations)


def test_every_episode_ending_at_its_first_step():
    """The worst case of generation_bound: pop_size counted steps per generation."""
    config = tiny_config(
        env="toy_first_step", algo="cem", num_learners=0, total_steps=45, episode_length=4
    )
    assert config.generation_bound == 6
    state, metrics = jax.jit(make_train(config))(jax.random.key(0))
    metrics = jax.tree.map(np.asarray, metrics)
    np.testing.assert_array_equal(metrics["valid"], [True] * 6 + [False])  # + final evaluation
    np.testing.assert_array_equal(metrics["final_eval"], [False] * 5 + [True, False])
    np.testing.assert_array_equal(metrics["env_steps"][:5], [10, 20, 30, 40, 50])
    assert int(state.total_steps) == 50 and int(state.generation) == 5
