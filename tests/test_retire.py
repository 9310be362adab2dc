"""Retiring finished seeds: a seed that reached total_steps leaves the vmapped batch, and the run's
metrics, checkpoint and policy are those of a run that kept every seed in the batch to the end,
and a run resumed after a retirement retires again before compiling and ends bit for bit the same.

TD3 on `toy_edge` (episodes of 1 to 6 steps, one episode a generation): the two seeds cross the
budget generations apart. `retire_saving=0` lets any gap retire a seed; the rule itself is checked
on its own numbers.
"""

from __future__ import annotations

import json
import logging
import re
import shutil

import numpy as np
import pytest
from conftest import (
    TINY,
    assert_same_tree,
    final_checkpoint,
    host_leaves,
    metrics_without_wall_time,
)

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
RESUME_FROM = 2  # generations after the retirement: the resumed run starts from that checkpoint


class LogText(logging.Handler):
    def __init__(self):
        super().__init__(logging.INFO)
        self.lines = []

    def emit(self, record):
        self.lines.append(record.getMessage())


def train(run_dir, retire, resume=False, lag=0):
    """Runs CONFIG (2 seeds, a checkpoint every call, all kept); returns the log text."""
    from experiments import driver, runner

    options = driver.RunOptions(
        num_seeds=2,
        checkpoint_every=1,
        keep_checkpoints=1000,
        async_checkpoint=False,
        tensorboard=False,
        compile_cache=None,
        retire_seeds=retire,
        retire_saving=0,
        retire_lag=lag,
    )
    handler, root = LogText(), logging.getLogger()
    root.addHandler(handler)
    level = root.level
    root.setLevel(logging.INFO)
    try:
        assert runner.run(CONFIG, options, run_dir, resume=resume) == runner.EXIT_OK
    finally:
        root.removeHandler(handler)
        root.setLevel(level)
    return "\n".join(handler.lines)


@pytest.fixture(scope="module")
def kept(tmp_path_factory):
    """The run dir of CONFIG with every seed in the batch to the end (retire_seeds=false)."""
    run_dir = tmp_path_factory.mktemp("kept") / "kept"
    assert "compiling for" not in train(run_dir, retire=False)
    return run_dir


@pytest.fixture(scope="module")
def retired(tmp_path_factory):
    """(run dir, log, the seed that finished first, the other, the generation it retired at)."""
    run_dir = tmp_path_factory.mktemp("retire") / "retired"
    log = train(run_dir, retire=True)
    leaving = r"seed (\d) reached 240 steps \([\d,]+ to go for the others\)"
    match = re.search(leaving + r": compiling for seed (\d) alone", log)
    assert match, log
    first, last = match.groups()
    header, *rows = metrics_without_wall_time(run_dir)
    retired_at = max(int(r[header.index("generation")]) for r in rows if r[0] == first)
    return run_dir, log, first, last, retired_at


def test_a_retired_seed_changes_nothing_but_the_batch(retired, kept):
    """Until the retirement both runs are the same program: bit for bit the same rows. After it,
    the last seed runs in a batch of one, which rounds differently in the last bit (XLA's CPU
    kernels depend on the batch size), so its rows and state agree to float32 rounding; the
    retired seed's state is restored exactly, in its place."""
    run_dir, _, done_first, last, retired_at = retired

    header, *rows = metrics_without_wall_time(run_dir)
    header_kept, *rows_kept = metrics_without_wall_time(kept)
    assert header == header_kept and len(rows) == len(rows_kept)
    generation = header.index("generation")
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

    a, b = host_leaves(final_checkpoint(run_dir).state), host_leaves(final_checkpoint(kept).state)
    first, other = int(done_first), int(last)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x[first], y[first])
        np.testing.assert_allclose(x[other], y[other], rtol=1e-3, atol=1e-5)
    policy = json.loads((run_dir / "policy" / "policy.json").read_text())
    assert policy["final"] and min(policy["total_steps"]) >= 240


def test_a_resumed_run_retires_before_compiling_and_ends_bit_for_bit(tmp_path, retired):
    """Resumed from a checkpoint written after the retirement (every seed in it), the run
    compiles for the last seed alone and ends exactly where the uninterrupted run ended."""
    run_dir, _, _, last, retired_at = retired
    copy = tmp_path / "resumed"
    shutil.copytree(run_dir, copy)
    ck = Checkpointer(copy / "checkpoints")
    steps = ck.all()
    ck.close()
    start = retired_at + RESUME_FROM
    assert start in steps and start < steps[-1]
    for step in steps:
        if step > start:
            shutil.rmtree(copy / "checkpoints" / str(step))
    log = train(copy, retire=True, resume=True)
    assert f"resuming {copy} at generation {start}" in log
    assert re.search(rf"compiling for seed {last} alone", log), log
    assert metrics_without_wall_time(copy) == metrics_without_wall_time(run_dir)
    assert_same_tree(final_checkpoint(copy).state, final_checkpoint(run_dir).state)


def test_a_retirement_must_save_more_than_its_compile_costs():
    """The rule on the numbers of CEM's hopper run (10 seeds, 1M steps), where a compile cost ~36
    seed-generations: with one seed done at generation 138 and the slowest at 780,906 steps (~5.7k a
    generation), it has ~38.7 generations to go: 38.7 seed-generations saved, no compile. With two
    done at generation 142 and the slowest at 810,288, 2 x 33.2: they leave."""
    from experiments import driver

    one_done = driver.seed_generations_saved(780_906, 1, 138, 1_000_000)
    assert one_done == pytest.approx(219_094 / (780_906 / 138))
    saving = driver.RunOptions().retire_saving
    assert one_done < saving
    two_done = driver.seed_generations_saved(810_288, 2, 142, 1_000_000)
    assert two_done == pytest.approx(2 * 189_712 / (810_288 / 142))
    assert two_done > saving
    # generation 0 or a seed with no steps yet: one step a generation, never a division by 0
    assert driver.seed_generations_saved(0, 1, 0, 100) == pytest.approx(100.0)

    batch = driver.SeedBatch([0, 1, 2, 3])
    batch.state = {"x": np.arange(4.0)}
    steps = np.array([1_000_000, 760_000, 800_000, 900_000])
    # the slowest at 760k after 10 generations (76k a generation): ~3.2 to go: stays
    assert not batch.retire_finished(steps, 1_000_000, 10, saving)
    assert batch.active == [0, 1, 2, 3]
    # after 200 generations (3.8k a generation): ~63 to go, less 20 generations riding along
    # while the smaller batch compiles beside (retire_lag): ~43 saved, it stays; at once it leaves
    assert batch.finished_to_retire(steps, 1_000_000, 200, saving, lag=20) == ([], 0.0)
    finished, saved = batch.finished_to_retire(steps, 1_000_000, 200, saving, lag=10)
    assert finished == [0] and saved == pytest.approx(240_000 / 3_800 - 10)
    assert batch.retire_finished(steps, 1_000_000, 200, saving)
    assert batch.active == [1, 2, 3] and batch.retired[0]["x"] == 0.0
    np.testing.assert_array_equal(batch.state["x"], [1.0, 2.0, 3.0])


def test_finished_seeds_wait_for_one_about_to_finish_and_leave_together():
    """CEM's walker2d run (10 seeds, 1M steps) on its logged steps: seeds finish in a cluster
    while the last ones are far behind. Retiring each as it finished cost 8 compiles (~115 s
    each on 2 CPU cores); waiting for the next finisher, where its generations to go cost the
    finished seeds less than a compile, makes it 2 (7 seeds at generation 185, 1 at 193)."""
    from experiments import driver

    saving = driver.RunOptions().retire_saving
    # Generation 184: six seeds done; seed 1 at 994,425 (~5.4k a generation) has ~1.0 to go:
    # 6 x 1.0 seed-generations of riding along beat a compile, and the slowest (468,162: ~209
    # to go) is far enough behind seed 1 that seed 1 would leave alone later: wait.
    running = [657_774, 994_425, 468_162, 941_296]
    assert driver.generations_to_go(994_425, 184, 1_000_000) == pytest.approx(
        5_575 / (994_425 / 184))
    assert driver.seed_generations_saved(468_162, 6, 184, 1_000_000) > saving
    assert driver.worth_waiting(6, running, 184, 1_000_000, saving)
    # Generation 185: seven done; the nearest, seed 8 at 947,919, has ~10.2 to go: 7 x 10.2 > 50.
    assert not driver.worth_waiting(7, [663_894, 471_259, 947_919], 185, 1_000_000, saving)
    # Never wait for a seed that would not leave alone: the slowest is within `saving` of it.
    assert not driver.worth_waiting(1, [990_000, 985_000], 100, 1_000_000, saving)
    # retire_saving=0 never waits.
    assert not driver.worth_waiting(6, running, 184, 1_000_000, 0)

    batch = driver.SeedBatch([0, 1, 2, 3])
    batch.state = {"x": np.arange(4.0)}
    # seed 0 done, seed 1 ~1 generation from the end, seed 3 ~400 behind: seed 0 waits ...
    steps = np.array([1_000_000, 995_000, 800_000, 500_000])
    assert not batch.retire_finished(steps, 1_000_000, 200, saving)
    assert batch.active == [0, 1, 2, 3]
    # ... and leaves with seed 1 a generation later.
    steps = np.array([1_000_000, 1_000_010, 804_000, 502_500])
    assert batch.retire_finished(steps, 1_000_000, 201, saving)
    assert batch.active == [2, 3] and sorted(batch.retired) == [0, 1]
    np.testing.assert_array_equal(batch.state["x"], [2.0, 3.0])


def test_a_negative_retire_saving_is_refused():
    from experiments import driver

    with pytest.raises(ValueError, match=r"^retire_saving=-1 must be >= 0"):
        driver.RunOptions(retire_saving=-1)


LAG = 3  # generations the finished seed rides along while the last seed's program compiles


@pytest.fixture(scope="module")
def lagged(tmp_path_factory, retired):
    """(run dir, log) of CONFIG with `retire_lag=LAG`: the seed leaves LAG generations after the
    generation it retired at in `retired`."""
    run_dir = tmp_path_factory.mktemp("lagged") / "lagged"
    return run_dir, train(run_dir, retire=True, lag=LAG)


def test_a_lagged_retirement_compiles_beside_and_leaves_lag_generations_later(retired, lagged,
                                                                              kept):
    """With retire_lag the finished seed rides along LAG more generations while the last seed's
    program compiles beside the training: until then the rows are those of a run that kept both
    seeds, bit for bit; after it the last seed's agree to float32 rounding, and the finished
    seed's state is restored exactly."""
    _, _, done_first, last, retired_at = retired
    run_dir, log = lagged
    at = retired_at + LAG
    assert re.search(rf"compiling for seed {last} alone beside the training; they leave the batch "
                     rf"after generation {at}", log), log
    assert f"seed {done_first} left the batch after generation {at}" in log
    assert f"the program for seed {last}: compiled in" in log
    header, *rows = metrics_without_wall_time(run_dir)
    _, *rows_kept = metrics_without_wall_time(kept)
    generation = header.index("generation")
    assert len(rows) == len(rows_kept)
    alone = 0
    for row, row_kept in zip(rows, rows_kept, strict=True):
        if row[0] == done_first or int(row[generation]) <= at:
            assert row == row_kept
        else:
            alone += 1
            np.testing.assert_allclose(
                np.asarray(row, float), np.asarray(row_kept, float), rtol=1e-4, atol=1e-6
            )
    assert alone > 0  # the last seed trained alone after the switch
    a, b = host_leaves(final_checkpoint(run_dir).state), host_leaves(final_checkpoint(kept).state)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x[int(done_first)], y[int(done_first)])


def test_a_run_resumed_before_a_planned_retirement_retires_when_planned(tmp_path, retired, lagged):
    """Resumed from a checkpoint between the plan and the switch, the run keeps the plan (the
    checkpoint records it): the seed leaves after the same generation, and the run ends bit for
    bit where the uninterrupted one ended."""
    _, _, done_first, _, retired_at = retired
    run_dir, _ = lagged
    copy = tmp_path / "resumed"
    shutil.copytree(run_dir, copy)
    start = retired_at + 1
    ck = Checkpointer(copy / "checkpoints")
    steps = ck.all()
    ck.close()
    assert start in steps
    for step in steps:
        if step > start:
            shutil.rmtree(copy / "checkpoints" / str(step))
    log = train(copy, retire=True, resume=True, lag=LAG)
    assert f"resuming {copy} at generation {start}" in log
    assert f"seed {done_first} left the batch after generation {retired_at + LAG}" in log
    assert metrics_without_wall_time(copy) == metrics_without_wall_time(run_dir)
    assert_same_tree(final_checkpoint(copy).state, final_checkpoint(run_dir).state)


def test_with_chunks_the_lag_rounds_up_to_whole_calls():
    """Generations advance `chunk` at a time (a call), so a lag is kept in whole calls."""
    from experiments import driver

    assert driver.lag_generations(20, 1) == 20
    assert driver.lag_generations(1, 2) == 2
    assert driver.lag_generations(20, 8) == 24
    assert driver.lag_generations(0, 4) == 0
