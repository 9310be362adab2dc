"""The CEM family's evaluation schedule (`eval_every`, the reference's "once 5000 steps have
passed since the last evaluation"): it changes what is logged and how long the play batch runs,
never the training.

CEM-TD3 on `toy_edge` (episodes of 1 to 6 steps; the batch stops at its longest episode),
once evaluating every generation (`eval_every=0`) and once on a schedule: every leaf of the
training state and every training column of every row is bit for bit the same; the scheduled
run's evaluations are the every-generation run's at the same generations, carried between.
"""

from __future__ import annotations

import jax
import numpy as np
from conftest import TINY, assert_same_tree

from cemrl_jax import Config, make_train

# A population of 2 and 8 evaluation episodes: in some generations both individuals end at
# their first step while an evaluation episode would have lasted longer.
BASE = {**TINY, "env": "toy_edge", "algo": "cem_td3", "total_steps": 400, "start_steps": 40,
        "pop_size": 2, "num_learners": 1, "num_elites": 1, "num_eval_episodes": 8}
EVAL_EVERY = 20  # ~3 generations of ~8 counted steps
SEEDS = 2
EVAL_COLUMNS = ("eval_env_steps", "eval_return", "eval_return_std", "evaluated", "play_steps")
EVAL_STATE = ("eval_returns", "eval_steps", "next_eval")


def train(eval_every: int):
    config = Config(**{**BASE, "eval_every": eval_every})
    keys = jax.random.split(jax.random.key(3), SEEDS)
    state, metrics = jax.jit(jax.vmap(make_train(config)))(keys)
    return state, jax.device_get(metrics)


def test_the_schedule_changes_the_log_and_the_batch_length_not_the_training():
    every_state, every = train(0)
    state, scheduled = train(EVAL_EVERY)
    training = {k: getattr(state, k) for k in state.__dataclass_fields__ if k not in EVAL_STATE}
    assert_same_tree(training, {k: getattr(every_state, k) for k in training})
    assert set(scheduled) == set(every)
    for name in set(every) - set(EVAL_COLUMNS):
        np.testing.assert_array_equal(scheduled[name], every[name], err_msg=name)

    for seed in range(SEEDS):
        rows = every["valid"][seed] & ~every["final_eval"][seed]
        a = {k: scheduled[k][seed][rows] for k in EVAL_COLUMNS + ("env_steps",)}
        b = {k: every[k][seed][rows] for k in EVAL_COLUMNS}
        before = np.concatenate([[0], a["env_steps"][:-1]])  # counted steps before each row
        assert b["evaluated"].all() and (b["eval_env_steps"] == before).all()
        # The reference's rule, row by row: due once EVAL_EVERY steps passed since the last.
        latest, due = 0, []
        for steps in before:
            due.append(steps >= latest + EVAL_EVERY or steps == 0)
            latest = steps if due[-1] else latest
        due = np.array(due)
        np.testing.assert_array_equal(a["evaluated"], due)
        assert 2 < due.sum() < len(due) - 2
        # An evaluation is the every-generation run's of that generation, then carried over.
        last = np.maximum.accumulate(np.where(due, np.arange(len(due)), 0))
        for name in ("eval_env_steps", "eval_return", "eval_return_std"):
            np.testing.assert_array_equal(a[name], b[name][last], err_msg=name)
        # Without its evaluation episodes the batch stops at the population's longest episode.
        np.testing.assert_array_equal(a["play_steps"][due], b["play_steps"][due])
        assert (a["play_steps"] <= b["play_steps"]).all()
        assert (a["play_steps"] < b["play_steps"]).any()
    # The final evaluation (the last row) is the same in both.
    for name in ("eval_return", "eval_return_std", "eval_env_steps"):
        final = every["final_eval"]
        np.testing.assert_array_equal(scheduled[name][final], every[name][final], err_msg=name)
