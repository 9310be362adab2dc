"""Resume: a run stopped by SIGTERM, then killed by SIGKILL, then resumed ends bit for bit where an
uninterrupted run ends (CPU). The CLI runs as a subprocess; every subprocess here (and in
test_cli.py) trains the same program, so with the shared compilation cache only the first compiles.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    CLI_TINY_ARGS,
    SESSION_CACHE,
    assert_same_tree,
    final_checkpoint,
    metrics_without_wall_time,
)

from cemrl_jax import Config
from cemrl_jax.checkpoint import Checkpointer

# Two vmapped seeds on the terminating toy task: episodes end early, so the seeds cross the budget
# at different generations and the runner must freeze the first one while the other finishes.
TINY_ARGS = CLI_TINY_ARGS
TIMEOUT = 900


def cli_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "experiments.run", *args]


def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        cli_command(*args), cwd=cwd, capture_output=True, text=True, timeout=TIMEOUT
    )


def csv_rows(run_dir: Path) -> int:
    try:
        return max(0, len((run_dir / "metrics.csv").read_text().splitlines()) - 1)
    except FileNotFoundError:
        return 0


def wait_for_rows(run_dir: Path, rows: int, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + TIMEOUT
    while csv_rows(run_dir) < rows:
        if proc.poll() is not None:
            pytest.fail(
                f"the run ended (status {proc.returncode}) before {rows} rows: {proc.stderr.read()}"
            )
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"no {rows} rows in {run_dir}/metrics.csv after {TIMEOUT} s")
        time.sleep(0.02)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """An uninterrupted run."""
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    result = run_cli(
        *TINY_ARGS,
        SESSION_CACHE,
        f"hydra.run.dir={run_dir}",
        cwd=run_dir.parent,
    )
    assert result.returncode == 0, result.stderr
    return run_dir


def test_sigterm_then_sigkill_then_resume_ends_like_an_uninterrupted_run(tmp_path, reference):
    run_dir = tmp_path / "run"
    cache = SESSION_CACHE

    # 1. SIGTERM mid-run: a checkpoint at the generation it stopped at, a clean exit.
    proc = subprocess.Popen(
        cli_command(*TINY_ARGS, cache, f"hydra.run.dir={run_dir}"),
        cwd=tmp_path,
        stderr=subprocess.PIPE,
        text=True,
    )
    wait_for_rows(run_dir, 12, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=TIMEOUT)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "checkpoint saved" in err and "Traceback" not in err
    ck = Checkpointer(run_dir / "checkpoints")
    stopped = ck.latest()
    ck.close()
    assert stopped is not None and stopped >= 6  # 12 rows = 6 generations of 2 seeds
    assert f"stopped at generation {stopped}" in err

    # 2. Resume, checkpointing every generation, and SIGKILL it mid-run (likely mid-write).
    proc = subprocess.Popen(
        cli_command(f"resume={run_dir}", "checkpoint_every=1"),
        cwd=tmp_path,
        stderr=subprocess.PIPE,
        text=True,
    )
    wait_for_rows(run_dir, 2 * stopped + 16, proc)
    proc.kill()
    proc.communicate(timeout=TIMEOUT)
    ck = Checkpointer(run_dir / "checkpoints")  # opening it removes any half-written checkpoint
    killed_at = ck.latest()
    ck.close()
    assert killed_at > stopped

    # 3. Resume to the end: the same rows, policies and final state as the uninterrupted run.
    result = run_cli(f"resume={run_dir}", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert f"resuming {run_dir} at generation {killed_at}" in result.stderr
    assert metrics_without_wall_time(run_dir) == metrics_without_wall_time(reference)
    for seed in (0, 1):
        name = f"policy/seed{seed}.msgpack"
        assert (run_dir / name).read_bytes() == (reference / name).read_bytes()
    ours, theirs = final_checkpoint(run_dir), final_checkpoint(reference)
    assert ours.generation == theirs.generation
    assert_same_tree(ours.state, theirs.state)
    for column, values in theirs.arrays.items():
        if column != "wall_time":
            np.testing.assert_array_equal(ours.arrays[column], values)


def test_resume_with_other_shapes_fails_before_compiling(reference):
    from experiments.run import build
    from experiments.runner import Runner

    values = {"resume": str(reference), "buffer_size": 4000}
    config, options, resume = build(values, ["resume", "buffer_size"])
    assert config.buffer_size == 4000 and config.env == "toy_terminating"
    with pytest.raises(
        ValueError,
        match=r"changed: buffer_size 2000 -> 4000.*"
        r"replay\.data\.obs: checkpoint has float32\[2, 2000, 2\]",
    ):
        Runner(config, options, Path(resume), resume=True)
    with pytest.raises(ValueError, match="env cannot change"):
        build({"resume": str(reference), "env": "ant"}, ["resume", "env"])


def test_resuming_a_complete_run_does_nothing(tmp_path, reference, caplog):
    from experiments.checkpoints import read_run_config
    from experiments.driver import RunOptions
    from experiments.runner import run

    run_dir = tmp_path / "done"
    shutil.copytree(reference, run_dir)
    saved = read_run_config(run_dir)
    options = RunOptions(**{**saved["runner"], "compile_cache": None})
    before = sorted(os.listdir(run_dir / "checkpoints"))
    with caplog.at_level("INFO"):
        assert run(Config.from_dict(saved["config"]), options, run_dir, resume=True) == 0
    assert "is complete" in caplog.text and "compiled" not in caplog.text
    assert sorted(os.listdir(run_dir / "checkpoints")) == before


# --- a damaged newest checkpoint ------------------------------------------------------------------


def _truncate_an_array_file(generation_dir: Path) -> Path:
    files = [p for p in (generation_dir / "arrays").rglob("*") if p.is_file() and "/d/" in str(p)]
    biggest = max(files, key=lambda p: p.stat().st_size)
    with biggest.open("r+b") as f:
        f.truncate(biggest.stat().st_size // 2)
    return generation_dir / "arrays"


def _empty_the_array_index(generation_dir: Path) -> Path:
    (generation_dir / "arrays" / "_METADATA").write_text("")
    return generation_dir / "arrays" / "_METADATA"


def _cut_the_metadata(generation_dir: Path) -> Path:
    path = generation_dir / "meta" / "metadata"
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    return path


@pytest.mark.parametrize(
    "damage", [_truncate_an_array_file, _empty_the_array_index, _cut_the_metadata]
)
def test_a_damaged_newest_checkpoint_is_skipped_and_the_run_ends_like_an_uninterrupted_one(
    tmp_path, reference, damage
):
    run_dir = tmp_path / "run"
    shutil.copytree(reference, run_dir)
    ck = Checkpointer(run_dir / "checkpoints")
    newest, previous = ck.all()[-1], ck.all()[-2]
    ck.close()
    damaged = damage(run_dir / "checkpoints" / str(newest))

    result = run_cli(f"resume={run_dir}", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert f"warning: skipping checkpoint {newest}: {damaged}: " in result.stderr
    assert "cannot resume with this config" not in result.stderr
    assert "Traceback" not in result.stderr and "Event loop is closed" not in result.stderr
    assert f"resuming {run_dir} at generation {previous}" in result.stderr
    assert (run_dir / "damaged_checkpoints" / str(newest)).is_dir()  # kept, out of the way
    assert metrics_without_wall_time(run_dir) == metrics_without_wall_time(reference)
    for seed in (0, 1):
        name = f"policy/seed{seed}.msgpack"
        assert (run_dir / name).read_bytes() == (reference / name).read_bytes()
    ours, theirs = final_checkpoint(run_dir), final_checkpoint(reference)
    assert ours.generation == theirs.generation == newest
    assert_same_tree(ours.state, theirs.state)


def test_resume_refuses_a_population_change_naming_the_key(reference):
    from experiments.run import build
    from experiments.runner import Runner

    config, options, resume = build(
        {"resume": str(reference), "pop_size": 20}, ["resume", "pop_size"]
    )
    assert config.pop_size == 20
    with pytest.raises(ValueError, match=r"cannot change pop_size 4 -> 20"):
        Runner(config, options, Path(resume), resume=True)


def test_resume_with_another_hydra_run_dir_is_refused(tmp_path, reference, capsys):
    from experiments import run as cli

    with pytest.raises(SystemExit) as exit_info:
        cli.main([f"resume={reference}", f"hydra.run.dir={tmp_path / 'elsewhere'}"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: resume={reference} continues that run in its own directory")
    assert err.count("\n") == 1 and not (tmp_path / "elsewhere").exists()
