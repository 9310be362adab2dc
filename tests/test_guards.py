"""The non-finite detector: unit behaviour, and divergence injected into the trainer."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tiny_config

from cemrl_jax import guards, make_trainer


def bit(name: str) -> int:
    return 1 << guards.QUANTITIES.index(name)


def test_all_finite_is_zero():
    named = {
        "mean_params": {"a": jnp.ones(3), "b": {"c": jnp.zeros((2, 2))}},
        "fitness": jnp.ones(4),
    }
    assert int(jax.jit(guards.nonfinite_mask)(named)) == 0


@pytest.mark.parametrize("bad", [jnp.nan, jnp.inf, -jnp.inf])
@pytest.mark.parametrize("name", guards.QUANTITIES)
def test_each_quantity_sets_its_own_bit(name, bad):
    named = {q: {"w": jnp.ones((2, 3)), "b": jnp.ones(3)} for q in guards.QUANTITIES}
    named[name] = {
        "w": jnp.ones((2, 3)).at[1, 2].set(bad),
        "b": jnp.ones(3),
    }  # one entry of one leaf
    mask = int(jax.jit(guards.nonfinite_mask)(named))
    assert mask == bit(name)
    assert guards.describe(mask) == [name]


def test_several_bits_and_describe_order():
    named = {
        "fitness": jnp.array([1.0, jnp.nan]),
        "variance": jnp.array([jnp.inf]),
        "critic_loss": 1.0,
    }
    mask = int(guards.nonfinite_mask(named))
    assert mask == bit("fitness") | bit("variance")
    assert guards.describe(mask) == ["variance", "fitness"]  # QUANTITIES order
    assert guards.describe(0) == []


def test_none_integers_and_absent_names_are_ignored():
    named = {"critic_params": None, "population": {"count": jnp.int32(3), "w": jnp.ones(2)}}
    assert int(guards.nonfinite_mask(named)) == 0
    assert int(guards.nonfinite_mask({})) == 0


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="critic"):
        guards.nonfinite_mask({"critic": jnp.ones(2)})  # not a quantity name
    with pytest.raises(ValueError):
        guards.describe(1 << len(guards.QUANTITIES))
    with pytest.raises(ValueError):
        guards.describe(-1)


def test_valid_only_hides_masked_steps():
    mask = jnp.array([[True, False], [True, True]])
    tree = {"obs": jnp.array([[[1.0, 2.0], [jnp.nan, 0.0]], [[3.0, 4.0], [5.0, 6.0]]])}
    tree["reward"] = jnp.array([[1.0, jnp.inf], [2.0, 3.0]])
    out = guards.valid_only(tree, mask)
    assert int(guards.nonfinite_mask({"transitions": out})) == 0
    np.testing.assert_array_equal(out["obs"][1], tree["obs"][1])
    assert int(guards.nonfinite_mask({"transitions": tree})) == bit("transitions")


# --- divergence injected into the trainer --------------------------------------------------------


def run_generations(config, num):
    trainer = make_trainer(config)
    step = jax.jit(trainer.step)
    state = jax.jit(trainer.init)(jax.random.key(0))
    masks = []
    for _ in range(num):
        state, metrics = step(state)
        masks.append(int(metrics["nonfinite"]))
    return masks


def test_nan_reward_is_flagged_at_the_first_generation():
    """toy_nan emits NaN rewards from step 5 on: fitness, evaluation and transitions go bad."""
    config = tiny_config(env="toy_nan", algo="cem", num_learners=0)
    masks = run_generations(config, 2)
    expected = {"fitness", "eval_return", "transitions"}
    assert expected <= set(guards.describe(masks[0]))
    assert "critic_params" not in guards.describe(masks[0])  # algo=cem has no critic


def test_absurd_learning_rate_is_flagged_once_learning_starts():
    config = tiny_config(critic_lr=1e30, actor_lr=1e30, start_steps=0)
    masks = run_generations(config, 3)
    assert masks[0] == 0  # generation 1 has no gradient steps (0 counted steps so far)
    assert masks[1] != 0 and masks[2] != 0
    names = set(guards.describe(masks[1]))
    assert {"critic_params", "target_critic_params"} & names, names
