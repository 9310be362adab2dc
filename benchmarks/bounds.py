"""How far each phase of a generation stands from the machine: work per step against a card's peak.

For one step of each sequential phase (a critic step, a step of the vmapped learners' actor
updates, a vmapped physics step), XLA's cost analysis of the compiled step gives the floating
point operations and the bytes it moves. Against a named card's peaks that gives three bounds
per step: FLOPs at the FP32 peak (no tensor cores), FLOPs at the TF32 tensor-core peak (what
JAX's default matmul precision may use for float32 on such a card), and bytes at the memory
bandwidth. The bytes are counted on the backend that compiled the step: on a CPU XLA fuses less
than on a GPU, so they are an upper bound on the traffic of a GPU step. A phase's bound is a
step's times its steps per generation (10,000 critic steps, 10,000 actor steps, 1000 physics
steps for a 1000-step task). The kernel count is the number of fusions, dots and library calls one
step executes in the optimised program (`launches`): a while loop's body and condition count once
per iteration of its known trip count (Brax's substeps, MJX's line-search scan, a fori_loop), a
conditional its largest branch. On a GPU each is a launch; on a CPU it is only a proxy. A while
loop without a known trip count (MJX's Newton loop where the XML allows several iterations) is
counted once and marks the count as a lower bound (`kernels_exact`).

    python -m benchmarks.bounds --envs ant --seeds 1,10 --card h100

XLA's cost analysis (the FLOPs and bytes) counts a loop's body once: the physics step's FLOPs and
bytes are those of one substep, a lower bound, and far from the step's time either way (a CPU
also draws random numbers in 5-round loops, which carry no matmul work). The card's peaks are
the vendor's dense numbers.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp

from benchmarks.common import (
    benchmark_parser,
    card_name,
    header,
    parse_overrides,
    table,
    write_json,
)
from benchmarks.floor import random_buffer
from cemrl_jax import Config, replay
from cemrl_jax.envs import env_from_config, observation_size
from cemrl_jax.networks import make_actor, make_critic
from cemrl_jax.td3 import make_td3

# Vendor peaks (dense): FP32 FLOP/s without tensor cores, TF32 tensor-core FLOP/s, bytes/s.
CARDS = {
    "h100": ("NVIDIA H100 SXM (FP32 67, TF32 495 TFLOP/s; HBM3 3.35 TB/s)", 67e12, 495e12, 3.35e12),
    "h200": ("NVIDIA H200 SXM (FP32 67, TF32 495 TFLOP/s; HBM3e 4.8 TB/s)", 67e12, 495e12, 4.8e12),
}


def cost(fn, *args) -> dict:
    """FLOPs, bytes accessed and kernel count of `fn(*args)` as compiled for this backend."""
    compiled = jax.jit(fn).lower(*args).compile()
    analysis = compiled.cost_analysis()
    if isinstance(analysis, list):  # older jax: one dict per program
        analysis = analysis[0]
    kernels, exact = launches(compiled.as_text())
    return {"flops": float(analysis.get("flops", 0.0)),
            "bytes": float(analysis.get("bytes accessed", 0.0)), "kernels": kernels,
            "kernels_exact": exact}


_COMPUTATION = re.compile(r"^(ENTRY )?%?([\w.\-]+) \(.*\{$")
_KERNEL = re.compile(r"= \S+ (?:fusion|custom-call|dot|convolution)\(")
_WHILE = re.compile(r" while\(.*condition=%?([\w.\-]+), body=%?([\w.\-]+)")
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')
_BRANCHES = re.compile(r" conditional\(.*branch_computations=\{([^}]*)\}")
_CALL = re.compile(r" call\(.*to_apply=%?([\w.\-]+)")


def launches(hlo_text: str) -> tuple[int, bool]:
    """(kernels, exact): the kernels one execution of an optimised HLO module (`as_text()` of a
    compiled program) runs, from its entry: each fusion, dot, convolution and custom call once; a
    while loop's condition and body once per iteration of its known trip count (plus the final
    condition); a conditional's largest branch; a call its callee. Fused computations are one
    kernel each and are not entered. `exact` is False when some while loop has no known trip
    count (its body and condition are then counted once) or a conditional's branches differ."""
    bodies: dict[str, list[str]] = {}
    entry, name = None, None
    for line in hlo_text.splitlines():
        if name is None:
            match = _COMPUTATION.match(line)
            if match:
                name = match.group(2)
                bodies[name] = []
                entry = name if match.group(1) else entry
        elif line == "}":
            name = None
        else:
            bodies[name].append(line)
    if entry is None:
        raise ValueError("no ENTRY computation in this HLO text")
    memo: dict[str, tuple[int, bool]] = {}

    def count(computation: str) -> tuple[int, bool]:
        if computation in memo:
            return memo[computation]
        total, exact = 0, True
        for line in bodies[computation]:
            if _KERNEL.search(line):
                total += 1
            elif match := _WHILE.search(line):
                (cond, cond_exact), (body, body_exact) = map(count, match.groups())
                trip = _TRIP.search(line)
                n = int(trip.group(1)) if trip else 1
                total += n * (cond + body) + (cond if trip else 0)
                exact = exact and cond_exact and body_exact and trip is not None
            elif match := _BRANCHES.search(line):
                branches = [count(b.strip().lstrip("%")) for b in match.group(1).split(",")]
                total += max(k for k, _ in branches)
                exact = exact and all(e for _, e in branches) and len({k for k, _ in branches}) == 1
            elif match := _CALL.search(line):
                k, e = count(match.group(1))
                total, exact = total + k, exact and e
        memo[computation] = (total, exact)
        return total, exact

    return count(entry)


def learner_steps(config: Config, obs_size: int, action_size: int, num_seeds: int):
    """(critic step, actor step) functions and their arguments, `num_seeds` wide, as train runs
    them: one critic per seed; num_learners actors per seed against that seed's critic."""
    actor, critic_net = make_actor(config, action_size), make_critic(config)
    td3 = make_td3(config, actor, critic_net)
    keys = jax.random.split(jax.random.key(0), num_seeds)
    obs, act = jnp.zeros((obs_size,)), jnp.zeros((action_size,))
    small = config.replace(buffer_size=10 * config.batch_size)  # sampling cost is per batch

    def init(k):
        k_buf, k_act, k_crit = jax.random.split(k, 3)
        buffer = random_buffer(k_buf, small, obs_size, action_size)
        learners = jax.vmap(lambda kk: td3.init_actor(actor.init(kk, obs)))(
            jax.random.split(k_act, config.num_learners))
        return buffer, learners, td3.init_critic(critic_net.init(k_crit, obs, act))

    buffers, learners, critics = jax.jit(jax.vmap(init))(keys)
    one_actor = jax.tree.map(lambda x: x[:, 0], learners.params)

    def critic_step(k, critic, buffer, actor_params):
        k_batch, k_noise = jax.random.split(k)
        batch = replay.sample(k_batch, buffer, config.batch_size)
        return td3.update_critic(k_noise, critic, actor_params, batch)[0]

    def actor_step(k, learners, critic_params, buffer):
        def one(kk, learner):
            batch = replay.sample(kk, buffer, config.batch_size)
            return td3.update_actor(learner, critic_params, batch)[0]

        return jax.vmap(one)(jax.random.split(k, config.num_learners), learners)

    critic = (jax.vmap(critic_step), (keys, critics, buffers, one_actor))
    actors = (jax.vmap(actor_step), (keys, learners, critics.params, buffers))
    return critic, actors


def physics_step(env, batch: int):
    key = jax.random.key(0)
    states = jax.vmap(env.reset)(jax.random.split(key, batch))
    actions = jax.random.uniform(key, (batch, env.action_size), minval=-1, maxval=1)
    return jax.vmap(env.step), (states, actions)


def rows_for(config: Config, seeds: int, card) -> list[dict]:
    name, peak_fp32, peak_tf32, peak_bw = card
    env = env_from_config(config)
    obs_size, action_size = observation_size(env), env.action_size
    (critic_fn, critic_args), (actor_fn, actor_args) = learner_steps(
        config, obs_size, action_size, seeds)
    batch = seeds * (config.pop_size + config.num_eval_episodes)
    phys_fn, phys_args = physics_step(env, batch)
    steps_per_gen = config.pop_size * config.episode_length  # counted steps ~ actor steps
    phases = [
        (f"critic step ({seeds} critic(s))", critic_fn, critic_args, steps_per_gen),
        (f"actor step ({seeds * config.num_learners} learners)", actor_fn, actor_args,
         steps_per_gen),
        (f"physics step ({batch} envs)", phys_fn, phys_args, config.episode_length),
    ]
    rows = []
    for phase, fn, args, steps in phases:
        c = cost(fn, *args)
        fp32, tf32, traffic = (c["flops"] / peak_fp32, c["flops"] / peak_tf32, c["bytes"] / peak_bw)
        rows.append({
            "env": config.env, "seeds": seeds, "phase": phase,
            "MFLOP/step": round(c["flops"] / 1e6, 2), "MB/step": round(c["bytes"] / 1e6, 3),
            "kernels": c["kernels"] if c["kernels_exact"] else f">={c['kernels']}",
            "fp32_us": round(fp32 * 1e6, 3),
            "tf32_us": round(tf32 * 1e6, 3), "traffic_us": round(traffic * 1e6, 3),
            "steps/gen": steps, "fp32_s/gen": round(fp32 * steps, 4), "card": name,
        })
    return rows


def main(argv=None):
    parser = benchmark_parser(__doc__)
    parser.add_argument("--envs", default="ant")
    parser.add_argument("--seeds", default="1,10")
    parser.add_argument("--card", default="h100", choices=sorted(CARDS))
    args = parser.parse_args(argv)
    print(header())
    print(f"kernels counted on: {card_name()}")
    rows = []
    for env in args.envs.split(","):
        config = Config(env=env, **parse_overrides(args.set))
        for seeds in map(int, args.seeds.split(",")):
            rows += rows_for(config, seeds, CARDS[args.card])
            print(rows[-3:], flush=True)
    print(table(rows, ["env", "seeds", "phase", "MFLOP/step", "MB/step", "kernels", "fp32_us",
                       "tf32_us", "traffic_us", "steps/gen", "fp32_s/gen"]))
    print(f"card peaks: {CARDS[args.card][0]}")
    write_json(args.json, {"rows": rows})


if __name__ == "__main__":
    main()
