"""Shared fixtures: tiny configurations on the pure-JAX toy environments.

XLA's CPU backend spends most of a test's time compiling. Unless XLA_FLAGS already chooses an
optimisation level, the suite compiles with `--xla_backend_optimization_level=1`, about twice as
fast to compile as the default and still quick to run, and with the options in `_CPU_COMPILE_FLAGS`
where this jaxlib knows them; every comparison a test makes is between computations compiled
under the same flags. One persistent compilation cache serves the whole
session (JAX_COMPILATION_CACHE_DIR, unless it is set already), so that a program that several
tests build compiles once.

Two test-only toy environments are registered next to `toy`, `toy_terminating` and `toy_nan`:
`toy_first_step` (every episode ends at its first step), `toy_edge` (about 30% of episodes end
at their first step, none lasts more than EDGE_MAX_STEPS steps) and `toy_fixed_start`.
"""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

_OPT_FLAG = "--xla_backend_optimization_level"
# XLA's CPU options that cut its compile time further (a toy training step's by about a third,
# this 2-core VM): elemental emitters instead of the fusion emitters, and copy insertion without
# its region analysis. Both change only how XLA builds the program, but with the elemental
# emitters an expression XLA copies into two fusions may round differently in each: a test that
# wants two outputs to hold the same bits takes them from one computed array.
_CPU_COMPILE_FLAGS = (
    "--xla_cpu_use_fusion_emitters=false",
    "--xla_cpu_copy_insertion_use_region_analysis=false",
)


def _xla_accepts(flags: str) -> bool:
    """Whether this jaxlib starts with `flags` (XLA aborts the process on an unknown flag)."""
    probe = [sys.executable, "-c", "import jax; jax.devices()"]
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    return subprocess.run(probe, env=env, capture_output=True, timeout=120).returncode == 0


if _OPT_FLAG not in os.environ.get("XLA_FLAGS", ""):  # must precede the first JAX computation
    _flags = f"{os.environ.get('XLA_FLAGS', '')} {_OPT_FLAG}=1".strip()
    if not any(f.split("=")[0] in _flags for f in _CPU_COMPILE_FLAGS):
        fast = " ".join((_flags, *_CPU_COMPILE_FLAGS))
        _flags = fast if _xla_accepts(fast) else _flags
    os.environ["XLA_FLAGS"] = _flags

# One persistent compilation cache for the whole session: made here in the process that starts
# the session, before pytest-xdist starts its workers, so they and every process a test starts
# inherit it. Most tests train the same few tiny configurations, so a program compiled once
# serves them all (a run whose `compile_cache` names a directory uses that one instead).
_CACHE_VAR = "JAX_COMPILATION_CACHE_DIR"
_OWN_CACHE = None
if _CACHE_VAR not in os.environ:
    _OWN_CACHE = os.environ[_CACHE_VAR] = tempfile.mkdtemp(prefix="cemrl-test-xla-")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import yaml  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

from cemrl_jax import Config, make_trainer  # noqa: E402
from cemrl_jax.checkpoint import Checkpointer  # noqa: E402
from cemrl_jax.envs import TOY_ENVS, TOY_RADIUS, PointEnv  # noqa: E402
from cemrl_jax.replay import Transition  # noqa: E402
from cemrl_jax.rollout import physics_overflow  # noqa: E402

settings.register_profile(
    "cemrl",
    deadline=None,  # the first example of a test compiles
    max_examples=40,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "cemrl"))

TINY = dict(
    env="toy",
    episode_length=10,
    total_steps=1_000,
    start_steps=100,
    actor_hidden=(16,),
    critic_hidden=(32, 32),
    batch_size=16,
    buffer_size=1_000,
    num_eval_episodes=2,
    eval_every=0,  # evaluate every generation (test_algos.py checks the default schedule)
    loop_unroll=1,  # compiles faster; test_unroll.py checks that unrolling changes nothing
)

# The same kind of tiny run from the command line (tests of experiments.run and of resume=).
# A command-line run's own compile cache off: the session's (JAX_COMPILATION_CACHE_DIR, above)
# serves it, shared by every worker and process of the session.
SESSION_CACHE = "compile_cache=null"

CLI_TINY_ARGS = [
    "env=toy_terminating",
    "episode_length=20",
    "actor_hidden=[16]",
    "critic_hidden=[32,32]",
    "pop_size=4",
    "num_learners=2",
    "num_elites=2",
    "batch_size=16",
    "buffer_size=2000",
    "start_steps=40",
    "num_eval_episodes=2",
    "num_seeds=2",
    "total_steps=3000",
    "checkpoint_every=5",
    "loop_unroll=1",
]


# Per program, for the heavier ones (compiler_options): XLA's cheapest CPU pipeline, about half
# their compile time.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def compile_fast(fn, *args):
    """`jax.jit(fn)` compiled for `args` with FAST_COMPILE; call the result with `args`."""
    return jax.jit(fn).lower(*args).compile(compiler_options=FAST_COMPILE)


def tiny_config(**overrides) -> Config:
    """A reference-shaped (pop 10, 5 learners, 5 elites) but tiny Config on the `toy` env."""
    return Config(**{**TINY, **overrides})


def compose(*overrides: str) -> Config:
    """The Config `python -m experiments.run <overrides>` would train (Hydra's compose API)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from omegaconf import OmegaConf

    from experiments import run as cli

    cli._register_hydra()
    with initialize_config_dir(config_dir=str(cli.CONF_DIR), version_base="1.3"):
        cfg = hydra_compose(config_name="config", overrides=list(overrides))
    return cli.build(OmegaConf.to_container(cfg, resolve=True), list(overrides))[0]


def pytest_collection_modifyitems(items):
    """With -n (`--dist loadgroup`): a module's tests that share a module-scoped fixture run on
    one worker, which builds the fixture once (else each worker that draws one of them builds it
    again). xdist hands out the groups first (the most tests first), then the single tests."""
    for item in items:
        fixtures = getattr(item, "_fixtureinfo", None)
        defs = fixtures.name2fixturedefs.values() if fixtures else ()
        module_scoped = any(d[-1].scope == "module" for d in defs)
        if module_scoped and item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))


def pytest_sessionfinish(session):
    if _OWN_CACHE:  # the process that made the session's cache (not an xdist worker)
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


@pytest.fixture(scope="session")
def make_config():
    """The `tiny_config` helper, as a fixture."""
    return tiny_config


# --- test-only toy environments -------------------------------------------------------------------

EDGE_FIRST_STEP_X = 0.4  # an episode that starts with x[0] > this ends at its first step
EDGE_MAX_STEPS = 6  # ... and none lasts longer (a true termination, done=1)
EDGE_RADIUS = TOY_RADIUS  # ... nor leaves this radius


class EdgeEnv(PointEnv):
    """`toy_terminating` whose episodes often end at the first step and never last long."""

    def __init__(self):
        super().__init__(terminate_radius=EDGE_RADIUS)

    def step(self, state, action):
        new = super().step(state, action)
        first = (state.info["t"] == 0) & (state.obs[0] > EDGE_FIRST_STEP_X)
        done = (new.done > 0) | first | (new.info["t"] >= EDGE_MAX_STEPS)
        return new.replace(done=done.astype(jnp.float32))


def edge_done_rule(obs0: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """The done flags EdgeEnv gives one episode's rows, from its first obs and its next_obs."""
    t = np.arange(1, len(next_obs) + 1)
    first = (t == 1) & (obs0[0] > EDGE_FIRST_STEP_X)
    far = np.linalg.norm(next_obs, axis=-1) > EDGE_RADIUS
    return (first | far | (t >= EDGE_MAX_STEPS)).astype(np.float32)


class FixedStartEnv(PointEnv):
    """`toy` from one start point: a deterministic policy has a deterministic return."""

    def reset(self, rng):
        state = super().reset(rng)
        return state.replace(obs=jnp.array([0.6, -0.8]))


TOY_ENVS.setdefault("toy_first_step", lambda: PointEnv(terminate_radius=0.0))
TOY_ENVS.setdefault("toy_fixed_start", FixedStartEnv)
TOY_ENVS.setdefault("toy_edge", EdgeEnv)

# Episodes of varying length that all end early, and a buffer size no length pattern divides.
EDGE_CONFIG = tiny_config(env="toy_edge", total_steps=613, start_steps=150, buffer_size=97)


@pytest.fixture(scope="session")
def edge_trainer():
    """(trainer, jitted init, jitted step, traces) for EDGE_CONFIG; `traces` counts tracings."""
    trainer = make_trainer(EDGE_CONFIG)
    traces = []

    def step(state):
        traces.append(1)  # runs only while tracing
        return trainer.step(state)

    return trainer, jax.jit(trainer.init), jax.jit(step), traces


# --- independent checks of what a generation stored ----------------------------------------------


def point_env_step(obs: np.ndarray, action: np.ndarray):
    """NumPy `PointEnv.step` dynamics: (next_obs, reward) of a batch of rows."""
    next_obs = np.clip(obs + 0.1 * np.clip(action, -1.0, 1.0), -2.0, 2.0)
    return next_obs, 1.0 - np.linalg.norm(next_obs, axis=-1)


def buffer_rows(buffer, start: int, count: int) -> dict[str, np.ndarray]:
    """`count` rows of the circular buffer from slot `start` on (wrapping), as NumPy."""
    capacity = buffer.data.reward.shape[0]
    assert count <= capacity
    idx = (start + np.arange(count)) % capacity
    return {k: np.asarray(getattr(buffer.data, k))[idx] for k in Transition.__dataclass_fields__}


def split_episodes(rows: dict[str, np.ndarray], episode_length: int) -> list[slice]:
    """Cuts one generation's stored rows (individual after individual) into episodes.

    An episode ends at its first done=1 row or after `episode_length` rows; within an episode each
    row's next_obs is the next row's obs.
    """
    episodes, start, num = [], 0, len(rows["reward"])
    while start < num:
        end = start + 1
        while end - start < episode_length and rows["done"][end - 1] == 0 and end < num:
            end += 1
        assert rows["done"][end - 1] == 1 or end - start == episode_length, "a cut episode"
        np.testing.assert_array_equal(
            rows["next_obs"][start : end - 1], rows["obs"][start + 1 : end]
        )
        episodes.append(slice(start, end))
        start = end
    return episodes


def check_generation(config, metrics, rows, done_rule) -> list[slice]:
    """Asserts that `rows` are exactly the population's episodes that `metrics` describe.

    `done_rule(obs0, next_obs)` gives the done flags of one episode's rows.
    """
    episodes = split_episodes(rows, config.episode_length)
    assert len(episodes) == config.pop_size  # one episode per individual, none lost
    next_obs, reward = point_env_step(rows["obs"], rows["action"])
    np.testing.assert_allclose(rows["next_obs"], next_obs, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(rows["reward"], reward, rtol=1e-5, atol=1e-5)
    for e in episodes:  # true terminations, exactly where the env ends an episode
        np.testing.assert_array_equal(
            rows["done"][e], done_rule(rows["obs"][e][0], rows["next_obs"][e])
        )
    returns = np.array([rows["reward"][e].sum() for e in episodes])
    num_learners = config.num_learners if config.uses_critic else 0
    close = dict(rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(float(metrics["fitness_mean"]), returns.mean(), **close)
    np.testing.assert_allclose(float(metrics["fitness_max"]), returns.max(), **close)
    if num_learners:
        learners = returns[:num_learners].mean()
        np.testing.assert_allclose(float(metrics["fitness_learners"]), learners, **close)
    return episodes


# tests/test_solver_loops.py and tests/test_warp.py step the same hopper of MJX's JAX physics
# (`step_trajectory(make_env("hopper", "mjx"))`, its XML's solver through the early-exit line
# search): in one xdist group they run on one worker, one after the other, so the session's
# compile cache compiles that program once.
HOPPER_GROUP = pytest.mark.xdist_group("hopper")


def step_trajectory(env, steps=30, seeds=2, worlds=3):
    """`seeds` x `worlds` vmapped as in training, `steps` steps of random actions: every step's
    observation, reward, done, velocities and physics overflow, each [steps, seeds, worlds, ...]."""
    keys = jax.random.split(jax.random.key(1), (seeds, worlds))
    actions = jax.random.uniform(
        jax.random.key(2), (steps, seeds, worlds, env.action_size), minval=-1
    )
    batched = jax.vmap(jax.vmap(env.step))

    def step(states, action):
        states = batched(states, action)
        qd = getattr(states.pipeline_state, "qvel", None)
        if qd is None:  # the generalized backend's name
            qd = states.pipeline_state.qd
        overflow = jax.vmap(jax.vmap(physics_overflow))(states)
        return states, (states.obs, states.reward, states.done, qd, overflow)

    def run(keys):
        return jax.lax.scan(step, jax.vmap(jax.vmap(env.reset))(keys), actions)[1]

    return jax.jit(run)(keys)


# --- what a run directory holds (tests of the runner) ---------------------------------------------


def metrics_without_wall_time(run_dir: Path) -> list[list[str]]:
    """metrics.csv's header and rows, less the one column that differs between equal runs."""
    rows = list(csv.reader((Path(run_dir) / "metrics.csv").open()))
    wall = rows[0].index("wall_time")
    return [r[:wall] + r[wall + 1 :] for r in rows]


def abstract_state(run_dir: Path):
    """The shape of the state of the run in `run_dir`, every seed, from its config.yaml."""
    saved = yaml.safe_load((Path(run_dir) / "config.yaml").read_text())
    trainer = make_trainer(Config.from_dict(saved["config"]))
    seeds = range(saved["runner"]["seed"], saved["runner"]["seed"] + saved["runner"]["num_seeds"])
    keys = jax.vmap(jax.random.key)(jnp.asarray(list(seeds), dtype=jnp.uint32))
    return jax.eval_shape(jax.vmap(trainer.init), keys)


def final_checkpoint(run_dir: Path):
    """The latest checkpoint of the run in `run_dir`."""
    ck = Checkpointer(Path(run_dir) / "checkpoints")
    try:
        return ck.restore(abstract_state(run_dir))
    finally:
        ck.close()


def host_leaves(tree) -> list[np.ndarray]:
    """The leaves of `tree` as NumPy arrays (PRNG keys as their key data)."""

    def host(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return [host(x) for x in jax.tree.leaves(tree)]


def assert_same_tree(a, b) -> None:
    """`a` and `b` have the same structure and bit for bit the same leaves."""
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(host_leaves(a), host_leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
