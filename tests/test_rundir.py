"""Run-directory safety: one process per directory, Ctrl-C twice, file-system failures.

The lock test drives the CLI as subprocesses on the toy task (the program test_resume.py and
test_cli.py train, so the shared compilation cache serves it); the Ctrl-C test runs a toy task
whose every reset sleeps on the host, so that a generation lasts seconds and "at once" can be told
from "after the generation"; the file-system tests run in-process and damage the directory between
two generations.
"""

from __future__ import annotations

import csv
import hashlib
import os
import re
import shutil
import signal
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import CLI_TINY_ARGS, SESSION_CACHE, tiny_config
from test_resume import cli_command, run_cli, wait_for_rows

from cemrl_jax.checkpoint import Checkpointer

REPO = Path(__file__).resolve().parents[1]
TIMEOUT = 900


def _env() -> dict[str, str]:
    return {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }


def test_a_second_process_is_refused_naming_the_holder_and_a_dead_holder_s_lock_is_taken_over(
    tmp_path,
):
    run_dir = tmp_path / "run"
    long_run = [a for a in CLI_TINY_ARGS if not a.startswith("total_steps=")]
    cache = SESSION_CACHE
    first = subprocess.Popen(
        cli_command(*long_run, "total_steps=2000000", cache, f"hydra.run.dir={run_dir}"),
        cwd=tmp_path,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_for_rows(run_dir, 16, first)  # 8 generations: checkpoint 5 is written
        assert (run_dir / ".lock").read_text().strip() == str(first.pid)
        for args in (
            [*CLI_TINY_ARGS, cache, f"hydra.run.dir={run_dir}"],  # a fresh run into it
            [f"resume={run_dir}"],  # a resume of it
        ):
            second = run_cli(*args, cwd=tmp_path)
            assert second.returncode == 2, second.stderr
            lines = second.stderr.strip().splitlines()
            assert len(lines) == 1, second.stderr
            assert lines[0].startswith(f"error: {run_dir} is in use by process {first.pid}")
        assert first.poll() is None  # the first one trains on, undisturbed
    finally:
        first.kill()
        first.communicate(timeout=TIMEOUT)
    assert (run_dir / ".lock").read_text().strip() == str(first.pid)  # killed: left behind
    resumed = run_cli(f"resume={run_dir}", "total_steps=3000", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert (
        f"{run_dir}: taking over the lock left by process {first.pid} (no longer running)"
        in resumed.stderr
    )
    assert (run_dir / ".lock").read_text() == ""  # a clean exit empties it


def test_the_lock_is_reentrant_in_one_process_and_released_by_close(tmp_path):
    from experiments import rundir

    first = rundir.acquire(tmp_path / "r")
    again = rundir.acquire(tmp_path / "r")
    assert again is first and (tmp_path / "r" / ".lock").read_text() == f"{os.getpid()}\n"
    again.release()
    probe = subprocess.run(  # another process sees it held until the last release
        [
            sys.executable,
            "-c",
            f"from experiments import rundir; rundir.acquire({str(tmp_path / 'r')!r})",
        ],
        capture_output=True,
        text=True,
        env=_env(),
    )
    assert probe.returncode == 1 and f"in use by process {os.getpid()}" in probe.stderr
    first.release()
    assert (tmp_path / "r" / ".lock").read_text() == ""


# --- Ctrl-C twice ---------------------------------------------------------------------------------

SLOW_RUN = textwrap.dedent(
    """
    import logging, signal, sys, time
    # Ctrl-C as at a terminal, even when the suite runs as a background job, whose processes
    # start with SIGINT ignored (the runner then stays deaf to it, as it should).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    import jax, jax.numpy as jnp
    from cemrl_jax import Config
    from cemrl_jax.envs import TOY_ENVS, PointEnv
    from experiments import driver, runner

    class SlowReset(PointEnv):
        # every batch of resets sleeps SLEEP s on the host: two batches per generation
        def reset(self, rng):
            state = super().reset(rng)
            obs = jax.pure_callback(
                lambda x: (time.sleep(SLEEP), x)[1],
                jax.ShapeDtypeStruct(state.obs.shape, state.obs.dtype),
                state.obs,
                vmap_method="broadcast_all",
            )
            return state.replace(obs=obs)

    TOY_ENVS["toy_slow"] = SlowReset
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    config = Config(**CONFIG)
    options = driver.RunOptions(checkpoint_every=1, tensorboard=False, compile_cache=None,
                                progress=False)
    sys.exit(runner.run(config, options, sys.argv[1]))
    """
)


def test_first_ctrl_c_says_how_long_the_generation_takes_the_second_stops_at_once(tmp_path):
    """The first signal stops after the generation in flight, the second at once; the first
    repeated within a fraction of a second is the same request (`timeout` signals the process
    and then its process group), not the second."""
    from experiments.interrupt import EXIT_ABORTED

    config = {**tiny_config(total_steps=100_000).to_dict(), "env": "toy_slow"}
    script = SLOW_RUN.replace("SLEEP", "1.5").replace("CONFIG", repr(config))
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-c", script, str(run_dir)],
        cwd=tmp_path,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    try:
        wait_for_rows(run_dir, 3, proc)  # three generations of ~3 s measured, checkpoints 1..3
        time.sleep(0.5)  # inside the fourth
        proc.send_signal(signal.SIGINT)
        time.sleep(0.02)  # a second delivery (signals sent closer together may merge into one)
        proc.send_signal(signal.SIGINT)  # the same request
        time.sleep(0.5)
        sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=TIMEOUT)
        took = time.monotonic() - sent
    finally:
        proc.kill()
    assert proc.returncode == EXIT_ABORTED, err
    assert took < 1.5, f"the second SIGINT took {took:.1f} s to end the process"  # < one reset
    assert "SIGINT again at once: the same request" in err, err
    first = next(line for line in err.splitlines() if line.startswith("SIGINT: stopping after"))
    match = re.search(
        r"the generation in flight started (\d+)s ago and generations take (\d+)s", first
    )
    assert match and "more" in first, first
    with (run_dir / "metrics.csv").open() as f:  # the generation times the rows tell
        walls = sorted({float(r["wall_time"]) for r in csv.DictReader(f)})
    measured = statistics.median(np.diff(walls))
    assert measured > 1.0 and abs(int(match.group(2)) - measured) <= 1.0, (first, measured)
    ck = Checkpointer(run_dir / "checkpoints")
    complete = ck.latest()
    ck.close()
    assert complete is not None and complete >= 3
    assert (
        f"SIGINT again: stopping at once (exit status {EXIT_ABORTED}); the generation in flight "
        f"is lost, the last complete checkpoint is generation {complete} in "
        f"{run_dir / 'checkpoints'}" in err
    ), err
    assert "Traceback" not in err


# --- file-system failures ---------------------------------------------------------------------


def _digest(directory: Path) -> dict[str, str]:
    return {
        str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(directory.rglob("*"))
        if p.is_file()
    }


def _run_with_damage(tmp_path, monkeypatch, caplog, damage):
    """A tiny run, checkpointing every 2 generations, whose directory `damage(run_dir)` breaks
    right after generation 3 is logged. Returns (status, run_dir, digest of checkpoint 2)."""
    from cemrl_jax.logger import MetricsLogger
    from experiments import driver, runner

    run_dir = tmp_path / "run"
    real_log, seen = MetricsLogger.log, {}

    def log(self, rows):
        real_log(self, rows)
        if any(int(r["generation"]) == 3 for r in rows):
            seen["checkpoint 2"] = _digest(run_dir / "checkpoints" / "2")
            damage(run_dir)

    monkeypatch.setattr(MetricsLogger, "log", log)
    config = tiny_config(algo="cem", num_learners=0, total_steps=800, num_eval_episodes=1)
    options = driver.RunOptions(
        checkpoint_every=2, tensorboard=False, compile_cache=None, async_checkpoint=False
    )
    with caplog.at_level("INFO"):
        status = runner.run(config, options, run_dir)
    return status, run_dir, seen["checkpoint 2"]


def _policy_becomes_a_file(run_dir: Path) -> None:
    shutil.rmtree(run_dir / "policy")
    (run_dir / "policy").write_text("not a folder")


def test_a_folder_replaced_by_a_file_mid_run_stops_in_one_line_keeping_the_checkpoints(
    tmp_path, monkeypatch, caplog
):
    from experiments.rundir import EXIT_IO

    status, run_dir, before = _run_with_damage(
        tmp_path, monkeypatch, caplog, _policy_becomes_a_file
    )
    assert status == EXIT_IO
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and "\n" not in errors[0], errors
    assert errors[0].startswith(f"error: cannot save the policy into {run_dir / 'policy'}: ")
    assert "the last complete checkpoint is generation 4" in errors[0]
    assert _digest(run_dir / "checkpoints" / "2") == before  # untouched
    assert "Traceback" not in caplog.text


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_run_dir_made_read_only_mid_run_stops_in_one_line_keeping_the_checkpoints(
    tmp_path, monkeypatch, caplog
):
    from experiments.rundir import EXIT_IO

    def read_only(run_dir):
        for path in [run_dir, *run_dir.rglob("*")]:
            if path.is_dir():
                path.chmod(0o555)

    try:
        status, run_dir, before = _run_with_damage(tmp_path, monkeypatch, caplog, read_only)
    finally:
        for path in [tmp_path, *tmp_path.rglob("*")]:
            if path.is_dir():
                path.chmod(0o755)
    assert status == EXIT_IO
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and "Permission denied" in errors[0], errors
    assert errors[0].startswith("error: cannot write checkpoint 4 into ")
    assert _digest(run_dir / "checkpoints" / "2") == before
