"""MJX's line search as MJX runs it (`linesearch=scan`) against the early-exit while loop
(`linesearch=early_exit`): step time, whether the states agree, and which one the default
`linesearch=auto` picks on this card (`auto_picks`).

Under `vmap` MJX's scan computes every one of `ls_iterations` line-search bodies for every world
(its `lax.cond` becomes a select); the while loop keeps the same selects but ends once no world
is still searching. For each environment, solver setting (`--ls-iterations`: 0 = as Brax loads
it, 50 on halfcheetah/hopper/walker2d, 4 on ant) and batch (`--batches`: 20 = one seed's play
batch, 200 = ten seeds'), one jitted `lax.scan` of `--steps` vmapped `env.step`s with uniform
random actions is timed for both, and `max_abs_diff` is the largest |difference| of the final
observations of the two (0.0 on CPU, tests/test_linesearch.py). A GPU's scatters are not
deterministic and these tasks amplify any float32 difference over 100 steps, so
`repeat_diff`, the same for two runs of the scan program, says how large a difference is noise.

    python -m benchmarks.linesearch --envs hopper,halfcheetah,walker2d,ant --batches 20,200
"""

from __future__ import annotations

import argparse

import numpy as np

from benchmarks.common import (
    benchmark_parser,
    header,
    locked_call,
    median_time,
    random_steps,
    table,
    write_json,
)
from cemrl_jax.envs import early_exit_is_faster, make_env

TIMED = ("scan", "early_exit")


def rows_for(name: str, ls_iterations: int, batch: int, steps: int) -> list[dict]:
    rows, final = [], {}
    for linesearch in TIMED:
        env = make_env(name, "mjx", 0, ls_iterations, linesearch=linesearch)
        run, states = random_steps(env, batch, steps)
        final[linesearch] = np.asarray(locked_call(run, states).obs)
        if linesearch == "scan":
            repeat = float(np.abs(np.asarray(locked_call(run, states).obs) - final["scan"]).max())
        rows.append({
            "env": name,
            "ls_iterations": int(env.sys.opt.ls_iterations),
            "batch": batch,
            "linesearch": linesearch,
            "step_ms": 1e3 * median_time(run, states, repeats=3) / steps,
        })
    diff = float(np.abs(final["early_exit"] - final["scan"]).max())
    scan_ms = rows[0]["step_ms"]
    picks = TIMED[early_exit_is_faster(rows[0]["ls_iterations"])]
    for row in rows:
        row["auto_picks"] = picks
        row["speedup"] = scan_ms / row["step_ms"]
        row["max_abs_diff"] = diff
        row["repeat_diff"] = repeat
    return rows


def make_parser() -> argparse.ArgumentParser:
    parser = benchmark_parser(__doc__, overrides=None)
    parser.add_argument("--envs", default="hopper,halfcheetah,walker2d,ant")
    parser.add_argument("--ls-iterations", default="0",
                        help="comma-separated opt.ls_iterations (0 = as Brax loads the env)")
    parser.add_argument("--batches", default="20,200")
    parser.add_argument("--steps", type=int, default=100)
    return parser


def main(argv=None):
    args = make_parser().parse_args(argv)
    rows = []
    for name in args.envs.split(","):
        for ls in (int(v) for v in args.ls_iterations.split(",")):
            for batch in (int(b) for b in args.batches.split(",")):
                rows += rows_for(name, ls, batch, args.steps)
                print(rows[-2], rows[-1], sep="\n", flush=True)
    print(header())
    print(table(rows, ["env", "ls_iterations", "batch", "linesearch", "step_ms", "speedup",
                       "max_abs_diff", "repeat_diff", "auto_picks"]))
    write_json(args.json, {"rows": rows, "steps": args.steps})


if __name__ == "__main__":
    main()
