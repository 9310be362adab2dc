"""MJX's line search as an early-exit while loop (`linesearch="early_exit"`): the states of MJX's
own scan (`linesearch="scan"`), bit for bit, with fewer line-search bodies under `vmap`;
`linesearch="auto"` (the default) picks the one measured faster."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco.mjx._src import solver

from cemrl_jax.config import Config
from cemrl_jax.envs import (
    EarlyExitLinesearchPipeline,
    _early_exit_linesearch,
    _while_loop_early_exit,
    early_exit_is_faster,
    make_env,
)

# MJX's own loop, as imported (cemrl_jax.envs later puts a dispatcher in its place).
MJX_SCAN = solver._while_loop_scan
assert MJX_SCAN is not _while_loop_early_exit


def _newton_sqrt(target, max_iter):
    """(value, iterations, done) of Newton's method for sqrt(target), stopped at a tolerance:
    each element of a batch converges after its own number of iterations."""

    def cond(state):
        x, _ = state
        return jnp.abs(x * x - target) > 1e-3 * target

    def body(state):
        x, n = state
        return 0.5 * (x + target / x), n + 1

    return cond, body, (jnp.asarray(target), jnp.asarray(0))


@pytest.mark.parametrize("max_iter", [1, 3, 50])
def test_the_early_exit_loop_returns_mjx_s_scan_values_batched_and_not(max_iter):
    targets = jnp.asarray([1.0, 2.0, 10.0, 1e4, 1e8, 0.25])

    def run(loop, target):
        cond, body, init = _newton_sqrt(target, max_iter)
        return loop(cond, body, init, max_iter)

    want = jax.jit(jax.vmap(lambda t: run(MJX_SCAN, t)))(targets)
    got = jax.jit(jax.vmap(lambda t: run(_while_loop_early_exit, t)))(targets)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    iterations = np.asarray(want[1])
    assert iterations.max() <= max_iter
    if max_iter == 50:  # the elements stop at different iterations, none at the limit
        assert len(set(iterations.tolist())) > 2 and iterations.max() < max_iter
    else:  # some stop at the limit, as MJX's scan does
        assert (iterations == max_iter).any()
    for target, iters in zip(targets, iterations, strict=True):  # unbatched: the same stop
        assert int(jax.jit(lambda t: run(_while_loop_early_exit, t))(target)[1]) == iters


def _bodies_run(loop, max_iter=50):
    """How many loop bodies a vmapped batch of 3 counters (stopping at 3) computes, per world."""
    calls = []

    def body(x):
        jax.debug.callback(lambda _: calls.append(1), x)
        return x + 1

    values = jax.jit(jax.vmap(lambda x0: loop(lambda x: x < 3, body, x0, max_iter)))(
        jnp.asarray([0, 1, 2])
    )
    np.testing.assert_array_equal(values, [3, 3, 3])
    return len(calls) // 3


def test_the_batched_loop_stops_when_no_world_is_still_searching():
    assert _bodies_run(MJX_SCAN) == 50  # every world computes every body
    assert _bodies_run(_while_loop_early_exit) == 3  # until the last world stops


def test_the_swap_reaches_only_this_thread_s_traces_inside_it():
    def bodies_in_mjx_solver():
        return _bodies_run(lambda *args: solver._while_loop_scan(*args))

    assert bodies_in_mjx_solver() == 50
    with _early_exit_linesearch():
        assert bodies_in_mjx_solver() == 3
        with ThreadPoolExecutor(1) as other:  # another thread tracing meanwhile: MJX's scan
            assert other.submit(bodies_in_mjx_solver).result() == 50
        with _early_exit_linesearch():  # nested: still on, and still on after
            assert bodies_in_mjx_solver() == 3
        assert bodies_in_mjx_solver() == 3
    assert bodies_in_mjx_solver() == 50


@pytest.mark.slow
def test_hopper_steps_bit_for_bit_as_with_mjx_s_line_search():
    """Hopper (50 line-search iterations), 2 seeds x 3 worlds vmapped as in training, 30 steps
    of random actions: every step's observation, reward, done and velocities equal to the last
    bit, and only early_exit's step traces the early-exit loop."""
    envs = {ls: make_env("hopper", "mjx", linesearch=ls) for ls in ("scan", "early_exit")}

    def trajectory(env):
        keys = jax.random.split(jax.random.key(1), (2, 3))  # [seeds, worlds]
        actions = jax.random.uniform(jax.random.key(2), (30, 2, 3, env.action_size), minval=-1)
        batched = jax.vmap(jax.vmap(env.step))

        def step(states, action):
            states = batched(states, action)
            return states, (states.obs, states.reward, states.done, states.pipeline_state.qvel)

        def run(keys):
            return jax.lax.scan(step, jax.vmap(jax.vmap(env.reset))(keys), actions)[1]

        return jax.jit(run)(keys)

    want, got = trajectory(envs["scan"]), trajectory(envs["early_exit"])
    for name, g, w in zip(("obs", "reward", "done", "qvel"), got, want, strict=True):
        np.testing.assert_array_equal(g, w, err_msg=name)
    assert np.asarray(want[2]).any() and not np.asarray(want[2]).all()  # some worlds fell

    def step_jaxpr(env):
        state = jax.eval_shape(env.reset, jax.random.key(0))
        return str(jax.make_jaxpr(env.step)(state, jnp.zeros(env.action_size)))

    ls_iterations = int(envs["scan"].sys.opt.ls_iterations)
    assert ls_iterations == 50  # hopper's XML
    assert f"length={ls_iterations}" in step_jaxpr(envs["scan"])
    assert f"length={ls_iterations}" not in step_jaxpr(envs["early_exit"])
    assert f"length={ls_iterations}" in step_jaxpr(envs["scan"])  # after it, as before


def test_auto_picks_early_exit_where_it_measured_faster():
    assert not early_exit_is_faster(4) and not early_exit_is_faster(10)
    assert early_exit_is_faster(50)
    assert Config().linesearch == "auto"

    def pipeline(linesearch, ls_iterations=0):
        return make_env("hopper", "mjx", 0, ls_iterations, linesearch=linesearch)._pipeline

    assert isinstance(pipeline("early_exit", 10), EarlyExitLinesearchPipeline)
    assert not isinstance(pipeline("scan"), EarlyExitLinesearchPipeline)  # Brax's own module
    assert isinstance(pipeline("auto"), EarlyExitLinesearchPipeline)  # hopper's XML: 50
    assert not isinstance(pipeline("auto", 10), EarlyExitLinesearchPipeline)


def test_an_unknown_linesearch_is_refused_before_anything_is_built():
    with pytest.raises(ValueError, match="linesearch='fast' is unknown"):
        Config(linesearch="fast")
    with pytest.raises(ValueError, match="linesearch='fast' is unknown"):
        make_env("toy", linesearch="fast")
