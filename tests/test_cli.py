"""`python -m experiments.run / .evaluate / .plot` on the toy environments.

One training subprocess (the program test_resume.py trains too, so the shared compilation cache
serves whichever comes second) and one for a bad value; everything else runs in-process.
"""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import pytest
import yaml
from conftest import CLI_TINY_ARGS, SESSION_CACHE, compose

from cemrl_jax import Config

# Keep in step with test_resume.py: same program, one compilation for the session.
TINY_ARGS = CLI_TINY_ARGS
TOTAL_STEPS = 3000


def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "experiments.run", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=900,
    )


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(run dir, finished process) of one CLI run."""
    run_dir = tmp_path_factory.mktemp("cli") / "run"
    result = run_cli(*TINY_ARGS, SESSION_CACHE, f"hydra.run.dir={run_dir}", cwd=run_dir.parent)
    assert result.returncode == 0, result.stderr
    return run_dir, result


def test_a_run_leaves_its_config_metrics_checkpoints_policy_and_logs(run):
    run_dir, result = run
    assert "Traceback" not in result.stderr
    assert "compiled in" in result.stderr and "done:" in result.stderr

    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    config = Config.from_dict(saved["config"])
    assert (config.env, config.algo, config.actor_hidden) == ("toy_terminating", "cem_td3", (16,))
    assert saved["runner"]["num_seeds"] == 2

    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert list(rows[0])[:6] == [
        "seed",
        "generation",
        "env_steps",
        "eval_env_steps",
        "wall_time",
        "eval_return",
    ]
    for column in ("fitness_mean", "fitness_max", "critic_loss", "actor_loss", "var_mean", "damp"):
        assert column in rows[0]
    info = json.loads((run_dir / "policy" / "policy.json").read_text())
    for i, seed in enumerate(("0", "1")):
        mine = [r for r in rows if r["seed"] == seed and r["final_eval"] == "0"]
        steps = [int(r["env_steps"]) for r in mine]
        assert [int(r["generation"]) for r in mine] == list(range(1, len(mine) + 1))
        assert steps == sorted(steps) and steps[-1] >= TOTAL_STEPS > steps[-2]  # own crossing
        # The seed's last row: the final mean's evaluation, uncounted, at the final step count;
        # its return is the one policy.json reports for the saved policy (that mean).
        final = [r for r in rows if r["seed"] == seed][-1]
        assert final["final_eval"] == "1" and int(final["generation"]) == len(mine)
        assert int(final["env_steps"]) == int(final["eval_env_steps"]) == steps[-1]
        assert final["fitness_mean"] == "nan" and final["nonfinite"] == "0"
        assert float(final["eval_return"]) == pytest.approx(info["mean_actor_return"][i])

    from cemrl_jax.checkpoint import Checkpointer

    ck = Checkpointer(run_dir / "checkpoints")
    generations = ck.all()
    ck.close()
    last = max(int(r["generation"]) for r in rows)
    assert generations[-1] == last and len(generations) <= 3  # keep_checkpoints=3
    info = json.loads((run_dir / "policy" / "policy.json").read_text())
    assert info["final"] and info["seeds"] == [0, 1] and info["obs_size"] == 2
    assert (run_dir / "policy" / "seed1.msgpack").is_file()
    assert list((run_dir / "tb" / "seed0").glob("events.out.tfevents.*"))
    assert (run_dir / ".hydra" / "overrides.yaml").is_file() and (run_dir / "run.log").is_file()


def test_evaluate_prints_returns_and_writes_a_replay(run, tmp_path, capsys):
    from experiments import evaluate

    run_dir, _ = run
    evaluate.main([str(run_dir), "--episodes", "3", "--seed", "1", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "episode 2: return" in out and "seed 1" in out
    assert (tmp_path / "replay.png").stat().st_size > 0
    assert len(json.loads((tmp_path / "returns.json").read_text())["returns"]) == 3


def test_evaluate_rejects_an_environment_of_other_sizes(run, tmp_path, capsys):
    """A policy for 3 observations (its policy.json says so) cannot act in the 2-d toy task."""
    from experiments import evaluate

    run_dir, _ = run
    shutil.copytree(run_dir / "policy", tmp_path / "policy")
    info = json.loads((tmp_path / "policy" / "policy.json").read_text())
    (tmp_path / "policy" / "policy.json").write_text(json.dumps({**info, "obs_size": 3}))
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main([str(tmp_path), "--env", "toy", "--no-replay"])
    assert exit_info.value.code == 2
    assert "obs_size=3, action_size=2; this environment has obs_size=2" in capsys.readouterr().err


def test_plot_draws_one_png_per_environment(run, tmp_path, capsys):
    from experiments import plot

    run_dir, _ = run
    plot.main([str(run_dir.parent), "--out", str(tmp_path)])
    assert (tmp_path / "toy_terminating.png").stat().st_size > 0
    assert "1 curve(s), 2 seed(s)" in capsys.readouterr().out


def test_a_wrong_type_fails_in_one_line_without_traceback(tmp_path):
    result = run_cli("env=toy", "pop_size=abc", f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1] == (
        "error: pop_size='abc' must be of type int, got str"
    )
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) <= 2
    assert not (tmp_path / "run" / "checkpoints").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["total_step=100"], "error: unknown key 'total_step' (did you mean 'total_steps'?)"),
        (["env=antt"], "error: env='antt' is unknown (did you mean 'ant'?); choose one of: ant,"),
        (["algo=td4"], "error: algo='td4'"),
        (["-m", "env=toy,hoper"], "error: env='hoper' is unknown (did you mean 'hopper'?)"),
    ],
)
def test_a_bad_key_or_preset_fails_in_one_line(args, message, capsys):
    from experiments import run as cli

    with pytest.raises(SystemExit) as exit_info:
        cli.main(args)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and err.count("\n") == 1


def test_every_config_field_and_runner_option_is_a_key():
    import dataclasses

    from experiments.driver import RunOptions
    from experiments.run import CONF_DIR, KNOWN_KEYS

    runner_yaml = yaml.safe_load((CONF_DIR / "config.yaml").read_text())
    for field in dataclasses.fields(RunOptions):  # config.yaml documents the runner's defaults
        assert runner_yaml[field.name] == field.default
    assert {f.name for f in dataclasses.fields(Config)} <= set(KNOWN_KEYS)


def test_build_reads_floats_as_integers_and_resume_keeps_the_saved_config(tmp_path):
    from experiments.checkpoints import write_run_config
    from experiments.driver import RunOptions
    from experiments.run import build, deterministic_requested

    config, options, resume = build({"env": "toy", "total_steps": 2e4, "num_seeds": 3}, [])
    assert config.total_steps == 20_000 and options.num_seeds == 3 and resume is None
    saved = Config(env="toy", total_steps=500, episode_length=50, actor_hidden=(8,))
    write_run_config(tmp_path, saved, RunOptions(deterministic=True))
    values = {"env": "ant", "total_steps": 900, "actor_hidden": [400, 300], "resume": str(tmp_path)}
    config, options, _ = build(values, ["resume", "total_steps"])
    assert (config.env, config.total_steps, config.actor_hidden) == ("toy", 900, (8,))
    assert options.deterministic and deterministic_requested([f"resume={tmp_path}"])
    assert deterministic_requested(["deterministic=true"]) and not deterministic_requested([])


def test_a_nonfinite_generation_stops_without_saving_it(tmp_path, monkeypatch, caplog):
    """NaN from generation 5 on: exit 3, the message names it, checkpoints stop at 4."""
    from cemrl_jax import guards
    from experiments import driver, runner

    real_make_trainer = runner.make_trainer
    bit = 1 << guards.QUANTITIES.index("fitness")

    def poisoned(config):
        trainer = real_make_trainer(config)

        def step(state):
            state, metrics = trainer.step(state)
            bad = jnp.where(state.generation >= 5, bit, 0).astype(jnp.int32)
            return state, {**metrics, "nonfinite": metrics.get("nonfinite", 0) | bad}

        return trainer._replace(step=step)

    monkeypatch.setattr(runner, "make_trainer", poisoned)
    config = Config(
        env="toy",
        algo="cem",
        episode_length=10,
        actor_hidden=(8,),
        pop_size=4,
        num_learners=0,
        num_elites=2,
        num_eval_episodes=1,
        total_steps=400,
    )
    options = driver.RunOptions(checkpoint_every=2, tensorboard=False, compile_cache=None)
    with caplog.at_level("INFO"):
        assert runner.run(config, options, tmp_path / "run") == runner.EXIT_NONFINITE
    assert "non-finite values at generation 5: fitness" in caplog.text
    assert "the last good checkpoint is generation 4" in caplog.text
    from cemrl_jax.checkpoint import Checkpointer

    ck = Checkpointer(tmp_path / "run" / "checkpoints")
    assert ck.all() == [2, 4]
    ck.close()
    assert json.loads((tmp_path / "run" / "policy" / "policy.json").read_text())["generation"] == 4


def test_wandb_logs_one_step_per_generation_when_enabled(tmp_path, monkeypatch):
    """W&B is imported only when enabled; a fake module records what the logger sends."""
    import types

    from cemrl_jax.logger import MetricsLogger

    calls = []
    fake = types.SimpleNamespace(
        util=types.SimpleNamespace(generate_id=lambda: "abc123"),
        init=lambda **kwargs: calls.append(("init", kwargs)) or fake_run,
    )
    fake_run = types.SimpleNamespace(
        log=lambda values: calls.append(("log", values)), finish=lambda: calls.append("finish")
    )
    monkeypatch.setitem(sys.modules, "wandb", fake)
    logger = MetricsLogger(
        tmp_path,
        [0, 1],
        ["seed", "generation", "env_steps", "eval_return"],
        tensorboard=False,
        wandb={"project": "p"},
    )
    logger.log(
        [
            {"seed": 0, "generation": 1, "env_steps": 80, "eval_return": 1.5},
            {"seed": 1, "generation": 1, "env_steps": 70, "eval_return": 2.5},
        ]
    )
    logger.close()
    assert calls[0] == (
        "init",
        {"id": "abc123", "resume": "allow", "dir": str(tmp_path), "project": "p"},
    )
    assert calls[1] == (
        "log",
        {
            "seed0/generation": 1.0,
            "seed0/env_steps": 80.0,
            "seed0/eval_return": 1.5,
            "seed1/generation": 1.0,
            "seed1/env_steps": 70.0,
            "seed1/eval_return": 2.5,
        },
    )
    assert calls[2] == "finish" and (tmp_path / "wandb_id.txt").read_text() == "abc123\n"
    assert (tmp_path / "metrics.csv").read_text().splitlines()[1] == "0,1,80,1.5"


def test_a_run_says_it_is_compiling_before_it_compiles(run):
    _, result = run
    lines = result.stderr.splitlines()
    compiling = next(
        i for i, line in enumerate(lines) if line.startswith("compiling the training step ...")
    )
    compiled = next(i for i, line in enumerate(lines) if line.startswith("compiled in"))
    assert compiling < compiled


def test_evaluate_names_a_toy_task_s_physics_and_refuses_bad_arguments(run, tmp_path, capsys):
    from experiments import evaluate

    run_dir, _ = run
    evaluate.main([str(run_dir), "--episodes", "1", "--no-replay"])
    out = capsys.readouterr().out
    assert "on toy_terminating (pure JAX)" in out and "(mjx)" not in out
    for args, message in [
        (["--episode-length", "0"], "error: --episode-length=0 must be >= 1"),
        (
            ["--out", str(run_dir / "config.yaml")],
            f"error: cannot write the evaluation into {run_dir / 'config.yaml'}: it is a file",
        ),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            evaluate.main([str(run_dir), "--no-replay", *args])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith(message) and err.count("\n") == 1, err


def test_pop_size_alone_sets_half_as_many_elites_from_the_command_line():
    assert compose("env=toy", "pop_size=20").num_elites == 10
    assert compose("env=toy", "pop_size=20", "num_elites=4").num_elites == 4
    assert compose("env=toy").num_elites == 5


# Khadka & Tumer's run_erl.py, Parameters: (elite_fraction, synch_period, num_evals) per task.
RUN_ERL = {
    "hopper": (0.3, 1, 5),
    "ant": (0.3, 1, 1),
    "walker2d": (0.2, 10, 3),
    "reacher": (0.2, 10, 5),
    "halfcheetah": (0.1, 10, 1),
    "swimmer": (0.1, 10, 1),
}


@pytest.mark.parametrize("env", sorted(RUN_ERL))
def test_erl_takes_the_authors_settings_for_each_environment(env):
    config = compose(f"env={env}", "algo=erl")
    got = (config.erl_elite_fraction, config.erl_sync_period, config.erl_num_evals)
    assert got == RUN_ERL[env]
    assert (config.actor_hidden, config.actor_lr, config.batch_size) == ((128, 128), 5e-5, 128)


def test_erl_environment_settings_leave_other_algorithms_and_overrides_alone():
    assert compose("env=hopper", "algo=erl", "erl_num_evals=2").erl_num_evals == 2
    other = compose("env=hopper", "algo=cem_td3")
    assert (other.erl_elite_fraction, other.erl_sync_period, other.erl_num_evals) == (0.1, 10, 1)
