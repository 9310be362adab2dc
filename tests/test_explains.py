"""What a run, `evaluate` and `plot` say and refuse: useless options, sweeps checked whole, the
help, the ETA, the compile notice, library noise, a self-contained replay, plot's grouping."""

from __future__ import annotations

import csv
import dataclasses
import json
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml
from conftest import tiny_config

from cemrl_jax import Config

REPO = Path(__file__).resolve().parents[1]


# --- options that would do nothing ----------------------------------------------------------------


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(start_steps=1000, total_steps=1000), "start_steps=1,000 >= total_steps=1,000"),
        (dict(algo="td3", start_steps=5000, total_steps=1000), "start_steps=5,000 >= total_steps"),
        (dict(solver_iterations=5), "solver_iterations=5 does nothing for env=toy"),
        (dict(backend="generalized"), "backend=generalized does nothing for env=toy"),
        (dict(warp_graph_mode="none"), "warp_graph_mode=none does nothing for env=toy"),
        (dict(linesearch="scan"), "linesearch=scan does nothing for env=toy"),
        (
            dict(env="hopper", backend="generalized", linesearch="early_exit"),
            "linesearch=early_exit applies to backend=mjx physics=jax only",
        ),
        (
            dict(env="hopper", physics="warp", linesearch="scan"),
            "linesearch=scan applies to backend=mjx physics=jax only",
        ),
        (dict(env="hopper", pg_loop="scan"), "pg_loop=scan applies to backend=generalized"),
        (dict(pg_loop="early_exit"), "pg_loop=early_exit does nothing for env=toy"),
        (
            dict(env="hopper", warp_graph_mode="warp"),
            "warp_graph_mode=warp applies to physics=warp only (physics=jax)",
        ),
    ],
)
def test_options_that_would_do_nothing_are_refused_before_compiling(tmp_path, overrides, message):
    from experiments import driver, runner

    options = driver.RunOptions(tensorboard=False, compile_cache=None)
    with pytest.raises(ValueError, match=re.escape(message)):
        runner.run(tiny_config(**overrides), options, tmp_path / "run")
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_plain_cem_may_have_start_steps_beyond_its_budget():
    from experiments.checks import useless_options

    assert useless_options(tiny_config(algo="cem", num_learners=0, start_steps=5000)) == []


def test_a_sweep_checks_every_job_before_the_first_starts(tmp_path, capsys):
    from experiments import run as cli

    args = [
        "-m",
        "env=toy",
        "pop_size=10,abc",
        "total_steps=1000",
        "start_steps=100",
        "episode_length=10",
        "actor_hidden=[8]",
        "critic_hidden=[8]",
        "compile_cache=null",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
    ]
    with pytest.raises(SystemExit) as exit_info:
        cli.main(args)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: job 1 of the sweep (") and "pop_size=abc" in err
    assert "pop_size='abc' must be of type int" in err and err.count("\n") == 1
    assert not (tmp_path / "sweep").exists()  # no job started


# --- the help -------------------------------------------------------------------------------------


def test_help_gives_every_key_its_default_and_meaning(capsys):
    from experiments import run as cli
    from experiments.driver import RunOptions

    cli.main(["--help"])
    out = capsys.readouterr().out
    lines = {m.group(1): m for m in re.finditer(r"^  (\w+) +\((.*?)\) (\S.*)$", out, re.M)}
    for cls in (Config, RunOptions):
        for field in dataclasses.fields(cls):
            assert field.name in lines, f"--help does not list {field.name}"
    assert lines["total_steps"].group(2) == "1000000"
    assert "budget of counted env steps" in lines["total_steps"].group(3)
    assert lines["episode_length"].group(2) == "1000"  # ant's preset
    assert lines["keep_checkpoints"].group(2) == "3"
    # a key that an algorithm sets: the default algorithm's value, then the others' own
    assert lines["actor_hidden"].group(2) == "[400,300]; erl: [128,128]"
    assert lines["tau"].group(2) == "0.005; erl: 0.001"
    assert lines["wandb_entity"].group(2) == "null"
    assert "below" not in out and "Each key above" in out


# --- progress: an ETA from learning generations ---------------------------------------------------


def test_the_eta_waits_for_learning_and_then_uses_learning_generations(monkeypatch, caplog):
    from experiments import progress as progress_module

    now = [0.0]
    monkeypatch.setattr(progress_module.time, "monotonic", lambda: now[0])
    progress = progress_module.Progress(10_000, [0], enabled=True, every_s=0, start_steps=1000)
    with caplog.at_level("INFO"):
        for steps in range(100, 1101, 100):  # 0.01 s a generation before learning
            now[0] += 0.01
            progress.update([steps], steps // 100, 0.0, force=True)
        assert "ETA known once learning starts (after 1,000 steps)" in caplog.records[-2].message
        for steps in range(1200, 2101, 100):  # 10 s a generation once learning
            now[0] += 10.0
            progress.update([steps], steps // 100, 0.0, force=True)
    # (10,000 - 2,100) steps left at 100 steps per 10 s: 790 s. The overall rate would say ~785 s
    # only by luck of these numbers; before the fix it said 0-1 s at 1,100 steps.
    assert caplog.records[-1].message.endswith("ETA 13m10s"), caplog.records[-1].message


# --- library noise --------------------------------------------------------------------------------


def test_mjx_s_device_notice_is_kept_out_of_the_logs(caplog):
    import mujoco
    from mujoco import mjx

    from experiments.progress import quiet_libraries

    xml = '<mujoco><worldbody><body><freejoint/><geom size="0.1"/></body></worldbody></mujoco>'
    quiet_libraries()
    with caplog.at_level("INFO"):
        mjx.put_model(mujoco.MjModel.from_xml_string(xml))
    assert "Using JAX default device" not in caplog.text


def test_evaluate_keeps_brax_s_maintenance_warning_out(tmp_path):
    """A hopper-sized policy.json in an empty run: evaluate loads hopper and refuses the sizes."""
    (tmp_path / "policy").mkdir()
    info = {
        "env": "hopper",
        "backend": "mjx",
        "episode_length": 10,
        "obs_size": 99,
        "action_size": 3,
        "seeds": [0],
    }
    (tmp_path / "policy" / "policy.json").write_text(json.dumps(info))
    result = subprocess.run(
        [sys.executable, "-m", "experiments.evaluate", str(tmp_path), "--no-replay"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().splitlines() == [
        line for line in result.stderr.strip().splitlines() if line.startswith("error: ")
    ], result.stderr
    assert "not actively being maintained" not in result.stderr
    assert "this environment has obs_size=11" in result.stderr  # hopper was loaded


# --- a self-contained replay ----------------------------------------------------------------------


def test_the_brax_replay_page_needs_nothing_from_the_network():
    from brax.io import html

    from experiments.replay_html import self_contained

    page = self_contained(html.render_from_json('{"bodies": []}', 480, True, None))
    code = page.split("/*! Bundled license information")[0]  # license comments name URLs
    code = re.sub(r"http://www\.w3\.org/[\w/.]*", "", code)  # XML namespaces, never fetched
    code = re.sub(r"/\*!.*?\*/", "", code, flags=re.S)  # license headers
    url = re.search(r".{0,60}https?://.{0,40}", code)
    assert url is None, url.group(0)
    assert not re.search(r"""\b(src|href)\s*=\s*["']""", page)
    assert "importmap" not in page and "new BraxViewer.Viewer(domElement, system)" in page
    scripts = re.findall(r"<script>\n(.*?)\n</script>", page, re.S)
    assert len(scripts) == 2 and "pako" in scripts[0] and "BraxViewer" in scripts[1]
    node = shutil.which("node")
    if node is not None:  # both inlined scripts parse as JavaScript
        for script in scripts:
            check = subprocess.run(
                [node, "--check", "-"], input=script, text=True, capture_output=True
            )
            assert check.returncode == 0, check.stderr[:500]


def test_evaluate_writes_brax_replays_through_the_self_contained_page():
    import inspect

    from experiments import evaluate

    assert "self_contained(" in inspect.getsource(evaluate._render_brax)


# --- packaging and docs ---------------------------------------------------------------------------


def test_the_readme_s_install_commands_install_tensorboard_if_it_tells_to_run_it():
    readme = (REPO / "README.md").read_text()
    if "tensorboard --logdir" not in readme:
        return
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    installed = list(project["dependencies"])
    for extras in re.findall(r'pip install -e "\.\[([\w,]+)\]"', readme.split("\n## ")[0]):
        for extra in extras.split(","):
            installed += project["optional-dependencies"][extra]
    assert any(re.match(r"tensorboard\b(?!X)", d) for d in installed), installed


def test_plots_are_git_ignored():
    """`plots/` (experiments.plot's default output) is in .gitignore, read without git."""
    patterns = (REPO / ".gitignore").read_text().split()
    assert any(p.strip("/") == "plots" for p in patterns), patterns


# --- plot: comparable runs only -------------------------------------------------------------------


def _fake_run(
    path: Path, total_steps: int, seed: int, ends_at: int, drop: tuple = (), **overrides
) -> Path:
    """A run directory's config.yaml and metrics.csv; `drop`: keys its (older) config lacks."""
    config = tiny_config(total_steps=total_steps, **overrides)
    path.mkdir(parents=True)
    (path / "config.yaml").write_text(
        yaml.safe_dump(
            {
                "config": {
                    k: list(v) if isinstance(v, tuple) else v
                    for k, v in config.to_dict().items()
                    if k not in drop
                },
                "runner": {"seed": seed, "num_seeds": 1},
            }
        )
    )
    with (path / "metrics.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["seed", "generation", "env_steps", "eval_env_steps", "eval_return"])
        for i, steps in enumerate(range(100, ends_at + 1, 100)):
            writer.writerow([seed, i + 1, steps, steps - 100, steps / 1000])
    return path


def test_plot_groups_runs_by_their_config_and_says_where_it_cuts(tmp_path, capsys):
    from experiments import plot

    _fake_run(tmp_path / "long-seed0", 20_000, 0, 20_000)
    _fake_run(tmp_path / "long-seed1", 20_000, 1, 12_000)  # still going
    _fake_run(tmp_path / "stray-seed0", 1_500, 0, 1_500)  # another budget: its own curve
    plot.main([str(tmp_path), "--out", str(tmp_path / "plots")])
    out = capsys.readouterr().out
    assert "toy.png: 2 curve(s), 3 seed(s)" in out, out
    assert "cem_td3, total_steps=20000: 2 seeds from 2 runs" in out
    assert "cem_td3, total_steps=1500: 1 seed from 1 run" in out
    assert re.search(
        r"cut at 11,900 steps, where seed 1 of \S*long-seed1 ends: 1 longer seed\(s\) "
        r"reach up to 19,900 steps",
        out,
    ), out


def test_plot_labels_name_what_changes_results_not_how_it_was_computed(tmp_path, capsys):
    """A run from before `linesearch` (or `actor_step_impl`) existed and one with another solver
    loop are one curve (the same numbers); the curve with importance mixing is labelled by that
    alone."""
    from experiments import plot

    old_keys = ("linesearch", "warp_graph_mode", "actor_step_impl")
    _fake_run(tmp_path / "old", 2000, 0, 2000, drop=old_keys)
    _fake_run(tmp_path / "new", 2000, 1, 2000, linesearch="early_exit", pg_loop="scan")
    _fake_run(tmp_path / "im", 2000, 0, 2000, importance_mixing=True, linesearch="scan")
    plot.main([str(tmp_path), "--out", str(tmp_path / "plots")])
    out = capsys.readouterr().out
    assert "toy.png: 2 curve(s), 3 seed(s)" in out, out
    assert "cem_td3, importance_mixing=False: 2 seeds from 2 runs" in out, out
    assert "cem_td3, importance_mixing=True: 1 seed from 1 run" in out, out


def test_plot_refuses_an_unknown_by_key_and_an_out_that_is_a_file(tmp_path, capsys):
    from experiments import plot

    _fake_run(tmp_path / "r", 1000, 0, 1000)
    with pytest.raises(SystemExit) as exit_info:
        plot.main([str(tmp_path), "--by", "algo,pop_sise"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.startswith(
        "error: --by pop_sise: not a config key (did you mean 'pop_size'?)"
    )
    (tmp_path / "taken").write_text("")
    with pytest.raises(SystemExit) as exit_info:
        plot.main([str(tmp_path), "--out", str(tmp_path / "taken")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert (
        err == f"error: cannot write plots into {tmp_path / 'taken'}: it is a file, not a folder\n"
    )
