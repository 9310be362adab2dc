"""Config: reference defaults, and every bad value rejected with a message naming the field."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import pytest

from cemrl_jax import Config, make_trainer

# The authors' reference code (docs/faithfulness.md).
REFERENCE = {
    "algo": "cem_td3",
    "backend": "mjx",
    "episode_length": 1000,
    "total_steps": 1_000_000,
    "start_steps": 10_000,
    "pop_size": 10,
    "num_learners": 5,
    "num_elites": 5,
    "sigma_init": 1e-3,
    "damp_init": 1e-3,
    "damp_final": 1e-5,
    "damp_tau": 0.95,
    "weights": "log",
    "var_scale": "reference",
    "antithetic": True,
    "elitism": False,
    "actor_hidden": (400, 300),
    "critic_hidden": (400, 300),
    "actor_activation": "tanh",
    "layer_norm": False,
    "actor_lr": 1e-3,
    "critic_lr": 1e-3,
    "discount": 0.99,
    "tau": 5e-3,
    "batch_size": 100,
    "buffer_size": 1_000_000,
    "policy_noise": 0.2,
    "noise_clip": 0.5,
    "num_eval_episodes": 10,
}


def test_defaults_are_the_reference_values():
    config = Config()
    for name, value in REFERENCE.items():
        assert getattr(config, name) == value, name
    assert config.twin_critic and config.uses_critic


def test_derived_values():
    assert not Config(algo="cem_ddpg").twin_critic
    assert not Config(algo="cem").uses_critic
    # Worst case: every episode ends after one step, pop_size counted steps per generation.
    assert Config(env="toy", total_steps=95, episode_length=5).generation_bound == 11
    assert Config(env="toy", max_generations=7).generation_bound == 7


def test_lists_become_tuples_and_ints_become_floats():
    config = Config(env="toy", actor_hidden=[8, 4], critic_hidden=[3], actor_lr=1)
    assert config.actor_hidden == (8, 4) and config.critic_hidden == (3,)
    assert isinstance(config.actor_lr, float) and config.actor_lr == 1.0
    hash(config)  # usable as a static argument


# (overrides, the field the message must name)
INVALID = [
    ({"algo": "ppo"}, "algo"),
    ({"episode_length": 0}, "episode_length"),
    ({"total_steps": 0}, "total_steps"),
    ({"start_steps": -1}, "start_steps"),
    ({"pop_size": 1, "antithetic": False, "num_learners": 1, "num_elites": 1}, "pop_size"),
    ({"pop_size": 7}, "pop_size"),  # antithetic needs an even population
    ({"num_learners": -1}, "num_learners"),
    ({"num_learners": 11}, "num_learners"),
    ({"num_learners": 0}, "num_learners"),  # cem_td3 needs learners
    ({"num_learners": 0, "algo": "cem_ddpg"}, "num_learners"),
    ({"num_learners": 10, "elitism": True}, "num_learners"),  # the elite needs a CEM-only slot
    ({"num_elites": 0}, "num_elites"),
    ({"num_elites": 11}, "num_elites"),
    ({"sigma_init": 0.0}, "sigma_init"),
    ({"sigma_init": -1e-3}, "sigma_init"),
    ({"sigma_init": math.nan}, "sigma_init"),
    ({"sigma_init": math.inf}, "sigma_init"),
    ({"actor_lr": 0.0}, "actor_lr"),
    ({"critic_lr": -1e-3}, "critic_lr"),
    ({"critic_lr": math.nan}, "critic_lr"),
    ({"tau": 0.0}, "tau"),
    ({"tau": 1.5}, "tau"),
    ({"tau": math.nan}, "tau"),
    ({"damp_init": -1e-3}, "damp_init"),
    ({"damp_final": math.nan}, "damp_final"),
    ({"policy_noise": -0.1}, "policy_noise"),
    ({"noise_clip": math.inf}, "noise_clip"),
    ({"damp_tau": 1.5}, "damp_tau"),
    ({"damp_tau": -0.1}, "damp_tau"),
    ({"damp_tau": math.nan}, "damp_tau"),
    ({"discount": 1.01}, "discount"),
    ({"discount": -0.1}, "discount"),
    ({"discount": math.nan}, "discount"),
    ({"weights": "linear"}, "weights"),
    ({"var_scale": "both"}, "var_scale"),
    ({"actor_activation": "sigmoid"}, "actor_activation"),
    ({"actor_hidden": ()}, "actor_hidden"),
    ({"actor_hidden": (0,)}, "actor_hidden"),
    ({"actor_hidden": (16, -1)}, "actor_hidden"),
    ({"critic_hidden": ()}, "critic_hidden"),
    ({"critic_hidden": (1.5,)}, "critic_hidden"),
    ({"critic_hidden": (True,)}, "critic_hidden"),
    ({"batch_size": 0}, "batch_size"),
    ({"buffer_size": 50, "batch_size": 100}, "buffer_size"),
    ({"num_eval_episodes": 0}, "num_eval_episodes"),
    ({"max_generations": -1}, "max_generations"),
    ({"total_steps": 9_999}, "total_steps"),  # less than one generation (10 x 1000 steps)
    ({"algo": "multi_td3", "total_steps": 4_999}, "total_steps"),  # 5 actors' episodes
    ({"loop_unroll": 0}, "loop_unroll"),
    ({"solver_iterations": -1}, "solver_iterations"),
    ({"solver_ls_iterations": -2}, "solver_ls_iterations"),
    ({"solver_ls_iterations": 10, "env": "hopper", "backend": "positional"}, "solver_"),
    # wrong types
    ({"pop_size": "10"}, "pop_size"),
    ({"pop_size": 10.0}, "pop_size"),
    ({"pop_size": True}, "pop_size"),
    ({"actor_lr": "1e-3"}, "actor_lr"),
    ({"actor_lr": True}, "actor_lr"),
    ({"antithetic": 1}, "antithetic"),
    ({"elitism": "yes"}, "elitism"),
    ({"weights": 1}, "weights"),
    ({"actor_hidden": 16}, "actor_hidden"),
    # backends (environments: make_trainer, below)
    ({"backend": "cuda"}, "backend"),
    ({"physics": "gpu"}, "physics"),
]


@pytest.mark.parametrize(
    "overrides, field", INVALID, ids=[f"{f}-{i}" for i, (_, f) in enumerate(INVALID)]
)
def test_invalid_values_raise_naming_the_field(overrides, field):
    values = {"env": "toy", **overrides}
    with pytest.raises(ValueError) as info:
        Config(**values)
    assert f"{field}=" in str(info.value) or field in str(info.value), str(info.value)
    # The same check applies to replace() and from_dict(): they build a Config too.
    with pytest.raises(ValueError):
        Config.from_dict(values)
    with pytest.raises(ValueError):
        Config(env="toy").replace(**overrides)


VALID_EDGES = [
    {"discount": 0.0},
    {"discount": 1.0},
    {"tau": 1.0},
    {"damp_tau": 0.0},
    {"damp_tau": 1.0},
    {"damp_init": 0.0, "damp_final": 0.0},
    {"policy_noise": 0.0, "noise_clip": 0.0},
    {"pop_size": 3, "antithetic": False, "num_learners": 1, "num_elites": 3},
    {"algo": "cem", "num_learners": 0},
    {"num_learners": 10},  # every individual a learner (no elitism)
    {"num_learners": 9, "elitism": True},
    {"start_steps": 0},
    {"buffer_size": 100, "batch_size": 100},
    {"episode_length": 1, "total_steps": 10},  # the smallest budget: one generation
    {"algo": "td3", "total_steps": 1_000},  # td3's generation is one episode
]


@pytest.mark.parametrize("overrides", VALID_EDGES)
def test_edge_values_are_accepted(overrides):
    config = Config(**{"env": "toy", **overrides})
    for name, value in overrides.items():
        assert getattr(config, name) == value


def test_from_dict_rejects_unknown_keys_listing_the_valid_ones():
    with pytest.raises(ValueError) as info:
        Config.from_dict({"env": "toy", "popsize": 10, "lr": 1e-3})
    message = str(info.value)
    assert "popsize" in message and "lr" in message
    for field in dataclasses.fields(Config):
        assert field.name in message


def test_from_dict_round_trip():
    config = Config(env="toy", pop_size=6, actor_hidden=(8,), weights="uniform")
    assert Config.from_dict(config.to_dict()) == config


def test_unknown_env_lists_the_valid_names():
    """The environment is checked where environments are made: make_trainer, before compiling."""
    with pytest.raises(ValueError) as info:
        make_trainer(Config(env="hoper"))
    message = str(info.value)
    assert "hoper" in message
    for name in ("toy", "toy_terminating", "toy_nan", "ant", "hopper", "halfcheetah", "walker2d"):
        assert name in message


@pytest.mark.parametrize(
    "overrides, field",
    [({"env": "nope"}, "env"), ({"env": "swimmer"}, "backend"), ({"physics": "warp"}, "physics")],
)
def test_bad_environments_are_refused_by_make_trainer(overrides, field):
    config = Config(**{"env": "toy", **overrides})  # builds: Config imports no Brax
    with pytest.raises(ValueError, match=field):
        make_trainer(config)


def test_swimmer_is_generalized_only():
    with pytest.raises(ValueError, match="swimmer"):
        make_trainer(Config(env="swimmer"))  # backend=mjx by default
    assert Config(env="swimmer", backend="generalized").backend == "generalized"


def test_building_a_config_and_tracing_a_toy_run_import_no_brax():
    """Brax's import (MJX and MuJoCo Warp with it) takes seconds: a Config, the command line's
    module and a whole toy run, traced, import neither Brax nor MuJoCo."""
    code = (
        "import sys; from cemrl_jax import Config; "
        "c = Config(algo='erl', env='hopper'); c.episodes_per_generation; c.twin_critic; "
        "assert 'brax' not in sys.modules, 'brax imported'; "
        "import jax, experiments.run; from cemrl_jax import make_train; "
        "toy = Config(env='toy_terminating', actor_hidden=(4,), critic_hidden=(4,), "
        "pop_size=2, num_learners=1, num_elites=1, batch_size=4, buffer_size=100, "
        "start_steps=4, total_steps=40, episode_length=4); "
        "jax.eval_shape(make_train(toy), jax.random.key(0)); "
        "assert 'brax' not in sys.modules, 'brax imported'; "
        "assert 'mujoco' not in sys.modules, 'mujoco imported'"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_the_algorithms_spec_sets_its_defaults_from_python():
    """Config(algo="erl") gets ERL's DDPG settings; what the caller passes wins."""
    from cemrl_jax.algos.erl import DEFAULTS

    erl = Config(algo="erl", env="toy")
    for name, value in DEFAULTS.items():
        assert getattr(erl, name) == value, name
    assert erl.actor_hidden != Config(env="toy").actor_hidden  # not CEM-RL's 400-300
    mine = Config(algo="erl", env="toy", actor_lr=1e-2)
    assert mine.actor_lr == 1e-2 and mine.critic_lr == DEFAULTS["critic_lr"]
    assert Config.from_dict(erl.to_dict()) == erl  # saved configs hold the resolved values
    assert Config.from_dict({"algo": "erl", "env": "toy", "actor_lr": None}) == erl


def test_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        Config(env="toy").pop_size = 4


def test_the_command_line_gets_the_algorithms_defaults_too():
    """Hydra's composed config leaves ERL's fields unset, so Config applies the spec's values."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from cemrl_jax.algos.erl import DEFAULTS
    from experiments.run import CONF_DIR, _register_hydra, build

    _register_hydra()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        for overrides, want in (
            (["algo=erl", "env=toy"], DEFAULTS["actor_lr"]),
            (["algo=erl", "env=toy", "actor_lr=0.01"], 0.01),
            (["algo=cem_td3", "env=toy"], Config(env="toy").actor_lr),
        ):
            cfg = compose(config_name="config", overrides=overrides)
            values = OmegaConf.to_container(cfg, resolve=False)
            values.pop("hydra", None)
            config, _, _ = build(values, [])
            assert config.actor_lr == want, overrides
    assert config.actor_hidden == Config(env="toy").actor_hidden


def test_num_elites_follows_half_the_population_unless_given():
    """The reference's rule, K = pop_size // 2, whenever num_elites is not given."""
    assert Config(env="toy", pop_size=20).num_elites == 10
    assert Config(env="toy", pop_size=6, num_learners=3).num_elites == 3
    assert Config(env="toy", pop_size=20, num_elites=3).num_elites == 3  # given: kept
    # replace() keeps the rule of the config it starts from.
    assert Config(env="toy").replace(pop_size=20).num_elites == 10
    assert Config(env="toy", num_elites=4).replace(pop_size=20).num_elites == 4
    with pytest.raises(ValueError, match="num_elites"):
        Config(env="toy", pop_size=4, num_learners=2, num_elites=5)
