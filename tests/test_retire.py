"""Retiring finished seeds: a seed that reached total_steps leaves the vmapped batch, and the run's
metrics, checkpoint and policy are those of a run that kept every seed in the batch to the end.

TD3 on `toy_edge` (episodes of 1 to 6 steps, one episode a generation): the two seeds cross the
budget generations apart. RETIRE_REMAINING is lowered to 0 so that any gap retires a seed.
"""

from __future__ import annotations

import csv
import json
import re

import jax
import numpy as np
from conftest import TINY

from cemrl_jax import Config
from cemrl_jax.checkpoint import Checkpointer

CONFIG = Config(
    **{
        **TINY,
        "env": "toy_edge",
        "algo": "td3",
        "total_steps": 240,
        "start_steps": 40,
        "eval_every": 50,
    }
)


def train(tmp_path, name, retire, monkeypatch, caplog):
    from experiments import runner

    monkeypatch.setattr(runner, "RETIRE_REMAINING", 0.0)
    options = runner.RunOptions(
        num_seeds=2,
        checkpoint_every=0,
        tensorboard=False,
        compile_cache=None,
        retire_seeds=retire,
    )
    caplog.clear()
    with caplog.at_level("INFO"):
        assert runner.run(CONFIG, options, tmp_path / name) == runner.EXIT_OK
    return tmp_path / name, caplog.text


def rows_without_wall_time(run_dir):
    rows = list(csv.reader((run_dir / "metrics.csv").open()))
    wall = rows[0].index("wall_time")
    return [r[:wall] + r[wall + 1 :] for r in rows]


def final_state(run_dir):
    from experiments import runner

    ck = Checkpointer(run_dir / "checkpoints")
    try:
        keys = jax.vmap(jax.random.key)(np.arange(2, dtype=np.uint32))
        trainer = runner.make_trainer(CONFIG)
        return ck.restore(jax.eval_shape(jax.vmap(trainer.init), keys)).state
    finally:
        ck.close()


def as_arrays(tree):
    def host(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return [host(x) for x in jax.tree.leaves(tree)]


def test_a_retired_seed_changes_nothing_but_the_batch(tmp_path, monkeypatch, caplog):
    """Until the retirement both runs are the same program: bit for bit the same rows. After it,
    the last seed runs in a batch of one, which rounds differently in the last bit (XLA's CPU
    kernels depend on the batch size), so its rows and state agree to float32 rounding; the
    retired seed's state is restored exactly, in its place."""
    retired, log = train(tmp_path, "retired", True, monkeypatch, caplog)
    match = re.search(r"seed (\d) reached 240 steps: compiling for seed (\d) alone", log)
    assert match, log
    done_first, last = match.groups()
    kept, log_kept = train(tmp_path, "kept", False, monkeypatch, caplog)
    assert "compiling for" not in log_kept

    header, *rows = rows_without_wall_time(retired)
    header_kept, *rows_kept = rows_without_wall_time(kept)
    assert header == header_kept and len(rows) == len(rows_kept)
    generation = header.index("generation")
    retired_at = max(int(r[generation]) for r in rows if r[0] == done_first)
    for row, row_kept in zip(rows, rows_kept, strict=True):
        if row[0] == done_first or int(row[generation]) <= retired_at:
            assert row == row_kept
        else:  # the last seed alone
            assert row[: generation + 1] == row_kept[: generation + 1]
            np.testing.assert_allclose(
                np.asarray(row, float), np.asarray(row_kept, float), rtol=1e-4, atol=1e-6
            )
    steps = header.index("env_steps")
    assert min(int(r[steps]) for r in rows if r[0] == last) < 240 <= int(rows[-1][steps])

    a, b = as_arrays(final_state(retired)), as_arrays(final_state(kept))
    first, other = int(done_first), int(last)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x[first], y[first])
        np.testing.assert_allclose(x[other], y[other], rtol=1e-3, atol=1e-5)
    policy = json.loads((retired / "policy" / "policy.json").read_text())
    assert policy["final"] and min(policy["total_steps"]) >= 240
