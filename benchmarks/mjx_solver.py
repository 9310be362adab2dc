"""Why is halfcheetah slow on MJX, and what do cheaper solver settings cost in fidelity?

Brax gives ant (and humanoid) Newton with `iterations=1, ls_iterations=4` on mjx, but loads
halfcheetah, hopper and walker2d with MuJoCo's XML settings: `iterations=4` and
`ls_iterations=50` (from `<numeric name="solver_maxls" data="50">`). Under `vmap` MJX's solver
loops run until the slowest member converges, so the XML settings cost several times more per
step. This script times each variant at the population's batch size and measures its fidelity
against a tightly converged reference (iterations=100, ls_iterations=100):

* one-step error: from 256 states visited by random actions, |qvel' - qvel'_ref| after one step,
* rollout drift: the return of 16 random-action episodes of 200 steps vs the reference.

    python -m benchmarks.mjx_solver --envs halfcheetah,hopper,walker2d
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from benchmarks.common import (
    benchmark_parser,
    header,
    locked_call,
    median_time,
    random_steps,
    table,
    write_json,
)
from cemrl_jax.envs import make_env

VARIANTS = {
    "brax (xml)": None,  # what Brax loads
    "it4_ls10": {"opt.iterations": 4, "opt.ls_iterations": 10},
    "it2_ls8": {"opt.iterations": 2, "opt.ls_iterations": 8},
    "it1_ls4 (brax ant)": {"opt.iterations": 1, "opt.ls_iterations": 4},
}
REFERENCE = {"opt.iterations": 100, "opt.ls_iterations": 100}


def env_with(name: str, options: dict | None):
    options = options or {}
    return make_env(name, "mjx", options.get("opt.iterations", 0),
                    options.get("opt.ls_iterations", 0))


def step_time(env, batch: int, steps: int = 100) -> float:
    key = jax.random.key(0)
    states = jax.vmap(env.reset)(jax.random.split(key, batch))
    actions = jax.random.uniform(key, (steps, batch, env.action_size), minval=-1, maxval=1)

    @jax.jit
    def run(states):
        return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a), None), states, actions)[0].obs

    return median_time(run, states, repeats=3) / steps


def random_episode_returns(env, episodes: int = 16, steps: int = 200) -> jax.Array:
    key = jax.random.key(1)
    states = jax.vmap(env.reset)(jax.random.split(key, episodes))
    actions = jax.random.uniform(key, (steps, episodes, env.action_size), minval=-1, maxval=1)

    def body(carry, a):
        s, alive, ret = carry
        s = jax.vmap(env.step)(s, a)
        ret = ret + jnp.where(alive, s.reward, 0.0)
        return (s, alive & (s.done == 0), ret), s.pipeline_state.qvel

    init = (states, jnp.ones((episodes,), bool), jnp.zeros((episodes,)))
    (_, _, ret), qvel = locked_call(jax.jit(lambda i: jax.lax.scan(body, i, actions)), init)
    return ret, qvel


def one_step_error(env, ref_env, visited) -> float:
    """Mean |qvel| difference after one step from the same visited states."""
    key = jax.random.key(2)
    a = jax.random.uniform(key, (visited.obs.shape[0], env.action_size), minval=-1, maxval=1)
    v = locked_call(jax.jit(jax.vmap(env.step)), visited, a).pipeline_state.qvel
    r = locked_call(jax.jit(jax.vmap(ref_env.step)), visited, a).pipeline_state.qvel
    return float(jnp.mean(jnp.abs(v - r)) / (jnp.mean(jnp.abs(r)) + 1e-9))


def visited_states(env, count: int = 256, steps: int = 50):
    return locked_call(*random_steps(env, count, steps, seed=3))


def make_parser() -> argparse.ArgumentParser:
    parser = benchmark_parser(__doc__, overrides=None)
    parser.add_argument("--envs", default="halfcheetah,hopper,walker2d")
    parser.add_argument("--batch", type=int, default=20)
    return parser


def main(argv=None):
    args = make_parser().parse_args(argv)
    rows = []
    for name in args.envs.split(","):
        ref = env_with(name, REFERENCE)
        visited = visited_states(ref)
        ref_ret, _ = random_episode_returns(ref)
        for label, options in VARIANTS.items():
            env = env_with(name, options)
            ret, _ = random_episode_returns(env)
            o = env.sys.opt
            rows.append({
                "env": name,
                "variant": label,
                "iterations": int(o.iterations),
                "ls_iterations": int(o.ls_iterations),
                "step_ms": 1e3 * step_time(env, args.batch),
                "one_step_rel_err": one_step_error(env, ref, visited),
                "return_diff_vs_ref": float(jnp.mean(jnp.abs(ret - ref_ret))),
                "ref_return_mean": float(ref_ret.mean()),
            })
            print(rows[-1], flush=True)
    print(header())
    print(table(rows, ["env", "variant", "iterations", "ls_iterations", "step_ms",
                       "one_step_rel_err", "return_diff_vs_ref", "ref_return_mean"]))
    write_json(args.json, {"rows": rows, "batch": args.batch})


if __name__ == "__main__":
    main()
