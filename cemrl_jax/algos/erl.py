"""ERL (Khadka & Tumer, "Evolution-Guided Policy Gradient in Reinforcement Learning", NeurIPS 2018).

A genetic population of `pop_size` (10) deterministic actors plus one DDPG learner that trains on
everyone's transitions and is copied into the population every `erl_sync_period` generations.
One `step` is one generation of their `Agent.train()` (run_erl.py):
  1. play     every individual plays `erl_num_evals` (1) deterministic episodes, fitness = mean
              return; the learner plays one episode with Ornstein-Uhlenbeck action noise; the
              previous generation's champion plays `num_eval_episodes` evaluation episodes. All in
              one vmapped batch. Population and learner transitions are stored and counted;
  2. evolve   `ga.plan_epoch` + `ga.apply_plan`: elites, tournament selection, crossover, mutation
              (every operator vmapped over the population; see cemrl_jax/algos/ga.py);
  3. learn    once the buffer holds more than 5 x batch_size transitions: as many DDPG iterations
              as steps counted this generation (critic step, actor step, Polyak of both targets;
              single critic, no target noise: `Config.twin_critic` is False for erl);
  4. sync     every `erl_sync_period` generations (while learning) the learner's actor replaces
              the individual that had the worst fitness this generation.

Defaults and where they come from (ShawK91/Evolutionary-Reinforcement-Learning, run_erl.py and
core/mod_neuro_evo.py at the NeurIPS'18 code; the paper's Table of hyper-parameters):
  pop_size 10; erl_elite_fraction 0.1; tournament size 3; erl_crossover_prob 0.0 (selected pairs;
  unselected pairs always cross); erl_mutation_prob 0.9; erl_mutation_frac 0.1;
  erl_super_mutation_prob 0.05, erl_super_mutation_std 10; erl_reset_prob 0.05 (reset
  w <- N(0, 1)); erl_sync_period 10; erl_num_evals 1; learning starts at > 5 x batch_size
  transitions; OU noise theta 0.15, sigma 0.2, scale 0.3, never reset between episodes (their
  OUNoise). erl_mutation_std 0.1 is the released code's `mut_strength = 0.1` (mutate_inplace),
  the paper's "mutation strength".
  run_erl.py sets three of these per task, and so do the presets
  experiments/conf/algo_env/erl_<env>.yaml (`env=hopper algo=erl`): elite fraction 0.3 on
  Hopper/Ant and 0.2 on Walker2d/Reacher; synchronisation every generation on Hopper/Ant; 5
  episodes per fitness on Hopper/Reacher and 3 on Walker2d. Its per-task frame budgets (2M to 8M)
  are not taken: every algorithm here runs `total_steps` counted steps.
Their DDPG differs from CEM-RL's defaults: actor 128-128 tanh with LayerNorm, actor lr 5e-5,
critic lr 5e-4, tau 1e-3, batch 128, critic gradient norm clipped at 10, and an ELU critic that
embeds state and action separately. `DEFAULTS`, the spec's defaults, sets the ones our shared
fields can express (`Config(algo="erl")` gets them); the ELU critic and the gradient clipping
are not reproduced (the CEM-RL leaky-ReLU critic and no clipping are used).

Their sync condition is `num_games % synch_period == 0` with 11 games a generation (10 + the
learner's), true every 10th generation: we sync when the completed generation count is a multiple
of `erl_sync_period`. `eval_return` is the champion's (the best individual of the previous
generation, as evaluated; the initial individual 0 in the first generation) mean return over
`num_eval_episodes` (their "test score", over 5 episodes), logged against `eval_env_steps` = the
counted steps before this generation. `policy_params` (what a runner deploys) is the champion.
Once the budget is reached, the last generation's champion is evaluated the same way
(`final_eval`, uncounted), which is their last test score: the run's last row.
Noisy actions are clipped to [-1, 1] (their code passes them unclipped to a normalising wrapper).
The learner's output layer starts at 0.1x the default initialisation (their `init=True`); the
population's actors start at the default.

Deliberate differences from their code, besides the critic above: an episode cut by the time limit
is stored as not done (their gym `done` is also true at the time limit, so their DDPG does not
bootstrap there), as in every algorithm here, so that the comparisons measure the algorithms and
not the handling of truncation; `layer_norm: true` (their actor's LayerNorm on both hidden
layers) also puts a Flax LayerNorm after both hidden layers of the critic we use (theirs has one,
after the second), and Flax's LayerNorm divides by sqrt(var + 1e-6) where theirs divides by
(unbiased std + 1e-6).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from cemrl_jax import core, guards, replay
from cemrl_jax.algos import AlgoSpec, common, ga, register
from cemrl_jax.config import Config
from cemrl_jax.core import FINAL_EVAL_STREAM, Trainer
from cemrl_jax.td3 import ActorState, CriticState

Params = Any

# ERL's DDPG settings that Config can express (run_erl.py Parameters, core/ddpg.py): the spec's
# defaults, so `Config(algo="erl")` and `algo=erl` on the command line both get them.
DEFAULTS: dict[str, Any] = {
    "actor_hidden": (128, 128),
    "layer_norm": True,
    "actor_lr": 5e-5,
    "critic_lr": 5e-4,
    "tau": 1e-3,
    "batch_size": 128,
}
OU_THETA, OU_SIGMA, OU_SCALE = 0.15, 0.2, 0.3  # their OUNoise(mu=0) defaults
LEARN_AFTER_BATCHES = 5  # learn once len(buffer) > 5 * batch_size


@struct.dataclass
class ERLState:
    pop: Params  # every leaf [pop_size, ...]: the population
    champion: Params  # best individual of the last generation (evaluated next generation)
    learner: ActorState  # the DDPG actor and its persistent Adam
    target_actor: Params
    critic: CriticState  # single critic (DDPG), its target and its Adam
    replay: replay.ReplayState
    ou_state: jax.Array  # [action_size] the learner's OU process, carried across episodes
    learner_slot: jax.Array  # [] int32 slot the learner was copied into last generation, or -1
    key: jax.Array
    total_steps: jax.Array  # [] int32 counted env steps so far
    generation: jax.Array  # [] int32 generations completed

    @property
    def policy_params(self) -> Params:
        """The actor to deploy: the last generation's champion."""
        return self.champion


def num_elites(config: Config) -> int:
    return max(1, int(config.erl_elite_fraction * config.pop_size))


def ou_noise(key: jax.Array, x0: jax.Array, length: int) -> jax.Array:
    """[length, action_size] OU states x_t = x_{t-1} + theta (0 - x_{t-1}) + sigma N(0, 1)."""

    def body(x, eps):
        x = x - OU_THETA * x + OU_SIGMA * eps
        return x, x

    _, xs = jax.lax.scan(body, x0, jax.random.normal(key, (length, *x0.shape)))
    return xs


def evolve(key: jax.Array, config: Config, pop: Params, fitness: jax.Array):
    """ERL's epoch: (next population, plan) from the population and its fitness [pop_size]."""
    key_draws, key_apply = jax.random.split(key)
    draws = ga.sample_epoch_draws(
        key_draws, config.pop_size, num_elites(config), config.erl_tournament_size
    )
    plan = ga.plan_epoch(fitness, draws, num_elites(config), config.erl_crossover_prob)
    mutation = {
        "frac": config.erl_mutation_frac,
        "std": config.erl_mutation_std,
        "super_prob": config.erl_super_mutation_prob,
        "super_std": config.erl_super_mutation_std,
        "reset_prob": config.erl_reset_prob,
    }
    return ga.apply_plan(key_apply, pop, plan, config.erl_mutation_prob, mutation), plan


def scale_output_layer(params: Params, num_hidden: int, factor: float = 0.1) -> Params:
    """The output layer's kernel and bias times `factor`, as ERL builds its learner.

    Their `Actor(args, init=True)` (core/ddpg.py) does `w_out.weight.data.mul_(0.1)` and
    `w_out.bias.data.mul_(0.1)`; the population's actors keep the default initialisation.
    """
    out = f"TorchDense_{num_hidden}"  # the MLP's last layer (networks.MLP)

    def scale(path, x):
        return factor * x if any(getattr(k, "key", None) == out for k in path) else x

    return jax.tree_util.tree_map_with_path(scale, params)


def make_trainer(config: Config) -> Trainer:
    """Pure `init(key)` and `step(state)` (one generation) of ERL, for one seed."""
    env, obs_size, action_size, actor, critic_net, td3 = core.setup(config)  # DDPG losses
    pop_size, num_evals = config.pop_size, config.erl_num_evals
    num_eval, length = config.num_eval_episodes, config.episode_length
    num_pop_episodes = pop_size * num_evals

    def init(key: jax.Array) -> ERLState:
        key, key_pop, key_learner, key_critic = jax.random.split(key, 4)
        dummy_obs, dummy_action = jnp.zeros((obs_size,)), jnp.zeros((action_size,))
        pop = jax.vmap(lambda k: actor.init(k, dummy_obs))(jax.random.split(key_pop, pop_size))
        learner = scale_output_layer(actor.init(key_learner, dummy_obs), len(config.actor_hidden))
        zero = jnp.zeros((), jnp.int32)
        return ERLState(
            pop=pop,
            champion=core.take(pop, 0),
            learner=td3.init_actor(learner),
            target_actor=learner,
            critic=td3.init_critic(critic_net.init(key_critic, dummy_obs, dummy_action)),
            replay=replay.init(config.buffer_size, obs_size, action_size),
            ou_state=jnp.zeros((action_size,)),
            learner_slot=jnp.full((), -1, jnp.int32),
            key=key,
            total_steps=zero,
            generation=zero,
        )

    def play(key, state: ERLState, active=True):
        """Population (individual-major), learner and champion episodes in one batch (all
        empty unless `active`, [] bool)."""
        key_ou, key_play = jax.random.split(key)
        ou = ou_noise(key_ou, state.ou_state, length)  # [T, action_size]
        params = core.concat(
            jax.tree.map(lambda x: jnp.repeat(x, num_evals, 0), state.pop),
            core.broadcast(state.learner.params, 1),
            core.broadcast(state.champion, num_eval),
        )
        noise = jnp.zeros((num_pop_episodes + 1 + num_eval, length, action_size))
        noise = noise.at[num_pop_episodes].set(OU_SCALE * ou)
        flags = jnp.full((num_pop_episodes + 1 + num_eval,), active, bool)
        episodes = core.play(key_play, env, actor, length, params, noise, active=flags)
        stored = core.take(episodes, slice(0, num_pop_episodes + 1))  # population, learner
        learner_length = stored.length[-1]
        ou_state = jnp.where(learner_length > 0, ou[jnp.maximum(learner_length - 1, 0)], ou[0])
        return stored, core.take(episodes, slice(num_pop_episodes + 1, None)), ou_state

    def learn(key, state: ERLState, buffer, num_steps):
        """`num_steps` DDPG iterations (policy delay 1) of the learner on the shared buffer."""
        return common.td3_iterations(
            td3, config, key, state.critic, state.learner, state.target_actor, buffer, num_steps, 1
        )

    def final_eval(state: ERLState) -> tuple[ERLState, dict[str, jax.Array]]:
        """The last generation's champion (what is deployed), `num_eval_episodes` episodes."""
        key = jax.random.fold_in(state.key, FINAL_EVAL_STREAM)
        params = core.broadcast(state.champion, num_eval)
        noise = jnp.zeros((num_eval, length, action_size))
        episodes = core.play(key, env, actor, length, params, noise)
        returns = episodes.episode_return
        named = {"eval_return": returns, "physics_overflow": episodes.physics_overflow}
        return state, {
            "eval_return": returns.mean(),
            "eval_return_std": returns.std(),
            "learner_outcome": jnp.int32(-1),
            "nonfinite": guards.nonfinite_mask(named),
        }

    def step(state: ERLState, active=True) -> tuple[ERLState, dict[str, jax.Array]]:
        """One generation; `active=False` ([] bool): its result is discarded (a seed past its
        budget, vmapped with others), so it plays no episode and takes no gradient step."""
        key, key_play, key_evolve, key_learn = jax.random.split(state.key, 4)
        stored, evaluation, ou_state = play(key_play, state, active)
        returns = stored.episode_return[:num_pop_episodes].reshape(pop_size, num_evals)
        fitness = returns.mean(axis=1)  # [pop_size]
        buffer = replay.add(state.replay, stored.transitions, stored.mask)
        counted = stored.length.sum()

        pop, plan = evolve(key_evolve, config, state.pop, fitness)
        learning = buffer.size > LEARN_AFTER_BATCHES * config.batch_size
        critic, learner, target_actor, train_metrics = learn(
            key_learn, state, buffer, jnp.where(learning, counted, 0)
        )
        generation = state.generation + 1
        sync = learning & (generation % config.erl_sync_period == 0)
        worst = jnp.argmin(fitness)
        pop = jax.tree.map(
            lambda p, a: p.at[worst].set(jnp.where(sync, a, p[worst])), pop, learner.params
        )
        # Where the last synced learner ended up in this epoch (their "RL selection rate").
        slot = jnp.maximum(state.learner_slot, 0)
        outcome = jnp.where(
            state.learner_slot < 0,
            -1,
            jnp.where(plan.is_elite[slot], 0, jnp.where(plan.is_selected[slot], 1, 2)),
        )
        new_state = ERLState(
            pop=pop,
            champion=core.take(state.pop, jnp.argmax(fitness)),
            learner=learner,
            target_actor=target_actor,
            critic=critic,
            replay=buffer,
            ou_state=ou_state,
            learner_slot=jnp.where(sync, worst, -1).astype(jnp.int32),
            key=key,
            total_steps=state.total_steps + counted,
            generation=generation,
        )
        metrics = {
            **core.metrics_header(new_state, state.total_steps, evaluation.episode_return),
            "fitness_mean": fitness.mean(),
            "fitness_max": fitness.max(),
            "learner_return": stored.episode_return[-1],
            "synced": sync,
            "learner_outcome": outcome.astype(jnp.int32),  # -1 none, 0 elite, 1 selected, 2 not
            "critic_loss": train_metrics["critic_loss"],
            "actor_loss": train_metrics["actor_loss"],
            "critic_steps": jnp.where(learning, counted, 0),
        }
        metrics["nonfinite"] = guards.nonfinite_mask(
            {
                "mean_params": new_state.champion,
                "population": pop,
                "critic_params": critic.params,
                "target_critic_params": critic.target_params,
                "critic_loss": metrics["critic_loss"],
                "actor_loss": metrics["actor_loss"],
                "fitness": fitness,
                "eval_return": evaluation.episode_return,
                "transitions": guards.valid_only(stored.transitions, stored.mask),
                "physics_overflow": (stored.physics_overflow, evaluation.physics_overflow),
            }
        )
        return new_state, metrics

    return Trainer(init, step, env, actor, obs_size, final_eval)


def _check(config: Config) -> None:
    common.check_step_impls(config)
    if max(1, int(config.erl_elite_fraction * config.pop_size)) >= config.pop_size:
        raise ValueError(
            f"erl_elite_fraction={config.erl_elite_fraction} leaves no offspring in "
            f"pop_size={config.pop_size}"
        )


register(
    AlgoSpec(
        name="erl",
        summary="ERL (Khadka & Tumer 2018): a genetic population and one DDPG learner",
        make_trainer=make_trainer,
        policy=lambda state: state.policy_params,
        episodes_per_generation=lambda c: c.pop_size * c.erl_num_evals + 1,
        play_rows=lambda c: c.pop_size * c.erl_num_evals + 1 + c.num_eval_episodes,
        uses_critic=lambda c: True,
        twin_critic=False,
        defaults=DEFAULTS,
        check=_check,
    )
)
