"""A new algorithm is one module that registers its spec: through make_train and the CLI alike.

`tests/plugins/random_search.py` registers a tiny algorithm from outside the package. The tests
check that the registry builds it, that its spec's defaults reach `Config`, that `make_train`
runs it to the budget with the framework's columns, and that the command line runs it with no
preset file and saves its policy as the spec says.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import TINY

from cemrl_jax import Config, algos, make_train
from experiments.checkpoints import read_run_config

PLUGINS = pathlib.Path(__file__).parent / "plugins"
sys.path.insert(0, str(PLUGINS))
import random_search  # noqa: E402  (registers random_search_test)

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _config(**overrides) -> Config:
    return Config(**{**TINY, "algo": random_search.NAME, "total_steps": 200, **overrides})


def test_the_registry_holds_the_builtins_and_the_plugin():
    assert {"cem_td3", "cem_ddpg", "cem", "td3", "multi_td3", "erl"} <= set(algos.names())
    assert algos.get(random_search.NAME) is random_search.SPEC
    with pytest.raises(ValueError, match="registered already"):
        algos.register(random_search.SPEC.__class__(**{**random_search.SPEC.__dict__}))
    with pytest.raises(ValueError, match="unknown; choose one of"):
        Config(algo="no_such_algorithm")


def test_the_specs_defaults_and_derived_values_reach_config():
    config = _config()
    assert config.pop_size == 6 and config.num_learners == 0  # the spec's defaults
    assert _config(pop_size=4).pop_size == 4  # the caller's value wins
    assert not config.uses_critic and config.episodes_per_generation == 6


def test_make_train_runs_the_plugin_to_the_budget():
    config = _config()
    state, metrics = jax.jit(make_train(config))(jax.random.key(0))
    valid = np.asarray(metrics["valid"])
    steps = np.asarray(metrics["env_steps"])[valid]
    assert int(state.total_steps) >= config.total_steps > steps[-2]  # the crossing one is last
    assert np.all(np.diff(steps) > 0)
    best = np.asarray(metrics["best_return"])[valid]
    assert np.all(np.diff(best) >= 0)  # the best-so-far never falls
    generations = np.asarray(metrics["generation"])[valid]
    np.testing.assert_array_equal(generations, np.arange(1, valid.sum() + 1))


def test_the_command_line_runs_a_registered_algorithm_without_a_preset(tmp_path):
    run_dir = tmp_path / "run"
    args = [
        f"algo={random_search.NAME}",
        "env=toy",
        "total_steps=120",
        "episode_length=10",
        "actor_hidden=[8]",
        "critic_hidden=[8]",
        "num_eval_episodes=2",
        "progress=false",
        "tensorboard=false",
        "compile_cache=null",
        f"hydra.run.dir={run_dir}",
    ]
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import random_search; "
        "from experiments.run import main; main(sys.argv[2:])"
    )
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    done = subprocess.run(
        [sys.executable, "-c", code, str(PLUGINS), *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    rows = (run_dir / "metrics.csv").read_text().splitlines()
    assert len(rows) >= 3 and "best_return" in rows[0]
    saved = Config.from_dict(read_run_config(run_dir)["config"])
    assert saved.algo == random_search.NAME and saved.pop_size == 6
    assert any((run_dir / "policy").iterdir())  # the spec's policy was saved


def test_the_memory_estimate_counts_each_algorithms_own_play_batch():
    """multi_td3 plays A exploration + A x num_eval evaluation episodes a round (55 for A = 5),
    not CEM-RL's pop_size + num_eval (20): the estimate follows the spec's play rows."""
    from cemrl_jax.memory import estimate_bytes

    obs, act = 27, 8
    cem = Config(env="toy")
    multi = Config(env="toy", algo="multi_td3")
    assert multi.spec.play_rows(multi) == 5 * (1 + 10) and cem.spec.play_rows(cem) == 20
    per_row = 4 * cem.episode_length * (2 * obs + act + 3) * 4  # trajectories, 4 copies
    actor = (obs * 400 + 400) + (400 * 300 + 300) + (300 * act + act)
    extra_rows = 55 - 20
    # The two differ by the trajectory rows and one actor copy per extra episode (and nothing
    # else: same buffer, same critic, same learners).
    want = extra_rows * (per_row + 4 * actor)
    assert estimate_bytes(multi, obs, act) - estimate_bytes(cem, obs, act) == want
