"""The solvers' loops as early-exit while loops (`cemrl_jax.solver_loops`): the values of MJX's
and jaxopt's masked scans, bit for bit, batched and not; the bodies a batch computes; the swap
seen only by its own thread's traces; Brax's hopper and swimmer stepped bit for bit; `auto`'s
rules."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import jaxopt
import numpy as np
import pytest
from conftest import HOPPER_GROUP, step_trajectory
from jaxopt._src import loop as jaxopt_loop
from mujoco.mjx._src import solver

from cemrl_jax import solver_loops
from cemrl_jax.config import Config
from cemrl_jax.envs import make_env
from cemrl_jax.solver_loops import (
    Loops,
    LoopsPipeline,
    loops,
    while_loop_early_exit,
)

# MJX's and jaxopt's own loops, as imported (cemrl_jax.solver_loops later puts dispatchers in
# their places).
MJX_SCAN = solver._while_loop_scan
JAXOPT_SCAN = jaxopt_loop._while_loop_scan
assert MJX_SCAN is not while_loop_early_exit and JAXOPT_SCAN is not while_loop_early_exit


def _newton_sqrt(target):
    """(cond, body, init) of Newton's method for sqrt(target), stopped at a tolerance: each
    element of a batch converges after its own number of iterations."""

    def cond(state):
        x, _ = state
        return jnp.abs(x * x - target) > 1e-3 * target

    def body(state):
        x, n = state
        return 0.5 * (x + target / x), n + 1

    return cond, body, (jnp.asarray(target), jnp.asarray(0))


TARGETS = jnp.asarray([1.0, 2.0, 10.0, 1e4, 1e8, 0.25])


@pytest.mark.parametrize("max_iter", [1, 3, 50])
def test_the_early_exit_loop_returns_the_masked_scan_s_values_batched_and_not(max_iter):
    def run(loop, target):
        return loop(*_newton_sqrt(target), max_iter)

    want = jax.jit(jax.vmap(lambda t: run(MJX_SCAN, t)))(TARGETS)
    got = jax.jit(jax.vmap(lambda t: run(while_loop_early_exit, t)))(TARGETS)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    iterations = np.asarray(want[1])
    assert iterations.max() <= max_iter
    if max_iter == 50:  # the elements stop at different iterations, none at the limit
        assert len(set(iterations.tolist())) > 2 and iterations.max() < max_iter
    else:  # some stop at the limit, as the scan does
        assert (iterations == max_iter).any()
    for target, iters in zip(TARGETS, iterations, strict=True):  # unbatched: the same stop
        assert int(jax.jit(lambda t: run(while_loop_early_exit, t))(target)[1]) == iters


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


def test_the_batched_loop_stops_when_no_world_is_still_iterating():
    assert _bodies_run(MJX_SCAN) == 50  # every world computes every body
    assert _bodies_run(while_loop_early_exit) == 3  # until the last world stops


def test_the_swaps_reach_only_this_thread_s_traces_inside_them():
    def line_search_bodies():
        return _bodies_run(lambda *args: solver._while_loop_scan(*args))

    def jaxopt_bodies():
        return _bodies_run(lambda *args: jaxopt_loop._while_loop_scan(*args))

    def bodies():
        return line_search_bodies(), jaxopt_bodies()

    with loops(Loops(mjx_linesearch_early_exit=True, pg_early_exit=True)):
        assert bodies() == (3, 3)
        with ThreadPoolExecutor(1) as other:  # another thread tracing meanwhile: their own
            assert other.submit(bodies).result() == (50, 50)
        with loops(Loops(pg_early_exit=True)):  # nested: only what it asks, restored after
            assert bodies() == (50, 3)
        assert bodies() == (3, 3)
    assert bodies() == (50, 50)


def test_jaxopt_s_projected_gradient_under_vmap_bit_for_bit():
    """Non-negative least squares as Brax's generalized backend solves its constraints, a batch
    whose problems take different numbers of iterations and line-search steps."""
    a = jax.random.normal(jax.random.key(0), (6, 8, 5))
    a = a @ jnp.swapaxes(a, -1, -2) + 0.1 * jnp.eye(8)  # [batch, 8, 8], positive definite
    b = jax.random.normal(jax.random.key(1), (6, 8)) * jnp.arange(1, 7)[:, None]

    def solve(a, b):
        pg = jaxopt.ProjectedGradient(
            lambda x: jnp.sum(0.5 * (a @ x + b) ** 2),
            jaxopt.projection.projection_non_negative,
            maxiter=30,
            implicit_diff=False,
            maxls=20,
        )
        result = pg.run(jnp.zeros_like(b))
        return result.params, result.state.iter_num

    want = jax.jit(jax.vmap(solve))(a, b)
    with loops(Loops(pg_early_exit=True)):
        got = jax.jit(jax.vmap(solve))(a, b)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    iterations = np.asarray(want[1])
    assert len(set(iterations.tolist())) > 1 and iterations.max() > 1  # they differ


def _step_jaxpr(env) -> str:
    state = jax.eval_shape(env.reset, jax.random.key(0))
    return str(jax.make_jaxpr(env.step)(state, jnp.zeros(env.action_size)))


@pytest.mark.slow
@HOPPER_GROUP
def test_hopper_steps_bit_for_bit_with_the_early_exit_line_search():
    """Hopper (50 line-search iterations): every step equal to the last bit, and only the
    early-exit environment's step traces the early-exit loop."""
    own = make_env("hopper", "mjx", linesearch="scan")
    early = make_env("hopper", "mjx")  # the XML's 50 iterations: `auto` picks the early exit
    assert early._pipeline.asked == Loops(mjx_linesearch_early_exit=True)
    want, got = step_trajectory(own), step_trajectory(early)
    for name, g, w in zip(("obs", "reward", "done", "qvel", "overflow"), got, want, strict=True):
        np.testing.assert_array_equal(g, w, err_msg=name)
    assert np.asarray(want[2]).any() and not np.asarray(want[2]).all()  # some worlds fell

    assert int(own.sys.opt.ls_iterations) == 50  # hopper's XML
    assert "length=50" in _step_jaxpr(own)  # MJX's scan
    assert "length=50" not in _step_jaxpr(early)
    assert "length=50" in _step_jaxpr(own)  # after it, as before


@pytest.mark.slow
def test_swimmer_steps_bit_for_bit_with_the_early_exit_projected_gradient():
    own = make_env("swimmer", "generalized", pg_loop="scan")
    early = make_env("swimmer", "generalized", pg_loop="early_exit")
    want, got = (step_trajectory(env, steps=10, seeds=1, worlds=4) for env in (own, early))
    for name, g, w in zip(("obs", "reward", "done", "qd", "overflow"), got, want, strict=True):
        np.testing.assert_array_equal(g, w, err_msg=name)
    assert np.abs(np.asarray(want[0][-1] - want[0][0])).max() > 0.1  # it moved
    assert "while[" not in _step_jaxpr(own) and "while[" in _step_jaxpr(early)


def test_auto_picks_what_measured_faster():
    assert not solver_loops.early_exit_is_faster(4)
    assert not solver_loops.early_exit_is_faster(10)
    assert solver_loops.early_exit_is_faster(50)
    assert solver_loops.early_exit_pg_is_faster("cpu")
    assert solver_loops.early_exit_pg_is_faster("gpu")
    assert Config().linesearch == Config().pg_loop == "auto"

    def pipeline(ls_iterations=0, **options):
        return make_env("hopper", "mjx", 0, ls_iterations, **options)._pipeline

    assert pipeline(10, linesearch="early_exit").asked == Loops(mjx_linesearch_early_exit=True)
    assert not isinstance(pipeline(linesearch="scan"), LoopsPipeline)  # Brax's own module
    assert pipeline(linesearch="auto").asked.mjx_linesearch_early_exit  # hopper's XML: 50
    assert not isinstance(pipeline(10, linesearch="auto"), LoopsPipeline)
    assert make_env("swimmer", "generalized")._pipeline.asked == Loops(pg_early_exit=True)
    assert not isinstance(make_env("swimmer", "generalized", pg_loop="scan")._pipeline,
                          LoopsPipeline)


@pytest.mark.parametrize("option", ["linesearch", "pg_loop"])
def test_an_unknown_loop_is_refused_before_anything_is_built(option):
    with pytest.raises(ValueError, match=f"{option}='fast' is unknown"):
        Config(**{option: "fast"})
    with pytest.raises(ValueError, match=f"{option}='fast' is unknown"):
        make_env("toy", **{option: "fast"})
