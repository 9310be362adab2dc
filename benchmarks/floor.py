"""The latency floor of one CEM-TD3 generation, measured piece by piece.

One paper-faithful generation on a 1000-step task is ~1000 sequential env steps (the population
and the mean actor's evaluation episodes batched), actor_steps ~ 10,000 sequential critic steps
and 10,000 sequential steps of the vmapped learners' actor updates. Each of those pieces is timed
here alone, inside a `lax.scan`/`fori_loop` exactly as training runs it (`core.fori_loop`,
`algos/gradient_schedule.py`); the floor of a generation is their sum. `throughput.py` shows
each measured phase as a multiple of this floor.

`--seeds N` measures every piece N seeds wide, as `jax.vmap(train)` runs it: the env step at batch
N * (pop_size + num_eval_episodes), N critics per critic step, N * num_learners actors per actor
step. That is the floor to hold an N-seed run against, not N times the one-seed floor.

    python -m benchmarks.floor --envs ant,halfcheetah,hopper --json out/floor.json
    python -m benchmarks.floor --envs ant --seeds 1,10
    python -m benchmarks.floor --envs ant --parts learner --seeds 1,10 --variants \
        "actor_step_impl=xla critic_step_impl=xla;actor_step_impl=pallas critic_step_impl=pallas"

`--variants` measures several settings in one process, on the same card, one row each (every
row is printed as it is measured, so a stopped job keeps the finished ones).
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from benchmarks.common import (
    benchmark_parser,
    header,
    median_time,
    parse_overrides,
    parse_variants,
    table,
    write_json,
)
from cemrl_jax import Config, replay
from cemrl_jax.algos import gradient_schedule
from cemrl_jax.envs import env_from_config, observation_size, with_warp_worlds
from cemrl_jax.networks import make_actor, make_critic
from cemrl_jax.td3 import make_td3
from cemrl_jax.train import resolve


def env_step_seconds(env, batch: int, steps: int = 200) -> float:
    """Seconds per vmapped `env.step` at `batch`, inside a `lax.scan` of `steps` steps."""
    key = jax.random.key(0)
    states = jax.vmap(env.reset)(jax.random.split(key, batch))
    actions = jax.random.uniform(key, (batch, env.action_size), minval=-1, maxval=1)

    @jax.jit
    def run(states):
        def body(s, _):
            return jax.vmap(env.step)(s, actions), None

        return jax.lax.scan(body, states, length=steps)[0].obs

    return median_time(run, states, repeats=3) / steps


def random_buffer(key, config: Config, obs_size: int, action_size: int) -> replay.ReplayState:
    """A full buffer of random transitions (sampling cost does not depend on the values)."""
    n = config.buffer_size
    k1, k2, k3, k4 = jax.random.split(key, 4)
    data = replay.Transition(
        obs=jax.random.normal(k1, (n, obs_size)),
        action=jax.random.uniform(k2, (n, action_size), minval=-1, maxval=1),
        reward=jax.random.normal(k3, (n,)),
        next_obs=jax.random.normal(k4, (n, obs_size)),
        done=jnp.zeros((n,)),
    )
    return replay.ReplayState(data=data, insert_pos=jnp.int32(0), size=jnp.int32(n))


def learner_programs(config: Config, obs_size: int, action_size: int, steps: int = 2000,
                     num_seeds: int = 1) -> dict[str, tuple]:
    """{"critic": (fn, args), "actor": (fn, args)}: jitted blocks of `steps` critic steps and of
    `steps` steps of the vmapped learners' actor updates, as train.py runs them, and their inputs.

    With `num_seeds` > 1 every piece is vmapped over seeds as `jax.vmap(train)` runs it: that many
    critics (each on its own buffer) per step, and num_seeds * num_learners actors.
    """
    config = resolve(config, num_seeds)  # `auto` learner steps as a run of num_seeds has them
    key = jax.random.key(0)
    actor, critic_net = make_actor(config, action_size), make_critic(config)
    td3 = make_td3(config, actor, critic_net)
    seed_keys = jax.random.split(key, num_seeds)
    buffers = jax.jit(jax.vmap(lambda k: random_buffer(k, config, obs_size, action_size)))(
        seed_keys)  # every leaf [num_seeds, buffer_size, ...]
    obs, act = jnp.zeros((obs_size,)), jnp.zeros((action_size,))

    def init_seed(k):
        k_actor, k_learners, k_critic = jax.random.split(k, 3)
        learners = jax.vmap(lambda k: actor.init(k, obs))(
            jax.random.split(k_learners, config.num_learners))
        critic = td3.init_critic(critic_net.init(k_critic, obs, act))
        return actor.init(k_actor, obs), learners, critic

    actor_params, learners, critic = jax.jit(jax.vmap(init_seed))(seed_keys)
    num_steps = jnp.int32(steps)  # traced, as in train.py (a while loop, not a static scan)

    def critic_seed(c, b, a, n):
        return gradient_schedule.critic_block(td3, config, key, c, b, a, n, steps)[0]

    def actor_seed(a, c, b, n):
        keys = jax.random.split(key, config.num_learners)
        return jax.vmap(
            lambda k, p: gradient_schedule.actor_block(td3, config, k, p, c, b, n, steps)[0]
        )(keys, a)

    return {
        "critic": (jax.jit(jax.vmap(critic_seed, in_axes=(0, 0, 0, None))),
                   (critic, buffers, actor_params, num_steps)),
        "actor": (jax.jit(jax.vmap(actor_seed, in_axes=(0, 0, 0, None))),
                  (learners, critic.params, buffers, num_steps)),
    }


def learner_step_seconds(config: Config, obs_size: int, action_size: int, steps: int = 2000,
                         num_seeds: int = 1):
    """Seconds per critic step and per vmapped actor step (num_learners actors), as in train.py,
    and per iteration of an empty loop (`learner_programs`)."""
    programs = learner_programs(config, obs_size, action_size, steps, num_seeds)
    critic_fn, critic_args = programs["critic"]
    actor_fn, actor_args = programs["actor"]
    empty_fn = jax.jit(lambda x, n: jax.lax.fori_loop(0, n, lambda i, x: x + 1.0, x))
    critic_s = median_time(critic_fn, *critic_args, repeats=3) / steps
    actor_s = median_time(actor_fn, *actor_args, repeats=3) / steps
    empty_s = median_time(empty_fn, jnp.zeros(()), jnp.int32(steps), repeats=3) / steps
    return critic_s, actor_s, empty_s


def env_batch(config: Config, num_seeds: int = 1) -> int:
    """Envs in one physics step of a generation's rollout: population and evaluation, every seed."""
    return num_seeds * (config.pop_size + config.num_eval_episodes)


def phase_floors(env_s: float, critic_s: float, actor_s: float, config: Config,
                 actor_steps: int) -> dict[str, float]:
    """Seconds of the latency floor of each phase of a generation with `actor_steps` steps."""
    critic_steps = (actor_steps // config.num_learners) * config.num_learners
    return {
        "rollouts_s": config.episode_length * env_s,
        "critic_blocks_s": critic_steps * critic_s,
        "actor_blocks_s": actor_steps * actor_s,
    }


def generation_floor(env_s: float, critic_s: float, actor_s: float, config: Config,
                     actor_steps: int) -> float:
    """Seconds of the latency floor of one generation with `actor_steps` gradient steps."""
    return sum(phase_floors(env_s, critic_s, actor_s, config, actor_steps).values())


def measure(envs, backend: str, config: Config, parts=("env", "learner"),
            seeds=(1,)) -> list[dict]:
    rows = []
    learner = {}  # num_seeds -> (critic_s, actor_s, empty_s); the same sizes within a few inputs
    for num_seeds in seeds:
        batch = env_batch(config, num_seeds)
        for name in envs:
            env = env_from_config(with_warp_worlds(config.replace(env=name, backend=backend),
                                                   num_seeds))
            env_s = env_step_seconds(env, batch) if "env" in parts else float("nan")
            if "learner" in parts and num_seeds not in learner:
                learner[num_seeds] = learner_step_seconds(
                    config, observation_size(env), env.action_size, num_seeds=num_seeds)
            critic_s, actor_s, empty_s = learner.get(num_seeds, (float("nan"),) * 3)
            actor_steps = config.pop_size * config.episode_length
            gen_floor = generation_floor(env_s, critic_s, actor_s, config, actor_steps)
            rows.append({
                "env": name,
                "backend": backend,
                "seeds": num_seeds,
                "batch": batch,
                "env_step_ms": 1e3 * env_s,
                "critic_step_us": 1e6 * critic_s,
                "actor_step_us": 1e6 * actor_s,
                "empty_iter_us": 1e6 * empty_s,
                "gen_floor_s": gen_floor,
                "run_floor_s (1M)": gen_floor * config.total_steps / actor_steps,
            })
    return rows


COLUMNS = ["variant", "env", "backend", "seeds", "batch", "env_step_ms", "critic_step_us",
           "actor_step_us", "empty_iter_us", "gen_floor_s", "run_floor_s (1M)"]


def make_parser() -> argparse.ArgumentParser:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--envs", default="ant,halfcheetah,hopper")
    parser.add_argument("--backend", default="mjx")
    parser.add_argument("--loop-unroll", type=int, default=Config.loop_unroll,
                        help="gradient steps per loop iteration (default: the Config default)")
    parser.add_argument("--parts", default="env,learner")
    parser.add_argument("--seeds", default="1",
                        help="comma-separated num_seeds: every piece vmapped over that many seeds")
    parser.add_argument("--variants", default="default",
                        help="';'-separated sets of Config overrides (on top of --set), measured "
                             "one after another in this process, e.g. 'default;kernel_stages=2'")
    return parser


def main(argv=None):
    args = make_parser().parse_args(argv)
    config = Config(loop_unroll=args.loop_unroll, **parse_overrides(args.set))
    variants = parse_variants(args.variants)
    for _, changes in variants:  # every variant's values checked before anything compiles
        config.replace(**changes)
    print(header())
    print(f"loop_unroll={args.loop_unroll}" + "".join(f" {pair}" for pair in args.set))
    rows = []
    for label, changes in variants:
        for row in measure(args.envs.split(","), args.backend, config.replace(**changes),
                           args.parts.split(","), tuple(map(int, args.seeds.split(",")))):
            rows.append({"variant": label, **row})
            print(rows[-1], flush=True)
        write_json(args.json, {"rows": rows, "loop_unroll": args.loop_unroll, "set": args.set})
    print(table(rows, COLUMNS))
    return rows


if __name__ == "__main__":
    main()
