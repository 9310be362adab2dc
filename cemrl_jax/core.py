"""The framework every algorithm is written against; it imports no algorithm.

- `Trainer`: what an algorithm builds from a `Config`: pure `init(key)` and `step(state)` (one
  generation, or one round of a baseline), with `total_steps` and `generation` in every state;
- `fori_loop`: the gradient loops, unrolled `config.loop_unroll` steps per while iteration;
- `setup` and `play`: an algorithm's environment, networks and TD3 steps, and its episodes of
  a generation as one vmapped batch (deterministic, noisy or uniformly random, some inactive);
- `metrics_header`: the columns every algorithm logs first, the same way;
- `final_evaluation`: the run's last row, the final policy evaluated once the budget is reached;
- `within_budget` / `step_within_budget` / `make_train`: the one budget rule (a seed runs while
  its counted steps are below `total_steps`; the generation that crosses it completes; a seed
  past it is frozen), used by `make_train` and by the runner's driver alike.

Core pieces take a `Config` rather than explicit arguments: every algorithm reads a different
subset of the same flat, validated settings, and passing the one frozen object keeps the
signatures short and the jit-static values in one hashable place. The pure pieces below
(`fori_loop`, `take`, `play`) take explicit arguments, as they do not need the rest.

Brax is imported only where an environment is made (`setup`), so importing this module (and every
algorithm built on it) does not import Brax.
"""

from __future__ import annotations

import inspect
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from cemrl_jax.config import Config
from cemrl_jax.networks import Actor, Critic, make_actor, make_critic
from cemrl_jax.rollout import Episode, rollout_batch
from cemrl_jax.td3 import TD3, make_td3

if TYPE_CHECKING:
    from brax.envs.base import Env

Params = Any
Metrics = dict[str, jax.Array]


class Trainer(NamedTuple):
    init: Any  # (key) -> state, with `total_steps` and `generation` ([] int32) fields
    # (state) -> (state, Metrics): one whole generation (or round). It may take a second
    # argument, `active` ([] bool, traced, default True): False when the caller discards the
    # result (a seed past its budget, vmapped with seeds that are not), so that it can skip its
    # work (no episode, no gradient step); `step_of` passes it only to a step that takes it.
    step: Any
    env: Env
    actor: Actor
    obs_size: int  # env's observation size (traced once here: Brax's property runs reset)
    # (state) -> (state, Metrics): the policy the state deploys, evaluated once the budget is
    # reached (neither counted nor stored); `final_evaluation` makes it the last row.
    # None: the last row is the crossing generation's.
    final_eval: Any = None


# --- pytrees of parameters ---------------------------------------------------------------------


def take(tree: Params, index) -> Params:
    """`tree[index]` on every leaf."""
    return jax.tree.map(lambda x: x[index], tree)


def broadcast(tree: Params, num: int) -> Params:
    """`num` copies of one pytree along a new leading axis."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (num, *x.shape)), tree)


def concat(*trees: Params) -> Params:
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)


# --- gradient loops -----------------------------------------------------------------------------


def fori_loop(num_steps, body, carry, unroll: int = 1):
    """`lax.fori_loop(0, num_steps, body, carry)` with `unroll` steps per while iteration.

    `num_steps` is traced (it is data-dependent). A first loop runs num_steps // unroll
    iterations of `unroll` steps, a second the num_steps % unroll steps left, one an iteration:
    the steps of the plain loop, in its order, with no step masked out. Fewer iterations mean
    fewer loop-condition round trips on the GPU, and no select over the carry after each step
    (a hand-written kernel's outputs could not fuse one, and it would keep the old carry alive,
    so XLA would copy every buffer a kernel updates in place).
    """
    if unroll == 1:
        return jax.lax.fori_loop(0, num_steps, body, carry)

    def chunk(c, carry):
        for j in range(unroll):
            carry = body(c * unroll + j, carry)
        return carry

    full = num_steps // unroll
    carry = jax.lax.fori_loop(0, full, chunk, carry)
    return jax.lax.fori_loop(full * unroll, num_steps, body, carry)


# --- environment, networks, episodes -----------------------------------------------------------


class Setup(NamedTuple):
    """What a trainer is built from."""

    env: Env
    obs_size: int
    action_size: int
    actor: Actor
    critic: Critic
    td3: TD3  # DDPG losses where the algorithm keeps one critic (cem_ddpg, erl)


def setup(config: Config) -> Setup:
    """The environment, networks and TD3 steps of a run; the memory check runs first."""
    from cemrl_jax.envs import env_from_config, observation_size  # Brax, where envs are made
    from cemrl_jax.memory import check_fits

    env = env_from_config(config)
    obs_size, action_size = observation_size(env), env.action_size  # no eager reset
    check_fits(config, obs_size, action_size)  # fail before compiling, not with an OOM
    actor, critic = make_actor(config, action_size), make_critic(config)
    return Setup(env, obs_size, action_size, actor, critic, make_td3(config, actor, critic))


@struct.dataclass
class _Behaviour:
    actor: Params  # the actor's parameters
    random: jax.Array  # [] bool: uniformly random actions instead of the actor's


def play(
    key: jax.Array,
    env: Env,
    actor: Actor,
    episode_length: int,
    params: Params,
    noise: jax.Array | None = None,
    random: jax.Array | None = None,
    active: jax.Array | None = None,
) -> Episode:
    """B episodes in one batch (`rollout_batch`); each action is clip(pi(s) + noise_t, -max, max).

    Args:
      params: every leaf [B, ...], one actor per episode.
      noise: [B, episode_length, action_size] additive action noise; None: deterministic.
      random: [B] bool: play uniformly random actions in [-max, max] instead (start steps);
        None: never.
      active: [B] bool: episodes to play; the others are empty (see `rollout_batch`).
    Returns:
      `Episode`, every leaf [B, ...]; the actions stored are the ones played.
    """
    max_action = actor.max_action
    num = jax.tree.leaves(params)[0].shape[0]
    key_reset, key_uniform = jax.random.split(key)
    keys = jax.random.split(key_reset, num)
    if noise is None and random is None:
        return rollout_batch(keys, env, actor.apply, params, episode_length, active=active)
    shape = (num, episode_length, actor.action_size)
    noise = jnp.zeros(shape) if noise is None else noise
    if random is None:
        random, uniform = jnp.zeros((num,), bool), jnp.zeros(shape)
    else:
        uniform = jax.random.uniform(key_uniform, shape, minval=-max_action, maxval=max_action)

    def policy(behaviour: _Behaviour, obs, inputs_t):
        noise_t, uniform_t = inputs_t
        action = jnp.clip(actor.apply(behaviour.actor, obs) + noise_t, -max_action, max_action)
        return jnp.where(behaviour.random, uniform_t, action)

    behaviour = _Behaviour(actor=params, random=random)  # every leaf [B, ...]
    return rollout_batch(keys, env, policy, behaviour, episode_length, (noise, uniform), active)


# --- metrics ------------------------------------------------------------------------------------


def metrics_header(state, eval_env_steps: jax.Array, eval_returns: jax.Array) -> Metrics:
    """The first columns of every algorithm's row, from the state after the generation.

    eval_env_steps: [] counted steps at which the evaluated policy was formed;
    eval_returns: [...] the returns of its evaluation episodes.
    """
    return {
        "generation": state.generation,
        "env_steps": state.total_steps,
        "eval_env_steps": eval_env_steps,
        "eval_return": eval_returns.mean(),
        "eval_return_std": eval_returns.std(),
    }


# fold_in data of the final evaluation's key: its own stream, far from split's counters.
FINAL_EVAL_STREAM = 0x7FFF_FFFF


def final_evaluation(trainer: Trainer, state, row_shapes: dict) -> tuple[Any, Metrics]:
    """The run's last row: `trainer.final_eval(state)` once the budget is reached.

    The row has every column of a generation's row (`row_shapes`, so that it stacks with them):
    what the evaluation measured; `generation` and `env_steps` as after the last generation;
    `eval_env_steps` = `env_steps`, since the policy evaluated is the final one; `final_eval`
    True. Every other column was not measured in this row: NaN (floats), 0 or False.
    """
    state, measured = trainer.final_eval(state)
    unknown = sorted(set(measured) - set(row_shapes))
    if unknown:
        raise ValueError(f"final_eval measured {unknown}, which a generation's row lacks")

    def unmeasured(s):
        if jnp.issubdtype(s.dtype, jnp.inexact):
            return jnp.full(s.shape, jnp.nan, s.dtype)
        return jnp.zeros(s.shape, s.dtype)

    row = {name: unmeasured(s) for name, s in row_shapes.items()}
    counters = {
        "generation": state.generation,
        "env_steps": state.total_steps,
        "eval_env_steps": state.total_steps,
    }
    for name, value in {**counters, **measured}.items():
        if name in row:
            row[name] = jnp.asarray(value, row[name].dtype).reshape(row[name].shape)
    row["final_eval"] = jnp.bool_(True)
    return state, row


# --- the budget ---------------------------------------------------------------------------------


def step_of(trainer: Trainer):
    """`(state, active) -> (state, Metrics)`: `trainer.step`, told whether its result is kept
    if it takes an `active` argument (the built-in algorithms), else called with the state
    alone (an algorithm registered from outside that does not)."""
    step = trainer.step
    params = inspect.signature(step).parameters
    if "active" in params or len(params) >= 2:
        return step
    return lambda state, active: step(state)


def within_budget(state, budget) -> jax.Array:
    """[] bool: the seed has counted fewer than `budget` steps, so it plays another generation."""
    return state.total_steps < budget


def step_within_budget(step, state, budget) -> tuple[Any, Metrics, jax.Array]:
    """One generation of a seed within the budget; a seed past it keeps its state (zero metrics).

    `step`: `(state, active) -> (state, Metrics)` (`step_of`); a seed past the budget runs it
    with `active` False, so its episodes never hold a batch vmapped over seeds.

    Returns (state, metrics, active): `active` [] bool says the generation ran.

    Written as a select, not a `lax.cond`: the driver vmaps this over seeds, where `active` is
    batched and a cond becomes a select of both branches anyway, but one that first broadcasts
    every constant the step closes over (the physics model among them) over the seeds; MuJoCo
    Warp's `custom_vmap` refuses a batched model.
    """
    active = within_budget(state, budget)
    new_state, metrics = step(state, active)  # a finished seed's episodes never hold the batch
    new_state = jax.tree.map(lambda new, old: jnp.where(active, new, old), new_state, state)
    metrics = jax.tree.map(lambda m: jnp.where(active, m, jnp.zeros_like(m)), metrics)
    return new_state, metrics, active


def make_train(config: Config, trainer: Trainer):
    """`train(key) -> (final_state, metrics)`: `trainer` until `config.total_steps` counted steps.

    `metrics` holds one row per generation and, once the budget is reached, the final
    evaluation's row (`final_evaluation`: `final_eval` True, right after the last generation's),
    every leaf `[config.generation_bound + 1]`; rows where `metrics["valid"]` is false were never
    reached. Works under `jax.jit(jax.vmap(train))(keys)`.
    """
    max_generations = config.generation_bound
    num_rows = max_generations + 1
    step = step_of(trainer)

    def train(key: jax.Array):
        state = trainer.init(key)
        row_shapes = jax.eval_shape(trainer.step, state)[1]
        log = jax.tree.map(lambda s: jnp.zeros((num_rows, *s.shape), s.dtype), row_shapes)
        log["valid"] = jnp.zeros((num_rows,), bool)
        log["final_eval"] = jnp.zeros((num_rows,), bool)

        def running(carry):
            state, _ = carry
            return within_budget(state, config.total_steps) & (state.generation < max_generations)

        def write(log, row, metrics):
            metrics = {**metrics, "valid": jnp.bool_(True)}
            return jax.tree.map(lambda column, x: column.at[row].set(x), log, metrics)

        def generation(carry):
            state, log = carry
            row = state.generation
            # Under vmap a finished seed runs the body too (its result discarded): let it idle.
            state, metrics = step(state, running(carry))
            return state, write(log, row, {**metrics, "final_eval": jnp.bool_(False)})

        state, log = jax.lax.while_loop(running, generation, (state, log))
        if trainer.final_eval is None:
            return state, log

        # Evaluated, then kept only if the budget was reached (not a `lax.cond`: under vmap it
        # would run both branches anyway, and MuJoCo Warp's batching fails inside one).
        reached = ~within_budget(state, config.total_steps)
        evaluated, row = final_evaluation(trainer, state, row_shapes)
        new = (evaluated, write(log, state.generation, row))
        return jax.tree.map(lambda a, b: jnp.where(reached, a, b), new, (state, log))

    return train
