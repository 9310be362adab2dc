"""Seeds or a population over devices: seconds per generation and efficiency against one device.

Each row times one jitted generation step after learning has started, on the first `devices`
devices, and compares it with one device: speedup = t(1) / t(d), efficiency = speedup / d.
`--mode seeds` (default): `num_seeds` vmapped seeds, the seed axis sharded over the devices;
`--mode population`: one seed of `--pop` individuals, each population split over the devices
(`cemrl_jax.distributed.constrain_population`; critic and buffer on every device). The device
count is fixed when JAX starts, so on a CPU force host devices first:

    XLA_FLAGS=--xla_force_host_platform_device_count=8 python -m benchmarks.scaling
    python -m benchmarks.scaling --envs ant --seeds 8 --devices 1,2,4,8   # a multi-GPU host
    python -m benchmarks.scaling --envs ant --mode population --pop 1000 --devices 1,2,4,8

Forced CPU devices share the host's cores, so on a CPU the table shows the shape and the cost of
sharding, not a speedup; real devices are what it is for.
"""

from __future__ import annotations

import jax

from benchmarks.common import (
    benchmark_parser,
    header,
    median_time,
    parse_overrides,
    table,
    write_json,
)
from cemrl_jax import Config, distributed, make_trainer


def generation_seconds(config: Config, num_seeds: int, num_devices: int, warm: int) -> float:
    """Median seconds of one generation of `num_seeds` seeds sharded over `num_devices`."""
    trainer = make_trainer(config, num_seeds // num_devices)
    keys = jax.random.split(jax.random.key(0), num_seeds)
    mesh = distributed.seed_mesh(num_devices)
    state = distributed.shard_seeds(jax.jit(jax.vmap(trainer.init))(keys), mesh)
    step = distributed.jit_over_seeds(jax.vmap(trainer.step), mesh)
    for _ in range(warm):  # past start_steps: every generation has its gradient phase
        state, _ = step(state)
    jax.block_until_ready(state)
    return median_time(lambda s: step(s)[1], state, repeats=3)


def population_seconds(config: Config, num_devices: int, warm: int) -> float:
    """Median seconds of one generation of one seed, its population over `num_devices`."""
    trainer = make_trainer(config, None if num_devices > 1 else 1)
    mesh = distributed.population_mesh(num_devices)
    copies = distributed.replicated(mesh)
    state = jax.device_put(jax.jit(trainer.init)(jax.random.key(0)), copies)
    with jax.set_mesh(mesh):
        step = jax.jit(trainer.step).lower(state).compile()
    for _ in range(warm):
        state, _ = step(state)
    jax.block_until_ready(state)
    return median_time(lambda s: step(s)[1], state, repeats=3)


def main(argv=None):
    parser = benchmark_parser(__doc__)
    parser.add_argument("--envs", default="toy")
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--devices", default="1,2,4,8")
    parser.add_argument("--warm", type=int, default=2, help="generations before timing")
    parser.add_argument("--mode", choices=("seeds", "population"), default="seeds")
    parser.add_argument("--pop", type=int, default=1000, help="pop_size of --mode population")
    args = parser.parse_args(argv)
    print(header())
    available = len(jax.devices())
    counts = [d for d in map(int, args.devices.split(",")) if d <= available]
    population = args.mode == "population"
    rows = []
    for env in args.envs.split(","):
        overrides = parse_overrides(args.set)
        if population:  # the paper's proportions: half the population learns
            overrides = {"pop_size": args.pop, "num_learners": args.pop // 2, **overrides}
        config = Config(env=env, **overrides)
        base = None
        for d in counts:
            if population:
                distributed.check_population_devices(d, config, available)
                seconds = population_seconds(config, d, args.warm)
            else:
                distributed.check_devices(d, args.seeds, available)
                seconds = generation_seconds(config, args.seeds, d, args.warm)
            base = seconds if base is None else base
            speedup = base / seconds
            rows.append({"env": env, "mode": args.mode,
                         "seeds": 1 if population else args.seeds, "pop": config.pop_size,
                         "devices": d, "device_kind": jax.devices()[0].device_kind,
                         "gen_s": round(seconds, 4), "speedup": round(speedup, 2),
                         "efficiency": round(speedup / d, 2)})
            print(rows[-1], flush=True)
    print(table(rows, ["env", "mode", "seeds", "pop", "devices", "device_kind", "gen_s",
                       "speedup", "efficiency"]))
    write_json(args.json, {"rows": rows})


if __name__ == "__main__":
    main()
