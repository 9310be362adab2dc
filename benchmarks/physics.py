"""MuJoCo Warp against MJX's JAX physics: step time and per-step state difference.

For each environment (Brax's own model and solver settings, `backend=mjx`):

* `step_ms`: one vmapped `env.step` of `batch` worlds inside a `lax.scan`, for `physics=jax`
  and `physics=warp` in each `--graph-modes` (`--batches 20,200`: one seed's play batch, 10
  actors and 10 evaluation episodes, and ten seeds'), and with `--unfused` each mode again with
  `warp_fuse_frames=false` (`_unfused` columns: one Warp call a physics step, not an environment
  step's `n_frames` in one); `speedup` is MJX's step over the fastest one's;
* teacher-forced one-step difference: MJX's JAX physics plays `--steps` steps from `--worlds`
  resets with uniform random actions; from every visited state (qpos, qvel and the solver's warm
  start) MuJoCo Warp takes the same step, and its next qpos/qvel are compared with MJX's. The
  columns are the mean and the max over steps and worlds of the largest |difference| of a state
  (qvel also relative to max(1, |qvel|));
* free-running divergence: both play the same action sequence from the same resets; the first
  step at which some qpos differs by more than 1e-3, and the mean |return difference| (these
  tasks are chaotic: any float32 difference grows, so this is an upper bound on what a learner
  can notice).

    python -m benchmarks.physics --envs ant,hopper,halfcheetah,walker2d
    python -m benchmarks.physics --envs ant --no-fidelity --graph-modes auto,none  # times only
    python -m benchmarks.physics --envs hopper --no-fidelity --batches 20,100 --unfused
"""

from __future__ import annotations

import jax
import numpy as np

from benchmarks.common import (
    benchmark_parser,
    header,
    locked_call,
    parse_overrides,
    table,
    write_json,
)
from benchmarks.floor import env_step_seconds
from cemrl_jax.config import WARP_GRAPH_MODES
from cemrl_jax.envs import make_env
from cemrl_jax.rollout import pipeline_overflow


def _states_and_actions(env, key, worlds: int, steps: int):
    """MJX trajectory: (qpos, qvel, warmstart) at every step, actions, next qpos/qvel, rewards."""
    key_reset, key_action = jax.random.split(key)
    actions = jax.random.uniform(key_action, (steps, worlds, env.action_size), minval=-1, maxval=1)

    def run(keys, actions):
        states = jax.vmap(env.reset)(keys)

        def body(states, action):
            ps = states.pipeline_state
            before = (ps.qpos, ps.qvel, ps.qacc_warmstart)
            states = jax.vmap(env.step)(states, action)
            after = (states.pipeline_state.qpos, states.pipeline_state.qvel, states.reward)
            return states, (before, after)

        return jax.lax.scan(body, states, actions)[1]

    keys = jax.random.split(key_reset, worlds)
    return keys, actions, locked_call(jax.jit(run), keys, actions)


def teacher_forced(env, before, actions):
    """`env`'s next (qpos, qvel) from each of MJX's visited states, leaves [steps, worlds, ..]."""
    pipeline = env._pipeline  # Brax's MJX pipeline module, or our WarpPipeline

    def one(q, qd, warm, action):
        state = pipeline.init(env.sys, q, qd).replace(qacc_warmstart=warm)
        state = env.pipeline_step(state, action)
        return state.qpos, state.qvel, pipeline_overflow(state)

    # Step by step (lax.map), the worlds of one step vmapped: one call never holds more worlds
    # than MuJoCo Warp's shared contact buffer was sized for.
    fn = jax.jit(lambda *xs: jax.lax.map(lambda x: jax.vmap(one)(*x), xs))  # [steps, worlds]
    return locked_call(fn, *before, actions)


def free_running(env, keys, actions):
    """(qpos [steps, worlds, nq], reward [steps, worlds]) of `env` playing `actions`."""

    def run(keys, actions):
        states = jax.vmap(env.reset)(keys)

        def body(states, action):
            states = jax.vmap(env.step)(states, action)
            return states, (states.pipeline_state.qpos, states.reward)

        return jax.lax.scan(body, states, actions)[1]

    return locked_call(jax.jit(run), keys, actions)


def _one_step_diff(q, qd, want_q, want_qd):
    """Largest |difference| per state [steps, worlds]: qpos, qvel, qvel over max(1, |qvel|)."""
    dq = np.abs(np.asarray(q) - np.asarray(want_q)).max(axis=-1)
    want_qd = np.asarray(want_qd)
    dqd = np.abs(np.asarray(qd) - want_qd).max(axis=-1)
    return dq, dqd, dqd / np.maximum(1.0, np.abs(want_qd).max(axis=-1))


def compare(name: str, worlds: int, steps: int, batches, overrides: dict,
            converged: bool = False, fidelity: bool = True,
            graph_modes: tuple[str, ...] = ("auto",), unfused: bool = False) -> list[dict]:
    env_jax = make_env(name, "mjx", **overrides)
    warp_worlds = max((worlds, *batches))
    fusions = (True, False) if unfused else (True,)
    variants = [(mode, fuse) for mode in graph_modes for fuse in fusions]
    env_warp, *others = [make_env(name, "mjx", physics="warp", warp_worlds=warp_worlds,
                                  warp_graph_mode=mode, warp_fuse_frames=fuse, **overrides)
                         for mode, fuse in variants]
    rows = fidelity_rows(name, env_jax, env_warp, worlds, steps, converged) if fidelity else []
    for batch in batches:
        row = {"env": name, "batch": batch, "jax_step_ms": 1e3 * env_step_seconds(env_jax, batch)}
        for (mode, fuse), env in zip(variants, (env_warp, *others), strict=True):
            column = "warp" + ("" if mode == "auto" else f"_{mode}") + ("" if fuse else "_unfused")
            row[column + "_step_ms"] = 1e3 * env_step_seconds(env, batch)
        fastest = min(v for k, v in row.items() if k.startswith("warp"))
        rows.append({**row, "speedup": row["jax_step_ms"] / fastest})
    for row in rows:
        print(row, flush=True)
    return rows


def fidelity_rows(name: str, env_jax, env_warp, worlds: int, steps: int,
                  converged: bool) -> list[dict]:
    """Teacher-forced and free-running differences of `env_warp` against `env_jax` (one row)."""
    keys, actions, (before, after) = _states_and_actions(env_jax, jax.random.key(0), worlds, steps)
    q_warp, qd_warp, overflow = teacher_forced(env_warp, before, actions)
    dq, dqd, dqd_rel = _one_step_diff(q_warp, qd_warp, after[0], after[1])  # [steps, worlds]

    q_free, r_free = free_running(env_warp, keys, actions)
    drift = np.abs(np.asarray(q_free) - np.asarray(after[0])).max(axis=-1).max(axis=-1)  # [steps]
    apart = np.nonzero(drift > 1e-3)[0]
    returns_jax, returns_warp = np.asarray(after[2]).sum(0), np.asarray(r_free).sum(0)
    fidelity = {
        "env": name,
        "worlds": worlds,
        "steps": steps,
        "qpos_diff_mean": float(dq.mean()),
        "qpos_diff_max": float(dq.max()),
        "qvel_diff_mean": float(dqd.mean()),
        "qvel_rel_diff_max": float(dqd_rel.max()),
        "free_apart_step": int(apart[0]) if apart.size else steps,
        "return_diff_mean": float(np.abs(returns_warp - returns_jax).mean()),
        "return_jax_mean": float(returns_jax.mean()),
        "overflow": bool(np.asarray(overflow).any()),  # True: the table is not to be trusted
    }
    if converged:  # both against MJX's JAX solver run to convergence from the same states
        env_ref = make_env(name, "mjx", 100, 100)
        ref = teacher_forced(env_ref, before, actions)[:2]
        for label, (q, qd) in (("jax", (after[0], after[1])), ("warp", (q_warp, qd_warp))):
            _, _, rel = _one_step_diff(q, qd, *ref)
            fidelity[f"{label}_vs_converged_qvel_rel_mean"] = float(rel.mean())
            fidelity[f"{label}_vs_converged_qvel_rel_max"] = float(rel.max())
    return [fidelity]


def make_parser():
    parser = benchmark_parser(__doc__, "make_env overrides (solver_iterations=..)")
    parser.add_argument("--envs", default="ant,hopper,halfcheetah,walker2d")
    parser.add_argument("--worlds", type=int, default=8)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--batches", default="20,200", help="step-time batch sizes")
    parser.add_argument("--converged", action="store_true",
                        help="also hold both against MJX's solver at 100/100 iterations")
    parser.add_argument("--no-fidelity", action="store_true",
                        help="step times only (the state-difference rows compile for minutes)")
    parser.add_argument("--graph-modes", default="auto",
                        help="warp_graph_mode values to time, e.g. auto,none,warp_staged (the "
                             "first one also gives the state-difference rows)")
    parser.add_argument("--unfused", action="store_true",
                        help="also time each graph mode with warp_fuse_frames=false")
    return parser


def main(argv=None):
    args = make_parser().parse_args(argv)
    batches = tuple(int(b) for b in args.batches.split(",") if b)
    modes = tuple(dict.fromkeys(m for m in args.graph_modes.split(",") if m))  # each once
    unknown = sorted(set(modes) - set(WARP_GRAPH_MODES))
    if unknown or not modes:
        raise SystemExit(f"--graph-modes {args.graph_modes!r}: each of {list(WARP_GRAPH_MODES)}")
    rows = []
    for name in args.envs.split(","):
        rows += compare(name, args.worlds, args.steps, batches, parse_overrides(args.set),
                        args.converged, not args.no_fidelity, modes, args.unfused)
    print(header())
    if not args.no_fidelity:
        print(table([r for r in rows if "worlds" in r],
                    ["env", "worlds", "steps", "qpos_diff_mean", "qpos_diff_max",
                     "qvel_diff_mean", "qvel_rel_diff_max", "free_apart_step", "return_diff_mean",
                     "return_jax_mean", "overflow"]
                    + (["jax_vs_converged_qvel_rel_mean", "jax_vs_converged_qvel_rel_max",
                        "warp_vs_converged_qvel_rel_mean", "warp_vs_converged_qvel_rel_max"]
                       if args.converged else [])))
        print()
    timed = [r for r in rows if "batch" in r]
    warp_columns = [k for k in (timed[0] if timed else {}) if k.startswith("warp")]
    print(table(timed, ["env", "batch", "jax_step_ms", *warp_columns, "speedup"]))
    write_json(args.json, {"rows": rows})
    return rows


if __name__ == "__main__":
    main()
