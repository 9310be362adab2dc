"""The runner's programs against `make_train`: the driver (one call a generation, two seeds
vmapped) and the final evaluation's program of its own (called after the call in which a seed
reached the budget) give every seed the rows and the final state that `jax.vmap(make_train)`
gives it, bit for bit on the CPU.

TD3 on `toy_edge` (episodes of 1 to 6 steps): the two seeds reach the budget in different calls,
so one seed's final evaluation runs while the other still trains, and must leave it untouched.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from conftest import TINY, assert_same_tree

from cemrl_jax import Config, make_train, make_trainer
from experiments.driver import RunOptions, make_driver, make_final_evaluation, row_shapes

CONFIG = Config(**{**TINY, "env": "toy_edge", "algo": "td3", "total_steps": 240,
                   "start_steps": 40, "eval_every": 50})
SEEDS = 2


def drive(config: Config):
    """The runner's loop without the runner: per seed, its rows (generation-major, the final row
    last) as {column: [rows]}, and the final state."""
    trainer = make_trainer(config)
    state = jax.jit(jax.vmap(trainer.init))(jax.random.split(jax.random.key(0), SEEDS))
    step = make_driver(RunOptions(num_seeds=SEEDS), trainer)
    evaluation = None
    budget = jnp.int32(config.total_steps)
    rows: list[list[dict]] = [[] for _ in range(SEEDS)]
    finals = 0
    while finals < SEEDS:
        state, metrics, progress = step(state, budget)
        if evaluation is None:
            evaluation = make_final_evaluation(trainer, row_shapes(metrics))
        calls = [jax.device_get(metrics)]
        crossed = int(np.asarray(progress["crossed"]).sum())
        if crossed:
            state, final = evaluation((state, progress["crossed"]))  # both donated
            calls.append(jax.device_get(final))
            finals += crossed
        for out in calls:
            for seed in range(SEEDS):
                if out["active"][seed, 0]:
                    rows[seed].append({k: v[seed, 0] for k, v in out.items() if k != "active"})
    return rows, state


def test_the_driver_and_the_final_evaluation_give_make_train_s_rows_and_state():
    rows, state = drive(CONFIG)
    keys = jax.random.split(jax.random.key(0), SEEDS)
    ref_state, ref = jax.jit(jax.vmap(make_train(CONFIG)))(keys)
    ref = jax.device_get(ref)
    generations = [len(r) - 1 for r in rows]
    assert generations[0] != generations[1]  # the seeds' final evaluations in different calls
    for seed in range(SEEDS):
        valid = ref["valid"][seed]
        assert valid.sum() == len(rows[seed]) and rows[seed][-1]["final_eval"]
        assert not any(r["final_eval"] for r in rows[seed][:-1])
        for name in rows[seed][0]:
            mine = np.array([r[name] for r in rows[seed]])
            np.testing.assert_array_equal(mine, ref[name][seed][valid], err_msg=name)
    assert_same_tree(state, ref_state)
