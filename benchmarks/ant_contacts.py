"""CEM's first population on ant: how long its actors stay up on Brax's ant, where only the four
feet collide with the floor, against Gymnasium's Ant-v4 (MuJoCo), where every geom does.

Both tasks end an episode once the torso leaves z in [0.2, 1.0]. Brax's `ant.xml` gives every
geom `contype="0" conaffinity="0"` but the feet, so a sagging ant's torso (a sphere of radius
0.25) sinks through the floor and ends the episode; in Gym's XML the torso rests on the floor at
z ~ 0.25 and the ant keeps its +1 a step. For each `--inits` seed, the paper's actor (400-300
tanh, PyTorch's initialisation) is CEM's mean, `make_cem(...).ask` samples the population
(sigma_init 1e-3 as a variance, the reference's), and every actor plays one episode from the
same task's reset; the table gives the mean actor's episode and how many of the population
reach 1000 steps. Gym's rows need `pip install "gymnasium[mujoco]"` (not a dependency of this
project); Ant-v4 observes 27 numbers as Brax's ant does, `gym_contact_forces` the 111 of
Ant-v2, which the paper ran.

    python -m benchmarks.ant_contacts --inits 4
    python -m benchmarks.ant_contacts --tasks brax --solver 10,50   # a converged solver
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import benchmark_parser, header, table, write_json
from cemrl_jax.cem import make_cem
from cemrl_jax.config import Config
from cemrl_jax.envs import make_env
from cemrl_jax.networks import make_actor

EPISODE = 1000
TASKS = ("brax", "gym", "gym_contact_forces")


def population(config: Config, obs_size: int, seed: int):
    """[pop_size, ...] actor parameters: CEM's first sample around a freshly initialised mean,
    the mean itself in slot 0; and the actor's apply."""
    actor = make_actor(config, 8)
    key_init, key_ask = jax.random.split(jax.random.key(seed))
    mean = actor.init(key_init, jnp.zeros(obs_size))
    cem = make_cem(config)
    pop = cem.ask(key_ask, cem.init(mean))
    return jax.tree.map(lambda p, m: p.at[0].set(m), pop, mean), actor.apply


def brax_episodes(pop, apply, seed: int, solver: tuple[int, int] = (0, 0)):
    """(returns, steps) [pop_size] of one episode each on Brax's ant (MJX), its solver limits
    `solver` (0: Brax's, 1 Newton and 4 line-search iterations)."""
    env = make_env("ant", "mjx", *solver)
    size = jax.tree.leaves(pop)[0].shape[0]
    act = jax.vmap(apply)

    @jax.jit
    def run(keys):
        def step(carry, _):
            state, ret, steps, alive = carry
            state = jax.vmap(env.step)(state, act(pop, state.obs))
            ret, steps = ret + alive * state.reward, steps + alive
            return (state, ret, steps, alive * (1.0 - state.done)), None

        state = jax.vmap(env.reset)(keys)
        init = (state, jnp.zeros(size), jnp.zeros(size), jnp.ones(size))
        return jax.lax.scan(step, init, None, length=EPISODE)[0][1:3]

    ret, steps = run(jax.random.split(jax.random.key(seed), size))
    return np.asarray(ret), np.asarray(steps, int)


def gym_episodes(pop, apply, seed: int, contact_forces: bool):
    """(returns, steps) [pop_size] of one episode each on Gymnasium's Ant-v4."""
    try:
        import gymnasium
    except ImportError as e:
        raise SystemExit('the gym rows need gymnasium: pip install "gymnasium[mujoco]"') from e
    env = gymnasium.make("Ant-v4", use_contact_forces=contact_forces)
    act = jax.jit(apply)
    size = jax.tree.leaves(pop)[0].shape[0]
    returns, lengths = np.zeros(size), np.zeros(size, int)
    for i in range(size):
        params = jax.tree.map(lambda p, i=i: p[i], pop)
        obs, _ = env.reset(seed=seed * size + i)
        while lengths[i] < EPISODE:
            obs, reward, terminated, truncated, _ = env.step(np.asarray(act(params, obs)))
            returns[i] += reward
            lengths[i] += 1
            if terminated or truncated:
                break
    return returns, lengths


def main(argv=None):
    parser = benchmark_parser(__doc__, overrides=None)
    parser.add_argument("--inits", type=int, default=4, help="initial mean actors (seeds)")
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--solver", default="0,0",
                        help="Brax's solver_iterations,solver_ls_iterations (0: as Brax loads ant)")
    args = parser.parse_args(argv)
    config = Config(env="ant")
    solver = tuple(int(v) for v in args.solver.split(","))
    rows = []
    for task in args.tasks.split(","):
        obs_size = 111 if task == "gym_contact_forces" else 27
        for seed in range(args.inits):
            pop, apply = population(config, obs_size, seed)
            if task == "brax":
                ret, steps = brax_episodes(pop, apply, seed, solver)
            else:
                ret, steps = gym_episodes(pop, apply, seed, task == "gym_contact_forces")
            rows.append({
                "task": task if task != "brax" or solver == (0, 0) else f"brax {solver}",
                "init": seed, "mean_return": float(ret[0]),
                "mean_steps": int(steps[0]),
                "population_at_1000": f"{int((steps[1:] >= EPISODE).sum())}/{len(steps) - 1}",
                "population_median_steps": float(np.median(steps[1:])),
                "population_best": float(ret[1:].max()),
            })
            print(rows[-1], flush=True)
    print(header())
    print(table(rows, list(rows[0])))
    write_json(args.json, {"rows": rows})


if __name__ == "__main__":
    main()
