"""A whole CEM-TD3 run as one program: `jax.jit(make_train(config))`, 1 seed and N seeds vmapped.

Reports the card, compile time, wall-clock of the run, seconds per generation, counted env steps
per second and the mean actor's return curve (against the counted steps at which each evaluated
mean was formed).

    python -m benchmarks.first_look --env ant --total-steps 100000 --seeds 1,10 --json out/fl.json
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from benchmarks.common import (
    benchmark_parser,
    exclusive,
    header,
    parse_overrides,
    table,
    write_json,
)
from cemrl_jax import Config, make_train


def run(config: Config, num_seeds: int) -> dict:
    train = make_train(config, num_seeds)
    keys = jax.random.split(jax.random.key(0), num_seeds)
    fn = jax.jit(jax.vmap(train))
    start = time.perf_counter()
    compiled = fn.lower(keys).compile()
    compile_s = time.perf_counter() - start
    with exclusive():
        start = time.perf_counter()
        state, metrics = compiled(keys)
        jax.block_until_ready(metrics)
        run_s = time.perf_counter() - start
    valid = np.asarray(metrics["valid"])  # [num_seeds, rows]
    gens = valid.sum(axis=1)
    steps = np.asarray(state.total_steps)
    curve_steps = np.asarray(metrics["eval_env_steps"])[0][valid[0]]
    curves = [np.asarray(metrics["eval_return"])[s][valid[s]] for s in range(num_seeds)]
    finite = all(np.isfinite(c).all() for c in curves)
    return {
        "seeds": num_seeds,
        "compile_s": compile_s,
        "run_s": run_s,
        "generations": int(gens.max()),
        "gen_s": run_s / gens.max(),
        "counted_steps": int(steps.mean()),
        "env_steps_per_s": float(steps.sum() / run_s),
        "final_eval_return_mean": float(np.mean([c[-1] for c in curves])),
        "all_finite": bool(finite),
        "curve_steps": curve_steps.tolist(),
        "curve_seed0": curves[0].tolist(),
        "curve_mean": np.mean([c[: len(curves[0])] for c in curves if len(c) >= len(curves[0])],
                              axis=0).tolist(),
    }


def make_parser() -> argparse.ArgumentParser:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--env", default="ant")
    parser.add_argument("--total-steps", type=int, default=100_000)
    parser.add_argument("--seeds", default="1,10")
    return parser


def main(argv=None):
    args = make_parser().parse_args(argv)
    config = Config(env=args.env, total_steps=args.total_steps, **parse_overrides(args.set))
    rows = []
    for n in map(int, args.seeds.split(",")):
        rows.append(run(config, n))
        r = rows[-1]
        print({k: v for k, v in r.items() if not k.startswith("curve")}, flush=True)
        print("curve (steps, seed-0 return, mean over seeds):")
        for s, a, b in zip(r["curve_steps"], r["curve_seed0"], r["curve_mean"], strict=False):
            print(f"  {s:>8d} {a:10.2f} {b:10.2f}")
    print(header())
    print(table(rows, ["seeds", "compile_s", "run_s", "generations", "gen_s", "counted_steps",
                       "env_steps_per_s", "final_eval_return_mean", "all_finite"]))
    write_json(args.json, {"config": config.to_dict(), "rows": rows})


if __name__ == "__main__":
    main()
