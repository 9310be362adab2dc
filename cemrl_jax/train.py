"""CEM-RL (Pourchot & Sigaud, ICLR 2019, Algorithm 1) as one jitted generation step.

One generation, all on device, no host round-trip:
  1. ask     sample the population from N(mean, diag(var)), mirrored pairs (cem.ask);
  2. learn   if counted steps > start_steps: with actor_steps = the previous generation's counted
             steps, critic block i (actor_steps // num_learners critic steps, target actions from
             learner i as sampled) runs for i = 0..L-1 in turn, keeping a critic snapshot after
             each; then all L actor blocks (actor_steps steps each, fresh Adam, loss -Q1) run at
             once, vmapped, learner i against snapshot i. This is exactly the reference's
             sequential loop, since actor steps never touch the critic (tests/test_schedule.py);
  3. play    every individual plays one deterministic episode (its return is its fitness) in one
             vmapped batch together with `num_eval_episodes` episodes of the mean actor;
  4. store   the population's valid transitions enter the replay buffer; they count as steps;
  5. tell    the top num_elites by fitness give the new mean and variance (cem.tell).

The evaluated mean actor is the one that generated this population, i.e. the mean formed at
`total_steps` counted steps before this generation; metrics log it against those steps
(`eval_env_steps`). Evaluation steps are neither counted nor stored, as in the reference. Once
the budget is reached, the final mean (after the last `tell`, the one the reference scores last)
is evaluated once more, uncounted: the last row, at the final step count (`final_evaluation`,
used by `make_train` and by the runner alike).

`metrics["play_steps"]` is the number of time steps the play batch ran: the longest of its
episodes, since the batch stops once every episode has ended (`rollout_batch`).

Variants (off by default): `importance_mixing` refills the CEM-only slots by the paper's
Algorithm 2 (cemrl_jax.importance_mixing); reused individuals keep their fitness and sit out the
play batch as inactive slots (`rollout_batch(active=...)`): nothing of theirs is counted, scored
or stored, and they never keep the batch running (`metrics["num_reused"]`). Under vmap an
inactive slot is still stepped along with the others (the batch has a fixed shape), so reuse
saves physics time only where the reused episodes would have outlasted every played one.
`action_noise` adds one episode per
learner with Gaussian action noise to the play batch; it is stored first and counted, and its
return is logged (`noisy_return`) but is no fitness.

`make_trainer(config)` returns pure `init(key)` and `step(state)`; `make_train(config)` returns
`train(key)`, the whole run as one `lax.while_loop`, usable as `jax.jit(jax.vmap(train))(keys)`.
Library code never calls `jax.jit`: the caller chooses the jit boundary.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from brax.envs.base import Env
from flax import struct

from cemrl_jax import cem as cem_lib
from cemrl_jax import guards, replay
from cemrl_jax import importance_mixing as mixing_lib
from cemrl_jax.config import Config
from cemrl_jax.envs import env_from_config, observation_size
from cemrl_jax.memory import check_fits
from cemrl_jax.networks import Actor, make_actor, make_critic
from cemrl_jax.rollout import Episode, rollout_batch
from cemrl_jax.td3 import TD3, CriticState, make_td3

Params = Any
Metrics = dict[str, jax.Array]


@struct.dataclass
class TrainState:
    cem: cem_lib.CEMState
    critic: CriticState | None  # None for algo=cem
    replay: replay.ReplayState | None  # None for algo=cem
    key: jax.Array
    total_steps: jax.Array  # [] int32 counted env steps so far
    actor_steps: jax.Array  # [] int32 counted env steps of the previous generation
    generation: jax.Array  # [] int32 generations completed
    mixing: mixing_lib.MixingState | None = None  # importance_mixing's archive, else None


class Trainer(NamedTuple):
    init: Any  # (key) -> TrainState
    step: Any  # (TrainState) -> (TrainState, Metrics): one whole generation
    env: Env
    actor: Actor
    obs_size: int  # env's observation size (traced once here: Brax's property runs reset)
    # (TrainState) -> (TrainState, Metrics): the policy the state deploys, evaluated once the
    # budget is reached (neither counted nor stored); `final_evaluation` makes it the last row.
    # None: the last row is the crossing generation's.
    final_eval: Any = None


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


def _take(tree: Params, index) -> Params:
    return jax.tree.map(lambda x: x[index], tree)


def fori_loop(num_steps, body, carry, unroll: int = 1):
    """`lax.fori_loop(0, num_steps, body, carry)` with `unroll` steps per while iteration.

    `num_steps` is traced (it is data-dependent). Each while iteration runs `unroll` steps and
    keeps a step's result only where its index is < num_steps, so the result is exactly that of
    the plain loop; fewer iterations mean fewer loop-condition round trips on the GPU.
    """
    if unroll == 1:
        return jax.lax.fori_loop(0, num_steps, body, carry)

    def chunk(c, carry):
        for j in range(unroll):
            i = c * unroll + j
            keep = i < num_steps
            new = body(i, carry)
            carry = jax.tree.map(lambda a, b, keep=keep: jnp.where(keep, a, b), new, carry)
        return carry

    return jax.lax.fori_loop(0, (num_steps + unroll - 1) // unroll, chunk, carry)


def critic_block(
    td3: TD3, config: Config, key, critic: CriticState, buffer, actor_params, num_steps
) -> tuple[CriticState, jax.Array]:
    """`num_steps` critic updates with target actions from one learner; returns the mean loss."""

    def body(_, carry):
        critic, key, loss_sum = carry
        key, key_batch, key_noise = jax.random.split(key, 3)
        batch = replay.sample(key_batch, buffer, config.batch_size)
        critic, loss = td3.update_critic(key_noise, critic, actor_params, batch)
        return critic, key, loss_sum + loss

    init = (critic, key, jnp.zeros(()))
    critic, _, loss_sum = fori_loop(num_steps, body, init, config.loop_unroll)
    return critic, loss_sum / jnp.maximum(num_steps, 1)


def actor_block(
    td3: TD3, config: Config, key, actor_params, critic_params, buffer, num_steps
) -> tuple[Params, jax.Array]:
    """`num_steps` actor updates from a fresh Adam against a fixed critic; returns the mean loss."""

    def body(_, carry):
        actor, key, loss_sum = carry
        key, key_batch = jax.random.split(key)
        batch = replay.sample(key_batch, buffer, config.batch_size)
        actor, loss = td3.update_actor(actor, critic_params, batch)
        return actor, key, loss_sum + loss

    init = (td3.init_actor(actor_params), key, jnp.zeros(()))
    actor, _, loss_sum = fori_loop(num_steps, body, init, config.loop_unroll)
    return actor.params, loss_sum / jnp.maximum(num_steps, 1)


def gradient_phase(
    td3: TD3, config: Config, key, learners, critic: CriticState, buffer, actor_steps
) -> tuple[Params, CriticState, Metrics]:
    """The reference schedule for `learners` (every leaf [num_learners, ...]).

    Critic blocks run one learner after another (a `lax.scan`); the actor blocks then run at the
    same time (`jax.vmap`), learner i against the critic snapshot taken after block i.
    """
    num_learners = config.num_learners
    key_critic, key_actor = jax.random.split(key)
    num_critic_steps = actor_steps // num_learners

    def one_critic_block(critic, inputs):
        key_i, actor_i = inputs
        critic, loss = critic_block(td3, config, key_i, critic, buffer, actor_i, num_critic_steps)
        return critic, (critic.params, loss)

    critic, (snapshots, critic_losses) = jax.lax.scan(
        one_critic_block, critic, (jax.random.split(key_critic, num_learners), learners)
    )  # snapshots: every leaf [num_learners, num_critics, ...]
    trained, actor_losses = jax.vmap(
        lambda k, a, c: actor_block(td3, config, k, a, c, buffer, actor_steps)
    )(jax.random.split(key_actor, num_learners), learners, snapshots)
    metrics = {
        "critic_loss": critic_losses.mean(),
        "actor_loss": actor_losses.mean(),
        "critic_steps": num_critic_steps * num_learners,
        "actor_steps": actor_steps,
    }
    return trained, critic, metrics


def fitness_metrics(config: Config, fitness: jax.Array, num_learners: int) -> Metrics:
    """Population columns of the reference log (fitness [pop_size])."""
    top_half = jnp.sort(fitness)[::-1][: config.pop_size // 2]
    metrics = {
        "fitness_mean": fitness.mean(),
        "fitness_max": fitness.max(),
        "fitness_top_half": top_half.mean(),
    }
    if num_learners > 0:
        metrics["fitness_learners"] = fitness[:num_learners].mean()
    if num_learners < config.pop_size:
        metrics["fitness_cem"] = fitness[num_learners:].mean()
    return metrics


def _batch_active(pop_active: jax.Array | None, num_more: int) -> jax.Array | None:
    """`rollout_batch`'s active flags: the population's, then `num_more` active episodes."""
    if pop_active is None:
        return None
    return jnp.concatenate([pop_active, jnp.ones((num_more,), bool)])


def play(
    config: Config,
    env: Env,
    actor: Actor,
    key,
    pop_params: Params,
    mean_params: Params,
    pop_active: jax.Array | None = None,
) -> tuple[Episode, Episode]:
    """The population's episodes and the mean actor's evaluation episodes, in one vmapped batch.

    `pop_active` [pop_size] bool (None: all): an inactive individual's episode is empty (length
    0, return 0, nothing valid; see `rollout_batch`). Returns (population episodes, evaluation
    episodes), every leaf [pop_size | num_eval, ...].
    """
    pop_size, num_eval = config.pop_size, config.num_eval_episodes
    eval_params = jax.tree.map(lambda m: jnp.broadcast_to(m, (num_eval, *m.shape)), mean_params)
    batch_params = jax.tree.map(lambda p, e: jnp.concatenate([p, e]), pop_params, eval_params)
    keys = jax.random.split(key, pop_size + num_eval)
    active = _batch_active(pop_active, num_eval)
    length = config.episode_length
    episodes = rollout_batch(keys, env, actor.apply, batch_params, length, active=active)
    # every leaf [pop_size + num_eval, episode_length, ...]
    return _take(episodes, slice(0, pop_size)), _take(episodes, slice(pop_size, None))


def play_noisy(
    config: Config,
    env: Env,
    actor: Actor,
    key,
    pop_params: Params,
    mean_params: Params,
    learner_params: Params,
    pop_active: jax.Array | None = None,
) -> tuple[Episode, Episode, Episode]:
    """`play` plus one episode per learner with Gaussian action noise, in the same batch.

    Returns (population, evaluation, noisy) episodes; every leaf [pop_size | num_eval | L, ...].
    The noisy actions, clip(pi(s) + N(0, action_noise_std^2)), are the ones played and stored.
    """
    pop_size, num_eval, length = config.pop_size, config.num_eval_episodes, config.episode_length
    num_noisy = jax.tree.leaves(learner_params)[0].shape[0]
    eval_params = jax.tree.map(lambda m: jnp.broadcast_to(m, (num_eval, *m.shape)), mean_params)
    batch_params = jax.tree.map(
        lambda p, e, n: jnp.concatenate([p, e, n]), pop_params, eval_params, learner_params
    )
    num = pop_size + num_eval + num_noisy
    std = jnp.zeros((num,)).at[pop_size + num_eval :].set(config.action_noise_std)
    key_reset, key_noise = jax.random.split(key)
    noise = std[:, None, None] * jax.random.normal(key_noise, (num, length, env.action_size))

    def policy(params, obs, noise_t):
        return jnp.clip(actor.apply(params, obs) + noise_t, -actor.max_action, actor.max_action)

    active = _batch_active(pop_active, num_eval + num_noisy)
    episodes = rollout_batch(
        jax.random.split(key_reset, num), env, policy, batch_params, length, noise, active
    )
    return (
        _take(episodes, slice(0, pop_size)),
        _take(episodes, slice(pop_size, pop_size + num_eval)),
        _take(episodes, slice(pop_size + num_eval, None)),
    )


def mix_population(
    config: Config, key, state: TrainState, pop_params: Params, num_learners: int
) -> tuple[Params, jax.Array, jax.Array]:
    """Importance mixing of the CEM-only slots [num_learners:] (cemrl_jax.importance_mixing).

    Returns the population, `reused` [pop_size] bool (not to be played) and the fitness the
    reused individuals keep [pop_size]. The mixed slots are independent draws of the current
    distribution (not mirrored). With elitism, the elite keeps the last slot and is played, as
    without mixing.
    """
    mixed = mixing_lib.mix(key, state.mixing, state.cem.mean, state.cem.var)
    pop_params = jax.tree.map(lambda p, m: p.at[num_learners:].set(m), pop_params, mixed.samples)
    no_learner = jnp.zeros((num_learners,), bool)
    reused = jnp.concatenate([no_learner, mixed.reused])
    old_fitness = jnp.concatenate([jnp.zeros((num_learners,)), mixed.fitness])
    if config.elitism:
        pop_params = jax.tree.map(lambda p, e: p.at[-1].set(e), pop_params, state.cem.elite)
        reused = reused.at[-1].set(False)
    return pop_params, reused, old_fitness


CEM_RL_ALGOS = ("cem_td3", "cem_ddpg", "cem")


def make_trainer(config: Config) -> Trainer:
    """Pure `init(key) -> state` and `step(state) -> (state, metrics)` for one seed.

    Every algorithm's state has `total_steps` (counted env steps) and `generation` fields, and its
    `step` is one generation (or one jitted chunk of environment steps), so `make_train` and the
    runner drive all of them alike. The CEM-RL family lives here; the baselines in
    `cemrl_jax.algos`.
    """
    if config.algo not in CEM_RL_ALGOS:
        from cemrl_jax.algos import make_algo_trainer

        return make_algo_trainer(config)
    return make_cem_rl_trainer(config)


def make_cem_rl_trainer(config: Config) -> Trainer:
    """CEM-TD3 (the paper's CEM-RL), CEM-DDPG and plain CEM, as one generation step."""
    env = env_from_config(config)
    obs_size, action_size = observation_size(env), env.action_size  # no eager reset
    check_fits(config, obs_size, action_size)  # fail before compiling, not with an OOM
    actor = make_actor(config, action_size)
    critic_net = make_critic(config)
    cem = cem_lib.make_cem(config)
    td3 = make_td3(config, actor, critic_net)
    uses_critic = config.uses_critic
    num_learners = config.num_learners if uses_critic else 0
    mixing, action_noise = config.importance_mixing, config.action_noise
    num_cem_only = config.pop_size - num_learners

    def init(key: jax.Array) -> TrainState:
        key, key_actor, key_critic = jax.random.split(key, 3)
        dummy_obs, dummy_action = jnp.zeros((obs_size,)), jnp.zeros((action_size,))
        mean_params = actor.init(key_actor, dummy_obs)
        critic, buffer = None, None
        if uses_critic:
            critic = td3.init_critic(critic_net.init(key_critic, dummy_obs, dummy_action))
            buffer = replay.init(config.buffer_size, obs_size, action_size)
        zero = jnp.zeros((), jnp.int32)
        cem_state = cem.init(mean_params)
        return TrainState(
            cem=cem_state,
            critic=critic,
            replay=buffer,
            key=key,
            total_steps=zero,
            actor_steps=zero,
            generation=zero,
            mixing=(
                mixing_lib.init(cem_state.mean, cem_state.var, num_cem_only) if mixing else None
            ),
        )

    def final_eval(state: TrainState) -> tuple[TrainState, Metrics]:
        """The final mean (after the last `tell`): `num_eval_episodes` deterministic episodes."""
        num_eval = config.num_eval_episodes
        keys = jax.random.split(jax.random.fold_in(state.key, FINAL_EVAL_STREAM), num_eval)
        params = jax.tree.map(lambda m: jnp.broadcast_to(m, (num_eval, *m.shape)), state.cem.mean)
        episodes = rollout_batch(keys, env, actor.apply, params, config.episode_length)
        returns = episodes.episode_return
        named = {"eval_return": returns, "physics_overflow": episodes.physics_overflow}
        return state, {
            "eval_return": returns.mean(),
            "eval_return_std": returns.std(),
            "play_steps": episodes.length.max(),
            "nonfinite": guards.nonfinite_mask(named),
        }

    def step(state: TrainState) -> tuple[TrainState, Metrics]:
        # key_mix: its own stream (not derived from key_ask, which cem.ask splits: fold_in(k, i)
        # can equal split(k, n)[i]).
        key, key_ask, key_grad, key_play, key_mix = jax.random.split(state.key, 5)
        pop_params = cem.ask(key_ask, state.cem)  # every leaf [pop_size, ...]
        critic, buffer, metrics, pop_active = state.critic, state.replay, {}, None
        if mixing:
            pop_params, reused, old_fitness = mix_population(
                config, key_mix, state, pop_params, num_learners
            )
            pop_active = ~reused  # a reused individual is not played again

        if uses_critic:
            learning = state.total_steps > config.start_steps
            actor_steps = jnp.where(learning, state.actor_steps, 0)  # 0 steps = phase skipped
            learners = _take(pop_params, slice(0, num_learners))
            trained, critic, metrics = gradient_phase(
                td3, config, key_grad, learners, critic, buffer, actor_steps
            )
            pop_params = jax.tree.map(lambda p, t: p.at[:num_learners].set(t), pop_params, trained)

        if action_noise:
            pop_episodes, eval_episodes, noisy_episodes = play_noisy(
                config, env, actor, key_play, pop_params, state.cem.mean, trained, pop_active
            )
        else:
            pop_episodes, eval_episodes = play(
                config, env, actor, key_play, pop_params, state.cem.mean, pop_active
            )
        fitness = pop_episodes.episode_return  # [pop_size]
        counted = pop_episodes.length.sum()  # a reused individual's empty episode counts 0
        stored, store_mask = pop_episodes.transitions, pop_episodes.mask  # ... and stores nothing
        if mixing:  # reused individuals keep their fitness
            fitness = jnp.where(reused, old_fitness, fitness)
        if action_noise:  # stored first and counted, as the reference's n_noisy episodes
            counted = counted + noisy_episodes.length.sum()
            stored = jax.tree.map(
                lambda n, p: jnp.concatenate([n, p]), noisy_episodes.transitions, stored
            )
            store_mask = jnp.concatenate([noisy_episodes.mask, store_mask])
        if uses_critic:
            buffer = replay.add(buffer, stored, store_mask)
        cem_state = cem.tell(state.cem, pop_params, fitness)
        mixing_state = None
        if mixing:  # this generation's CEM-only individuals, drawn from the mean/var it used
            valid = jnp.arange(num_cem_only) != (num_cem_only - 1 if config.elitism else -1)
            mixing_state = mixing_lib.MixingState(
                samples=_take(pop_params, slice(num_learners, None)),
                fitness=fitness[num_learners:],
                valid=valid,
                mean=state.cem.mean,
                var=state.cem.var,
            )

        new_state = TrainState(
            cem=cem_state,
            critic=critic,
            replay=buffer,
            key=key,
            total_steps=state.total_steps + counted,
            actor_steps=counted,
            generation=state.generation + 1,
            mixing=mixing_state,
        )
        played = [pop_episodes, eval_episodes] + ([noisy_episodes] if action_noise else [])
        # Time steps the play batch ran (each one physics step of every slot, under vmap).
        metrics["play_steps"] = jnp.max(jnp.concatenate([e.length for e in played]))
        if mixing:
            metrics["num_reused"] = reused.sum()
        if action_noise:
            metrics["noisy_return"] = noisy_episodes.episode_return.mean()
        metrics = {
            "generation": new_state.generation,
            "env_steps": new_state.total_steps,
            "eval_env_steps": state.total_steps,
            "eval_return": eval_episodes.episode_return.mean(),
            "eval_return_std": eval_episodes.episode_return.std(),
            **fitness_metrics(config, fitness, num_learners),
            **metrics,
            "var_mean": cem_lib.tree_mean(cem_state.var),
            "damp": cem_state.damp,
        }
        # One bit per quantity that holds a NaN/Inf (0 = all finite); see cemrl_jax.guards.
        metrics["nonfinite"] = guards.nonfinite_mask(
            {
                "mean_params": cem_state.mean,
                "variance": cem_state.var,
                "population": pop_params,
                "critic_params": None if critic is None else critic.params,
                "target_critic_params": None if critic is None else critic.target_params,
                "critic_loss": metrics.get("critic_loss"),
                "actor_loss": metrics.get("actor_loss"),
                "fitness": fitness,
                "eval_return": eval_episodes.episode_return,
                "transitions": guards.valid_only(stored, store_mask),  # what is stored
                "physics_overflow": (
                    pop_episodes.physics_overflow,
                    eval_episodes.physics_overflow,
                    noisy_episodes.physics_overflow if action_noise else None,
                ),
            }
        )
        return new_state, metrics

    return Trainer(init, step, env, actor, obs_size, final_eval)


def make_train(config: Config):
    """`train(key) -> (final_state, metrics)`: the whole run until `total_steps` counted steps.

    `metrics` holds one row per generation and, once the budget is reached, the final
    evaluation's row (`final_evaluation`: `final_eval` True, right after the last generation's),
    every leaf `[config.generation_bound + 1]`; rows where `metrics["valid"]` is false were never
    reached. Works under `jax.jit(jax.vmap(train))(keys)`.
    """
    trainer = make_trainer(config)
    max_generations = config.generation_bound
    num_rows = max_generations + 1

    def train(key: jax.Array) -> tuple[TrainState, Metrics]:
        state = trainer.init(key)
        row_shapes = jax.eval_shape(trainer.step, state)[1]
        log = jax.tree.map(lambda s: jnp.zeros((num_rows, *s.shape), s.dtype), row_shapes)
        log["valid"] = jnp.zeros((num_rows,), bool)
        log["final_eval"] = jnp.zeros((num_rows,), bool)

        def running(carry):
            state, _ = carry
            return (state.total_steps < config.total_steps) & (state.generation < max_generations)

        def write(log, row, metrics):
            metrics = {**metrics, "valid": jnp.bool_(True)}
            return jax.tree.map(lambda column, x: column.at[row].set(x), log, metrics)

        def generation(carry):
            state, log = carry
            row = state.generation
            state, metrics = trainer.step(state)
            return state, write(log, row, {**metrics, "final_eval": jnp.bool_(False)})

        state, log = jax.lax.while_loop(running, generation, (state, log))
        if trainer.final_eval is None:
            return state, log

        # Evaluated, then kept only if the budget was reached (not a `lax.cond`: under vmap it
        # would run both branches anyway, and MuJoCo Warp's batching fails inside one).
        reached = state.total_steps >= config.total_steps
        evaluated, row = final_evaluation(trainer, state, row_shapes)
        new = (evaluated, write(log, state.generation, row))
        return jax.tree.map(lambda a, b: jnp.where(reached, a, b), new, (state, log))

    return train
