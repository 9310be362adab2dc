"""Device memory against `num_seeds` and `buffer_size`: the pre-compile estimate and the real state.

For each pair: `cemrl_jax.memory.estimate_bytes` (what `check_fits` compares with the device before
compiling), the exact bytes of the vmapped training state (from `jax.eval_shape`, nothing is
allocated) and, with `--compile`, XLA's own account of one compiled generation (arguments, outputs
and temporaries from `memory_analysis()`; the state is donated, so its arguments and outputs
share buffers). Runs on any machine: without `--compile` nothing is compiled.

    python -m benchmarks.memory_report --env ant --seeds 1,10,100 --buffers 100000,1000000
"""

from __future__ import annotations

import argparse
import itertools

import jax

from benchmarks.common import benchmark_parser, card_name, parse_overrides, table, write_json
from cemrl_jax import Config, make_trainer
from cemrl_jax.envs import env_from_config, observation_size
from cemrl_jax.memory import device_bytes_limit, estimate_bytes

GIB = 2**30


def state_bytes(trainer, num_seeds: int) -> int:
    keys = jax.random.split(jax.random.key(0), num_seeds)
    shapes = jax.eval_shape(jax.vmap(trainer.init), keys)
    return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(shapes)
               if hasattr(x, "dtype") and not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key))


def compiled_bytes(trainer, num_seeds: int) -> dict:
    keys = jax.random.split(jax.random.key(0), num_seeds)
    shapes = jax.eval_shape(jax.vmap(trainer.init), keys)
    step = jax.jit(jax.vmap(trainer.step), donate_argnums=0)
    analysis = step.lower(shapes).compile().memory_analysis()
    return {
        "xla_args_gib": analysis.argument_size_in_bytes / GIB,
        "xla_out_gib": analysis.output_size_in_bytes / GIB,
        "xla_temp_gib": analysis.temp_size_in_bytes / GIB,
    }


def make_parser() -> argparse.ArgumentParser:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--env", default="ant")
    parser.add_argument("--seeds", default="1,10,100")
    parser.add_argument("--buffers", default="100000,1000000")
    parser.add_argument("--compile", action="store_true", help="also compile (slow on CPU)")
    return parser


def main(argv=None):
    args = make_parser().parse_args(argv)
    base = Config(env=args.env, **parse_overrides(args.set))
    env = env_from_config(base)
    obs_size, action_size = observation_size(env), env.action_size
    limit = device_bytes_limit()
    rows = []
    for buffer_size, num_seeds in itertools.product(
        map(int, args.buffers.split(",")), map(int, args.seeds.split(","))
    ):
        config = base.replace(buffer_size=buffer_size)
        row = {
            "buffer_size": buffer_size,
            "num_seeds": num_seeds,
            "estimate_gib": estimate_bytes(config, obs_size, action_size, num_seeds) / GIB,
        }
        trainer = make_trainer(config.replace(max_generations=1))
        row["state_gib"] = state_bytes(trainer, num_seeds) / GIB
        if args.compile:
            row.update(compiled_bytes(trainer, num_seeds))
        row["fits"] = limit is None or row["estimate_gib"] * GIB <= limit
        rows.append(row)
        print(row, flush=True)
    free = "unknown" if limit is None else f"{limit / GIB:.1f} GiB"
    print(f"card: {card_name()} | env: {args.env} (obs {obs_size}, action {action_size}) | "
          f"algo: {base.algo} | available: {free}")
    columns = ["buffer_size", "num_seeds", "estimate_gib", "state_gib"]
    if args.compile:
        columns += ["xla_args_gib", "xla_out_gib", "xla_temp_gib"]
    print(table(rows, [*columns, "fits"]))
    write_json(args.json, {"env": args.env, "rows": rows})


if __name__ == "__main__":
    main()
