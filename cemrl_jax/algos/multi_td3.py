"""TD3 and multi-actor TD3, the baselines as the CEM-RL authors ran them (their distributed.py).

`algo=td3` is one actor; `algo=multi_td3` is the paper's ablation: `num_learners` (5) actors,
each randomly initialised (PyTorch-default init, independently), sharing one twin critic, no CEM.
Networks are CEM-RL's (tanh actor, leaky-ReLU critic; `actor_activation`, `layer_norm` apply).

One `step` is one round of the reference loop:
  1. play     every actor plays one episode with Gaussian action noise N(0, action_noise_std^2)
              (0.1), clipped to the action bounds; while counted steps < start_steps (10,000,
              checked at the start of the round, as in the reference) the actions are uniformly
              random instead. In the same vmapped batch, every actor also plays
              `num_eval_episodes` (10) deterministic evaluation episodes (neither counted nor
              stored);
  2. store    the exploration transitions enter the replay buffer, actor by actor;
  3. train    with n = the round's counted steps, actor i = 0..A-1 in turn runs n TD3 iterations:
              a critic step (batch 100, target actions from its target actor + clipped noise 0.2 /
              0.5, y = r + 0.99 (1 - d) min Q'), and every `policy_delay` (2) iterations an actor
              step (-Q1, its own persistent Adam) and the Polyak updates (tau 0.005) of the target
              critic and of its target actor. The reference trains from the first round on.

Sequential vs vmapped: the episodes (exploration and evaluation, all actors) are one vmapped
batch; the training is sequential, as in the reference: the actors share the critic and each
actor's iterations interleave critic and actor steps, so actor i+1 needs the critic as actor i
left it (a `lax.scan` over actors, a `fori_loop` over iterations; A*n critic steps a round).

Evaluation, as in the reference: in the first round and then whenever `eval_every` (5,000)
counted steps have passed since the last evaluation (checked at the start of a round), every
actor plays `num_eval_episodes` (10) deterministic episodes, neither counted nor stored. They
ride in the round's batch, the actors as they are at the start of the round (after the previous
round's training); in the other rounds those slots are inactive (`rollout_batch(active=...)`),
so they cost no physics steps: a deterministic actor that stands still survives the whole time
limit, and evaluating every round would make each round cost `episode_length` steps however short
its exploration episode. Every row logs the latest evaluation: `eval_return` (the mean over
actors of each actor's mean return, the reference's "average_score"), `eval_return_best` (the
best actor's, "best_score"), `eval_env_steps` (the counted steps before the round that evaluated)
and `evaluated` (this round did). `policy_params`, what a runner saves, is the best actor of the
latest evaluation. `eval_every=0` evaluates every round. Once the budget is reached, every actor
as the last round's training left it is evaluated once more (`final_eval`, uncounted; the best
becomes `policy_params`): the run's last row.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from cemrl_jax import core, guards, replay
from cemrl_jax.algos import AlgoSpec, common, register
from cemrl_jax.config import Config
from cemrl_jax.core import FINAL_EVAL_STREAM, Trainer
from cemrl_jax.td3 import ActorState, CriticState

Params = Any


@struct.dataclass
class MultiTD3State:
    actors: ActorState  # every leaf [num_actors, ...]: parameters and their persistent Adam
    target_actors: Params  # every leaf [num_actors, ...]
    critic: CriticState  # shared twin critic, its target and its Adam
    replay: replay.ReplayState
    policy_params: Params  # the actor to deploy: the best one of the latest evaluation
    eval_returns: jax.Array  # [num_actors, num_eval] returns of the latest evaluation
    eval_steps: jax.Array  # [] int32 counted steps before the round that evaluated last
    next_eval: jax.Array  # [] int32 an evaluation is due once total_steps >= next_eval
    key: jax.Array
    total_steps: jax.Array  # [] int32 counted env steps so far
    generation: jax.Array  # [] int32 rounds completed


def num_actors(config: Config) -> int:
    return 1 if config.algo == "td3" else config.num_learners


def make_trainer(config: Config) -> Trainer:
    """Pure `init(key)` and `step(state)` (one round) of TD3 / multi-actor TD3, for one seed."""
    env, obs_size, action_size, actor, critic_net, td3 = core.setup(config)
    num, num_eval, length = num_actors(config), config.num_eval_episodes, config.episode_length

    def init(key: jax.Array) -> MultiTD3State:
        key, key_actors, key_critic = jax.random.split(key, 3)
        dummy_obs, dummy_action = jnp.zeros((obs_size,)), jnp.zeros((action_size,))
        params = jax.vmap(lambda k: actor.init(k, dummy_obs))(jax.random.split(key_actors, num))
        zero = jnp.zeros((), jnp.int32)
        return MultiTD3State(
            actors=jax.vmap(td3.init_actor)(params),
            target_actors=params,
            critic=td3.init_critic(critic_net.init(key_critic, dummy_obs, dummy_action)),
            replay=replay.init(config.buffer_size, obs_size, action_size),
            policy_params=core.take(params, 0),
            eval_returns=jnp.zeros((num, num_eval)),
            eval_steps=zero,
            next_eval=zero,
            key=key,
            total_steps=zero,
            generation=zero,
        )

    def play(key, params: Params, random_phase: jax.Array, evaluate: jax.Array, explore=True):
        """[num] exploration episodes and [num * num_eval] evaluation episodes, one batch.

        The evaluation episodes are played only if `evaluate` ([] bool), the exploration ones
        only if `explore` ([] bool); else they are empty.
        """
        key_noise, key_play = jax.random.split(key)
        batch_params = core.concat(
            params, jax.tree.map(lambda x: jnp.repeat(x, num_eval, 0), params)
        )
        noise = config.action_noise_std * jax.random.normal(key_noise, (num, length, action_size))
        noise = jnp.concatenate([noise, jnp.zeros((num * num_eval, length, action_size))])
        random = jnp.concatenate(
            [jnp.broadcast_to(random_phase, (num,)), jnp.zeros((num * num_eval,), bool)]
        )
        active = jnp.concatenate(
            [jnp.full((num,), explore, bool), jnp.full((num * num_eval,), evaluate, bool)]
        )
        episodes = core.play(key_play, env, actor, length, batch_params, noise, random, active)
        return core.take(episodes, slice(0, num)), core.take(episodes, slice(num, None))

    def final_eval(state: MultiTD3State) -> tuple[MultiTD3State, dict[str, jax.Array]]:
        """Every actor as training left it, `num_eval_episodes` episodes each; the best one
        becomes `policy_params` and this is the latest evaluation."""
        key = jax.random.fold_in(state.key, FINAL_EVAL_STREAM)
        params = jax.tree.map(lambda x: jnp.repeat(x, num_eval, 0), state.actors.params)
        noise = jnp.zeros((num * num_eval, length, action_size))
        episodes = core.play(key, env, actor, length, params, noise)
        returns = episodes.episode_return.reshape(num, num_eval)
        best = jnp.argmax(returns.mean(axis=1))
        state = state.replace(
            policy_params=core.take(state.actors.params, best),
            eval_returns=returns,
            eval_steps=state.total_steps,
            next_eval=(state.total_steps + config.eval_every).astype(jnp.int32),
        )
        named = {"eval_return": returns, "physics_overflow": episodes.physics_overflow}
        return state, {
            "evaluated": jnp.bool_(True),
            "eval_return": returns.mean(),
            "eval_return_std": returns.std(),
            "eval_return_best": returns.mean(axis=1).max(),
            "nonfinite": guards.nonfinite_mask(named),
        }

    def step(state: MultiTD3State, active=True) -> tuple[MultiTD3State, dict[str, jax.Array]]:
        """One round; `active=False` ([] bool): its result is discarded (a seed past its budget,
        vmapped with others), so it plays no episode and takes no gradient step."""
        key, key_play, key_train = jax.random.split(state.key, 3)
        random_phase = state.total_steps < config.start_steps
        evaluate = (state.total_steps >= state.next_eval) & active
        explore, evaluation = play(key_play, state.actors.params, random_phase, evaluate, active)
        buffer = replay.add(state.replay, explore.transitions, explore.mask)
        counted = explore.length.sum()

        def train_one(critic, inputs):
            key_i, actor_i, target_i = inputs
            critic, actor_i, target_i, metrics = common.td3_iterations(
                td3, config, key_i, critic, actor_i, target_i, buffer, counted, config.policy_delay
            )
            return critic, (actor_i, target_i, metrics)

        critic, (actors, targets, train_metrics) = jax.lax.scan(
            train_one,
            state.critic,
            (jax.random.split(key_train, num), state.actors, state.target_actors),
        )
        played = evaluation.episode_return.reshape(num, num_eval)  # [num_actors, num_eval]
        returns = jnp.where(evaluate, played, state.eval_returns)
        # The actor deployed is the one that was evaluated (as it was at the start of this round).
        best_params = core.take(state.actors.params, jnp.argmax(played.mean(axis=1)))
        next_eval = state.total_steps + config.eval_every  # ">= 5000 steps since the last"
        new_state = MultiTD3State(
            actors=actors,
            target_actors=targets,
            critic=critic,
            replay=buffer,
            policy_params=jax.tree.map(
                lambda new, old: jnp.where(evaluate, new, old), best_params, state.policy_params
            ),
            eval_returns=returns,
            eval_steps=jnp.where(evaluate, state.total_steps, state.eval_steps),
            next_eval=jnp.where(evaluate, next_eval, state.next_eval).astype(jnp.int32),
            key=key,
            total_steps=state.total_steps + counted,
            generation=state.generation + 1,
        )
        metrics = {
            **core.metrics_header(new_state, new_state.eval_steps, returns),
            "evaluated": evaluate,
            "eval_return_best": returns.mean(axis=1).max(),
            "explore_return": explore.episode_return.mean(),
            "random_phase": random_phase,
            "critic_loss": train_metrics["critic_loss"].mean(),
            "actor_loss": train_metrics["actor_loss"].mean(),
            "critic_steps": counted * num,
        }
        metrics["nonfinite"] = guards.nonfinite_mask(
            {
                "population": actors.params,
                "critic_params": critic.params,
                "target_critic_params": critic.target_params,
                "critic_loss": metrics["critic_loss"],
                "actor_loss": metrics["actor_loss"],
                "fitness": explore.episode_return,
                "eval_return": evaluation.episode_return,
                "transitions": guards.valid_only(explore.transitions, explore.mask),
                "physics_overflow": (explore.physics_overflow, evaluation.physics_overflow),
            }
        )
        return new_state, metrics

    return Trainer(init, step, env, actor, obs_size, final_eval)


def _check(config: Config) -> None:
    common.check_step_impls(config)
    if config.algo == "multi_td3" and config.num_learners < 1:
        raise ValueError(
            f"num_learners={config.num_learners} (the number of actors) must be >= 1 for "
            "algo=multi_td3"
        )


for _name, _summary in (
    ("td3", "TD3 (Fujimoto et al. 2018) as the CEM-RL authors ran it"),
    ("multi_td3", "num_learners TD3 actors sharing one twin critic, no CEM (the paper's ablation)"),
):
    register(
        AlgoSpec(
            name=_name,
            summary=_summary,
            make_trainer=make_trainer,
            policy=lambda state: state.policy_params,
            episodes_per_generation=num_actors,
            play_rows=lambda c: num_actors(c) * (1 + c.num_eval_episodes),
            uses_critic=lambda c: True,
            check=_check,
        )
    )
