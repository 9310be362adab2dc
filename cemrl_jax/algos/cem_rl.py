"""The CEM-RL family (Pourchot & Sigaud, ICLR 2019, Algorithm 1): one jitted generation step.

`algo=cem_td3` (the paper's CEM-RL), `algo=cem_ddpg` (one critic, no target noise) and `algo=cem`
(no learners, no critic).

One generation, all on device, no host round-trip:
  1. ask     sample the population from N(mean, diag(var)), mirrored pairs (cem.ask);
  2. learn   if counted steps > start_steps: with actor_steps = the previous generation's counted
             steps, critic block i (actor_steps // num_learners critic steps, target actions from
             learner i as sampled) runs for i = 0..L-1 in turn, keeping a critic snapshot after
             each; then all L actor blocks (actor_steps steps each, fresh Adam, loss -Q1) run at
             once, vmapped, learner i against snapshot i (cemrl_jax.algos.gradient_schedule);
  3. play    every individual plays one deterministic episode (its return is its fitness) in one
             vmapped batch, with `num_eval_episodes` episodes of the mean actor when due;
  4. store   the population's valid transitions enter the replay buffer; they count as steps;
  5. tell    the top num_elites by fitness give the new mean and variance (cem.tell).

Evaluation, as in the reference: the mean actor is evaluated in the first generation and then
whenever `eval_every` (5,000) counted steps have passed since the last evaluation (checked at
the start of a generation; `eval_every=0`: every generation). The evaluated mean is the one
that generated this population, i.e. the reference's new mean after the previous `tell`, formed
at `total_steps` counted steps before this generation; metrics log it against those steps
(`eval_env_steps`). Its episodes ride in the generation's play batch; in the other generations
those slots are inactive (`rollout_batch(active=...)`) and cost no physics steps: a mean actor
that stands still survives the whole time limit, so evaluating it every generation would make
each generation of a terminating task cost `episode_length` steps however short the
population's episodes. The population's episodes, and so the training, are the same either way.
Every row logs the latest evaluation (`eval_return`, `eval_return_std`, `eval_env_steps`) and
`evaluated` (this generation did). Evaluation steps are neither counted nor stored, as in the
reference. Once the budget is reached, the final mean (after the last `tell`, the one the
reference scores last) is evaluated once more, uncounted: the last row, at the final step count
(`cemrl_jax.core.final_evaluation`, used by `make_train` and by the runner alike).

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

`make_trainer(config)` returns pure `init(key)` and `step(state)` (`cemrl_jax.core.Trainer`).
Library code never calls `jax.jit`: the caller chooses the jit boundary.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
from flax import struct

from cemrl_jax import cem as cem_lib
from cemrl_jax import core, guards, replay
from cemrl_jax import importance_mixing as mixing_lib
from cemrl_jax.algos import AlgoSpec, register
from cemrl_jax.algos.gradient_schedule import gradient_phase
from cemrl_jax.config import VARIANTS, Config
from cemrl_jax.core import Metrics, Trainer, broadcast, concat, take
from cemrl_jax.distributed import constrain_population, whole_population
from cemrl_jax.networks import Actor
from cemrl_jax.rollout import Episode
from cemrl_jax.td3 import CriticState

if TYPE_CHECKING:
    from brax.envs.base import Env

Params = Any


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
    eval_returns: jax.Array | None = None  # [num_eval_episodes] the latest evaluation's returns
    eval_steps: jax.Array | None = None  # [] int32 counted steps at which that mean was formed
    next_eval: jax.Array | None = None  # [] int32 a generation starting at >= this many evaluates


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


def _batch_active(
    pop_active: jax.Array | None, pop_size: int, num_eval: int, evaluate, num_more: int = 0,
    more=True,
) -> jax.Array:
    """`rollout_batch`'s active flags [pop_size + num_eval + num_more]: the population's (None:
    all), then the `num_eval` evaluation episodes, active if `evaluate` ([] bool), then
    `num_more` episodes, active if `more` ([] bool)."""
    return jnp.concatenate([
        jnp.ones((pop_size,), bool) if pop_active is None else pop_active,
        jnp.full((num_eval,), evaluate, bool),
        jnp.full((num_more,), more, bool),
    ])


def play(
    config: Config,
    env: Env,
    actor: Actor,
    key,
    pop_params: Params,
    mean_params: Params,
    pop_active: jax.Array | None = None,
    evaluate: jax.Array | bool = True,
) -> tuple[Episode, Episode]:
    """The population's episodes and the mean actor's evaluation episodes, in one vmapped batch.

    `pop_active` [pop_size] bool (None: all): an inactive individual's episode is empty (length
    0, return 0, nothing valid; see `rollout_batch`); so are the evaluation episodes unless
    `evaluate` ([] bool). Returns (population episodes, evaluation episodes), every leaf
    [pop_size | num_eval, ...].
    """
    pop_size, num_eval = config.pop_size, config.num_eval_episodes
    batch_params = concat(pop_params, broadcast(mean_params, num_eval))
    active = _batch_active(pop_active, pop_size, num_eval, evaluate)
    episodes = core.play(key, env, actor, config.episode_length, batch_params, active=active)
    # every leaf [pop_size + num_eval, episode_length, ...]
    return take(episodes, slice(0, pop_size)), take(episodes, slice(pop_size, None))


def play_noisy(
    config: Config,
    env: Env,
    actor: Actor,
    key,
    pop_params: Params,
    mean_params: Params,
    learner_params: Params,
    pop_active: jax.Array | None = None,
    evaluate: jax.Array | bool = True,
    noisy_active: jax.Array | bool = True,
) -> tuple[Episode, Episode, Episode]:
    """`play` plus one episode per learner with Gaussian action noise, in the same batch.

    Returns (population, evaluation, noisy) episodes; every leaf [pop_size | num_eval | L, ...].
    The noisy actions, clip(pi(s) + N(0, action_noise_std^2)), are the ones played and stored.
    """
    pop_size, num_eval, length = config.pop_size, config.num_eval_episodes, config.episode_length
    num_noisy = jax.tree.leaves(learner_params)[0].shape[0]
    batch_params = concat(pop_params, broadcast(mean_params, num_eval), learner_params)
    num = pop_size + num_eval + num_noisy
    std = jnp.zeros((num,)).at[pop_size + num_eval :].set(config.action_noise_std)
    key_play, key_noise = jax.random.split(key)
    noise = std[:, None, None] * jax.random.normal(key_noise, (num, length, env.action_size))
    active = _batch_active(pop_active, pop_size, num_eval, evaluate, num_noisy, noisy_active)
    episodes = core.play(key_play, env, actor, length, batch_params, noise, active=active)
    return (
        take(episodes, slice(0, pop_size)),
        take(episodes, slice(pop_size, pop_size + num_eval)),
        take(episodes, slice(pop_size + num_eval, None)),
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


def make_trainer(config: Config) -> Trainer:
    """CEM-TD3 (the paper's CEM-RL), CEM-DDPG and plain CEM, as one generation step."""
    env, obs_size, action_size, actor, critic_net, td3 = core.setup(config)
    cem = cem_lib.make_cem(config)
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
            eval_returns=jnp.zeros((config.num_eval_episodes,)),
            eval_steps=zero,
            next_eval=zero,  # the first generation evaluates
        )

    def final_eval(state: TrainState) -> tuple[TrainState, Metrics]:
        """The final mean (after the last `tell`): `num_eval_episodes` deterministic episodes."""
        num_eval = config.num_eval_episodes
        key = jax.random.fold_in(state.key, core.FINAL_EVAL_STREAM)
        params = broadcast(state.cem.mean, num_eval)
        episodes = core.play(key, env, actor, config.episode_length, params)
        returns = episodes.episode_return
        named = {"eval_return": returns, "physics_overflow": episodes.physics_overflow}
        # The state is left as it was: a run resumed with a larger budget goes on as if
        # uninterrupted (its evaluation schedule included).
        return state, {
            "evaluated": jnp.bool_(True),
            "eval_return": returns.mean(),
            "eval_return_std": returns.std(),
            "play_steps": episodes.length.max(),
            "nonfinite": guards.nonfinite_mask(named),
        }

    def step(state: TrainState, active=True) -> tuple[TrainState, Metrics]:
        """One generation; `active=False` ([] bool): its result is discarded (a seed past its
        budget, vmapped with others), so it plays no episode and takes no gradient step."""
        # key_mix: its own stream (not derived from key_ask, which cem.ask splits: fold_in(k, i)
        # can equal split(k, n)[i]).
        key, key_ask, key_grad, key_play, key_mix = jax.random.split(state.key, 5)
        # every leaf [pop_size, ...], split over a population mesh's devices if there is one
        pop_params = constrain_population(cem.ask(key_ask, state.cem))
        critic, buffer, metrics = state.critic, state.replay, {}
        pop_active = jnp.full((config.pop_size,), active, bool)
        if mixing:
            pop_params, reused, old_fitness = mix_population(
                config, key_mix, state, pop_params, num_learners
            )
            pop_active = pop_active & ~reused  # a reused individual is not played again

        if uses_critic:
            learning = (state.total_steps > config.start_steps) & active
            actor_steps = jnp.where(learning, state.actor_steps, 0)  # 0 steps = phase skipped
            learners = take(pop_params, slice(0, num_learners))
            trained, critic, metrics = gradient_phase(
                td3, config, key_grad, learners, critic, buffer, actor_steps
            )
            pop_params = jax.tree.map(lambda p, t: p.at[:num_learners].set(t), pop_params, trained)

        evaluate = (state.total_steps >= state.next_eval) & active  # [] bool
        if action_noise:
            pop_episodes, eval_episodes, noisy_episodes = play_noisy(
                config, env, actor, key_play, pop_params, state.cem.mean, trained, pop_active,
                evaluate, active,
            )
        else:
            pop_episodes, eval_episodes = play(
                config, env, actor, key_play, pop_params, state.cem.mean, pop_active, evaluate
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
                samples=take(pop_params, slice(num_learners, None)),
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
            # the latest evaluation, carried over the generations that do not evaluate
            eval_returns=whole_population(
                jnp.where(evaluate, eval_episodes.episode_return, state.eval_returns)
            ),
            eval_steps=jnp.where(evaluate, state.total_steps, state.eval_steps),
            next_eval=jnp.where(
                evaluate, state.total_steps + config.eval_every, state.next_eval
            ).astype(jnp.int32),
        )
        played = [pop_episodes, eval_episodes] + ([noisy_episodes] if action_noise else [])
        # Time steps the play batch ran (each one physics step of every slot, under vmap).
        metrics["play_steps"] = jnp.max(jnp.concatenate([e.length for e in played]))
        if mixing:
            metrics["num_reused"] = reused.sum()
        if action_noise:
            metrics["noisy_return"] = noisy_episodes.episode_return.mean()
        metrics = {
            **core.metrics_header(new_state, new_state.eval_steps, new_state.eval_returns),
            "evaluated": evaluate,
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


def _uses_critic(config: Config) -> bool:
    return config.algo != "cem" and config.num_learners > 0


def _episodes(config: Config) -> int:
    return config.pop_size + (config.num_learners if config.action_noise else 0)


def _play_rows(config: Config) -> int:
    return _episodes(config) + config.num_eval_episodes


def _check(config: Config) -> None:
    if config.algo != "cem" and config.num_learners < 1:
        raise ValueError(
            f"num_learners={config.num_learners} must be >= 1 for algo={config.algo} "
            "(use algo=cem for none)"
        )
    if config.importance_mixing and config.algo != "cem" and config.num_learners >= config.pop_size:
        raise ValueError(
            f"importance_mixing=True needs CEM-only individuals: num_learners="
            f"{config.num_learners} must be < pop_size={config.pop_size}"
        )


def _policy(state: TrainState) -> Params:
    return state.cem.mean


_SHARED = dict(
    make_trainer=make_trainer,
    policy=_policy,
    episodes_per_generation=_episodes,
    play_rows=_play_rows,
    uses_critic=_uses_critic,
    check=_check,
)
for _name, _summary, _twin, _variants, _learners in (
    ("cem_td3", "CEM-RL with TD3 learners (the paper's CEM-RL)", True, VARIANTS, True),
    ("cem_ddpg", "CEM-RL with DDPG learners (one critic, no target noise)", False, VARIANTS, True),
    ("cem", "plain CEM: no learners, no critic", True, ("importance_mixing",), False),
):
    register(
        AlgoSpec(name=_name, summary=_summary, twin_critic=_twin, variants=_variants,
                 pallas_steps=_learners, **_SHARED)
    )
