"""End-to-end throughput of CEM-TD3: seconds per generation, counted env steps per second, compile
time apart, a per-phase breakdown against the latency floor, and the straightforward baseline.

A timed generation has the shape of a generation deep into a 1M-step run: learning is on and
`actor_steps = pop_size * episode_length` (every episode runs to the time limit), whatever the
episodes of the benchmark itself do. The replay buffer is pre-filled with random transitions.
`run_1M_s` extrapolates that shape; a real run, whose episodes end early on tasks with
termination (ant, hopper, walker2d), has more generations of fewer counted steps, each playing
as long as its longest episode: `benchmarks.run_profile` splits a finished run's time.

    python -m benchmarks.throughput --envs ant,halfcheetah,hopper --seeds 1,10 --json out/tp.json

Every row is held against the floor measured as wide as it runs (`benchmarks.floor`, `--seeds`):
a 10-seed generation against a 10-seed floor. The per-phase breakdown runs for `--phase-seeds`
(default 1), each phase vmapped over that many seeds.

`--variants` times several settings end to end in one process, on the same card, one row per
(seeds, variant); each variant is a set of Config overrides on top of `--set`:

    python -m benchmarks.throughput --envs ant --seeds 1,10 --no-phases --no-baseline \
        --variants "default;presample_draws=true flat_optimizer=true;physics=warp"

Variants that change the arithmetic (matmul precision, the learner steps' kernels) train apart
within a generation, so their episodes, and with them the play loop's length, differ: their
`gen_s` do not compare. `--variant-phases` times every variant's phases (a fixed amount of work
each) in its own breakdown row:

    python -m benchmarks.throughput --envs ant --seeds 1 --no-floors --no-baseline \
        --variant-phases --variants "actor_step_impl=xla critic_step_impl=xla;default"

Scaling rows (`--pops 100,1000`) keep `num_learners=5` and time the phases that grow with the
population (rollouts, buffer insert, CEM); the gradient phase does not depend on it.
"""

from __future__ import annotations

import argparse
import itertools
import time

import jax
import jax.numpy as jnp

from benchmarks.common import (
    benchmark_parser,
    exclusive,
    header,
    locked_call,
    median_time,
    parse_overrides,
    parse_variants,
    table,
    timed_compile,
    write_json,
)
from benchmarks.floor import (
    env_batch,
    env_step_seconds,
    learner_step_seconds,
    phase_floors,
    random_buffer,
)
from cemrl_jax import Config, make_trainer, replay
from cemrl_jax import cem as cem_lib
from cemrl_jax.algos import cem_rl, gradient_schedule
from cemrl_jax.envs import env_from_config, observation_size, with_warp_worlds
from cemrl_jax.networks import make_critic
from cemrl_jax.td3 import make_td3
from cemrl_jax.train import resolve


def learning_state(trainer, config: Config, key, num_seeds: int):
    """A state `num_seeds` wide, learning on, full buffer, actor_steps of a 1000-step task."""
    env, obs_size = trainer.env, trainer.obs_size

    def one(k):
        state = trainer.init(k)
        buffer = random_buffer(k, config, obs_size, env.action_size)
        return state.replace(
            replay=buffer,
            total_steps=jnp.int32(config.start_steps + 1),
            actor_steps=jnp.int32(config.pop_size * config.episode_length),
        )

    keys = jax.random.split(key, num_seeds)
    return locked_call(jax.jit(jax.vmap(one)), keys)


def end_to_end(config: Config, num_seeds: int, generations: int) -> dict:
    trainer = make_trainer(with_warp_worlds(config, num_seeds), num_seeds)
    full = jnp.int32(config.pop_size * config.episode_length)

    def step(state):
        state, metrics = jax.vmap(trainer.step)(state)
        # Keep the 1M-step-run shape: every generation trains on pop_size * T steps.
        state = state.replace(actor_steps=jnp.full_like(state.actor_steps, full))
        return state, metrics

    state = learning_state(trainer, config, jax.random.key(0), num_seeds)
    step_jit = jax.jit(step, donate_argnums=0)
    compiled, compile_s = timed_compile(step_jit, state)
    with exclusive():
        state, _ = compiled(state)  # warm-up
        jax.block_until_ready(state)
        start = time.perf_counter()
        for _ in range(generations):
            state, metrics = compiled(state)
        jax.block_until_ready(state)
        gen_s = (time.perf_counter() - start) / generations
    counted = float(metrics["env_steps"].mean() - metrics["eval_env_steps"].mean())
    return {
        "compile_s": compile_s,
        "gen_s": gen_s,
        "counted_steps_per_gen": counted,
        "env_steps_per_s": counted * num_seeds / gen_s,
        "run_1M_s": gen_s * config.total_steps / (config.pop_size * config.episode_length),
    }


def phases(config: Config, repeats: int = 3, num_seeds: int = 1) -> dict:
    """Seconds of each phase of one generation, each jitted alone, vmapped over `num_seeds`."""
    config = resolve(config, num_seeds)  # `auto` learner steps as a run of num_seeds has them
    trainer = make_trainer(with_warp_worlds(config, num_seeds))
    env, actor = trainer.env, trainer.actor
    key = jax.random.key(1)
    state = learning_state(trainer, config, key, num_seeds)  # every leaf [num_seeds, ...]
    keys = jax.random.split(key, num_seeds)
    cem = cem_lib.make_cem(config)
    pop = locked_call(jax.jit(jax.vmap(cem.ask)), keys, state.cem)
    out = {}

    play = jax.jit(jax.vmap(lambda k, p, m: cem_rl.play(config, env, actor, k, p, m)))
    out["rollouts_s"] = median_time(play, keys, pop, state.cem.mean, repeats=repeats)
    pop_eps, _ = locked_call(play, keys, pop, state.cem.mean)
    add = jax.jit(jax.vmap(replay.add))
    out["buffer_add_s"] = median_time(add, state.replay, pop_eps.transitions, pop_eps.mask)
    fitness = pop_eps.episode_return
    cem_fn = jax.jit(jax.vmap(lambda k, s, p, f: (cem.ask(k, s), cem.tell(s, p, f))))
    out["cem_s"] = median_time(cem_fn, keys, state.cem, pop, fitness)

    if config.uses_critic:
        td3 = make_td3(config, actor, make_critic(config))
        learners = jax.tree.map(lambda p: p[:, : config.num_learners], pop)

        def critic_only(critic, buffer, learners, actor_steps):
            n = actor_steps // config.num_learners
            max_n = gradient_schedule.block_step_bound(config) // config.num_learners

            def block(c, inputs):
                k, a = inputs
                c, _ = gradient_schedule.critic_block(td3, config, k, c, buffer, a, n, max_n)
                return c, c.params

            return jax.lax.scan(block, critic, (jax.random.split(key, config.num_learners),
                                                learners))

        def gradient(k, critic, buffer, learners, actor_steps):
            return gradient_schedule.gradient_phase(
                td3, config, k, learners, critic, buffer, actor_steps
            )

        args = (state.critic, state.replay, learners, state.actor_steps)
        out["critic_blocks_s"] = median_time(jax.jit(jax.vmap(critic_only)), *args,
                                             repeats=repeats)
        out["gradient_phase_s"] = median_time(jax.jit(jax.vmap(gradient)), keys, *args,
                                              repeats=repeats)
        out["actor_blocks_s"] = out["gradient_phase_s"] - out["critic_blocks_s"]
    return out


def baseline(config: Config, episode_steps: int = 100, updates: int = 300) -> dict:
    """The straightforward port, timed by its pieces and extrapolated to one generation.

    A Python loop over learners and updates, each update one jitted call; rollouts one individual
    at a time, one jitted `env.step` per Python iteration (as a gym loop would).
    """
    trainer = make_trainer(config)
    env, actor = trainer.env, trainer.actor
    critic_net = make_critic(config)
    td3 = make_td3(config, actor, critic_net)
    key = jax.random.key(2)
    obs_size = trainer.obs_size
    obs0, act0 = jnp.zeros((obs_size,)), jnp.zeros((env.action_size,))
    params = actor.init(key, obs0)
    buffer = random_buffer(key, config, obs_size, env.action_size)
    critic = td3.init_critic(critic_net.init(key, obs0, act0))
    actor_state = td3.init_actor(params)

    reset, step = jax.jit(env.reset), jax.jit(env.step)
    policy = jax.jit(actor.apply)
    s = reset(key)
    jax.block_until_ready(step(s, policy(params, s.obs)))
    sample = jax.jit(replay.sample, static_argnums=2)
    upd_c = jax.jit(td3.update_critic)
    upd_a = jax.jit(td3.update_actor)
    batch = sample(key, buffer, config.batch_size)
    jax.block_until_ready(
        (upd_c(key, critic, params, batch), upd_a(actor_state, critic.params, batch))
    )
    with exclusive():
        start = time.perf_counter()
        for _ in range(episode_steps):
            s = step(s, policy(params, s.obs))
        jax.block_until_ready(s.obs)
        env_call_s = (time.perf_counter() - start) / episode_steps

        start = time.perf_counter()
        for i in range(updates):
            k = jax.random.fold_in(key, i)
            critic, _ = upd_c(k, critic, params, sample(k, buffer, config.batch_size))
        jax.block_until_ready(critic)
        critic_call_s = (time.perf_counter() - start) / updates
        start = time.perf_counter()
        for i in range(updates):
            k = jax.random.fold_in(key, i)
            actor_state, _ = upd_a(actor_state, critic.params, sample(k, buffer, config.batch_size))
        jax.block_until_ready(actor_state)
        actor_call_s = (time.perf_counter() - start) / updates

    actor_steps = config.pop_size * config.episode_length
    gen_s = (
        (config.pop_size + config.num_eval_episodes) * config.episode_length * env_call_s
        + actor_steps * critic_call_s
        + config.num_learners * actor_steps * actor_call_s
    )
    return {
        "env_call_ms": 1e3 * env_call_s,
        "critic_call_us": 1e6 * critic_call_s,
        "actor_call_us": 1e6 * actor_call_s,
        "baseline_gen_s": gen_s,
    }


def measured_floors(config: Config, env, num_seeds: int) -> dict:
    """`floor.phase_floors` of a full-length generation, measured `num_seeds` wide."""
    env_s = env_step_seconds(env_from_config(with_warp_worlds(config, num_seeds)),
                             env_batch(config, num_seeds))
    critic_s, actor_s, _ = learner_step_seconds(config, observation_size(env), env.action_size,
                                                num_seeds=num_seeds)
    return phase_floors(env_s, critic_s, actor_s, config, config.pop_size * config.episode_length)


def make_parser() -> argparse.ArgumentParser:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--envs", default="ant,halfcheetah,hopper")
    parser.add_argument("--backend", default="mjx")
    parser.add_argument("--seeds", default="1,10")
    parser.add_argument("--pops", default="10", help="population sizes; >10 = scaling rows")
    parser.add_argument("--generations", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per phase")
    parser.add_argument("--loop-unroll", type=int, default=Config.loop_unroll,
                        help="gradient steps per loop iteration (default: the Config default)")
    parser.add_argument("--phase-seeds", default="1",
                        help="num_seeds of the per-phase breakdown (each vmapped over seeds)")
    parser.add_argument("--no-phases", action="store_true")
    parser.add_argument("--variant-phases", action="store_true",
                        help="the per-phase breakdown for every variant, not the --set alone")
    parser.add_argument("--no-baseline", action="store_true")
    parser.add_argument("--no-floors", action="store_true",
                        help="skip the measured floors (rows then have no x_floor)")
    parser.add_argument("--variants", default="default",
                        help="';'-separated sets of Config overrides timed end to end side by "
                             "side in this process, e.g. 'default;presample_draws=true "
                             "flat_optimizer=true' (floors, phases and the baseline measure the "
                             "--set settings alone: put default first)")
    return parser


def main(argv=None):
    args = make_parser().parse_args(argv)
    overrides = parse_overrides(args.set)

    variants = parse_variants(args.variants)
    seeds = tuple(map(int, args.seeds.split(",")))
    phase_seeds = tuple(map(int, args.phase_seeds.split(",")))
    rows, phase_rows, base_rows = [], [], []
    for name in args.envs.split(","):
        config = Config(env=name, backend=args.backend, loop_unroll=args.loop_unroll, **overrides)
        env = env_from_config(config)
        for _, changes in variants:  # every variant's values checked before anything compiles
            config.replace(**changes)
        floors = {}
        for n in () if args.no_floors else sorted({*seeds, *phase_seeds}):
            floors[n] = measured_floors(config, env, n)
            print({"env": name, "floor_seeds": n,  # printed now: kept if the job is stopped
                   **{k.replace("_s", "_floor_s"): v for k, v in floors[n].items()}}, flush=True)
        for num_seeds in seeds:
            for label, changes in variants:
                r = end_to_end(config.replace(**changes), num_seeds, args.generations)
                floor_gen = sum(floors[num_seeds].values()) if num_seeds in floors else None
                rows.append({"env": name, "variant": label, "seeds": num_seeds,
                             "pop": config.pop_size, **r, "gen_floor_s": floor_gen,
                             "x_floor": r["gen_s"] / floor_gen if floor_gen else None})
                print(rows[-1], flush=True)
                write_json(args.json, {"end_to_end": rows, "loop_unroll": args.loop_unroll})
        if not args.no_baseline:
            b = baseline(config)
            mine = sorted((r for r in rows if r["env"] == name and r["variant"] == variants[0][0]),
                          key=lambda r: r["seeds"])
            ours = mine[0]["gen_s"]  # the fewest seeds; the baseline runs one
            base_rows.append({"env": name, **b, "ours_gen_s": ours,
                              "speedup": b["baseline_gen_s"] / ours,
                              # n seeds vmapped against n baseline runs one after another
                              "speedup_most_seeds": b["baseline_gen_s"] * mine[-1]["seeds"]
                              / mine[-1]["gen_s"]})
            print(base_rows[-1], flush=True)
        phase_variants = variants if args.variant_phases else [(None, {})]
        for num_seeds, (label, changes) in itertools.product(
                () if args.no_phases else phase_seeds, phase_variants):
            p = phases(config.replace(**changes), args.repeats, num_seeds)
            row = {"env": name, **({"variant": label} if label else {}), "seeds": num_seeds,
                   "pop": config.pop_size}
            for k, v in p.items():
                row[k] = v
                if k in floors.get(num_seeds, {}):
                    row[k.replace("_s", "_x_floor")] = v / floors[num_seeds][k]
            phase_rows.append(row)
            print(row, flush=True)
        for pop in map(int, args.pops.split(",")):
            if pop == config.pop_size:
                continue
            big = config.replace(pop_size=pop, num_elites=pop // 2)
            p = phases(big.replace(num_learners=0, algo="cem"), args.repeats)
            phase_rows.append({"env": name, "seeds": 1, "pop": pop, **p})
            print(phase_rows[-1], flush=True)

    print(header())
    print(f"loop_unroll={args.loop_unroll}\n")
    print(table(rows, ["env", "variant", "seeds", "pop", "compile_s", "gen_s", "env_steps_per_s",
                       "run_1M_s", "gen_floor_s", "x_floor"]))
    if phase_rows:
        print()
        variant = ["variant"] if args.variant_phases else []
        print(table(phase_rows, ["env", *variant, "seeds", "pop", "rollouts_s", "rollouts_x_floor",
                                 "critic_blocks_s", "critic_blocks_x_floor", "actor_blocks_s",
                                 "actor_blocks_x_floor", "buffer_add_s", "cem_s"]))
    if base_rows:
        print()
        print(table(base_rows, ["env", "env_call_ms", "critic_call_us", "actor_call_us",
                                "baseline_gen_s", "ours_gen_s", "speedup", "speedup_most_seeds"]))
    write_json(args.json, {"end_to_end": rows, "phases": phase_rows, "baseline": base_rows,
                           "loop_unroll": args.loop_unroll})


if __name__ == "__main__":
    main()
