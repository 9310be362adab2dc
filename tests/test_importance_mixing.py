"""Importance mixing (the paper's Algorithm 2) against hand-worked cases and NumPy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import compile_fast, tiny_config

from cemrl_jax import importance_mixing as im
from cemrl_jax import make_train


def gauss2(x, y):
    """A 2-D diagonal Gaussian's parameters as a two-leaf pytree (one coordinate per leaf)."""
    return {"x": jnp.array([x], jnp.float32), "y": jnp.array([y], jnp.float32)}


def log_pdf(z, mean, var):
    """Independent NumPy log density of a diagonal Gaussian, 2*pi included."""
    z, mean, var = (np.asarray(a, np.float64) for a in (z, mean, var))
    return float(np.sum(-0.5 * (z - mean) ** 2 / var - 0.5 * np.log(2 * np.pi * var)))


# p_old = N((0, 0), diag(1, 1)), p_new = N((1, 0), diag(1, 4)).
OLD_MEAN, OLD_VAR = gauss2(0.0, 0.0), gauss2(1.0, 1.0)
NEW_MEAN, NEW_VAR = gauss2(1.0, 0.0), gauss2(1.0, 4.0)


def stack(points):
    return {"x": jnp.array([[p[0]] for p in points]), "y": jnp.array([[p[1]] for p in points])}


assemble = jax.jit(im.assemble)  # once per N: quicker than op-by-op dispatch
acceptance_probabilities = jax.jit(im.acceptance_probabilities)


def test_log_density_ratio_matches_numpy():
    for point in [(0.5, 1.0), (2.0, 0.0), (-3.0, 5.0), (1.0, 0.0)]:
        expected = log_pdf(point, (1, 0), (1, 4)) - log_pdf(point, (0, 0), (1, 1))
        actual = im.log_density_ratio(gauss2(*point), NEW_MEAN, NEW_VAR, OLD_MEAN, OLD_VAR)
        np.testing.assert_allclose(float(actual), expected, rtol=1e-6, atol=1e-6)


def test_acceptance_probabilities_by_hand():
    # Worked by hand (Algorithm 2):
    #   keep z = (0.5, 1):  log p_new - log p_old = -0.5 (0.25 + 0.25) - 0.5 ln 4 + 0.5 (0.25 + 1)
    #                       = -0.318147  ->  min(1, e^-0.318147) = 0.727496
    #   keep z = (1, 0):    -0.5 ln 4 + 0.5 = -0.193147  ->  0.824360
    #   keep z = (3, 3):    -0.5 (4 + 9/4) - 0.5 ln 4 + 0.5 (9 + 9) = 5.181853  ->  1
    #   accept z' = (2, 0): log p_old - log p_new = -2 + 0.5 + 0.5 ln 4 = -0.806853
    #                       ->  max(0, 1 - e^-0.806853) = 0.553740
    #   accept z' = (0, 0): 0 + 0.5 + 0.5 ln 4 = 1.193147  ->  max(0, 1 - 3.297) = 0
    #   accept z' = (1, 0) (the new mean): -0.5 + 0.5 ln 4 = 0.193147  ->  max(0, 1 - 1.213) = 0
    old = stack([(0.5, 1.0), (1.0, 0.0), (3.0, 3.0)])
    new = stack([(2.0, 0.0), (0.0, 0.0), (1.0, 0.0)])
    state = im.MixingState(old, jnp.zeros(3), jnp.ones(3, bool), OLD_MEAN, OLD_VAR)
    keep, accept = acceptance_probabilities(old, new, state, NEW_MEAN, NEW_VAR)
    np.testing.assert_allclose(keep, [0.727496, 0.824360, 1.0], atol=1e-5)
    np.testing.assert_allclose(accept, [0.553740, 0.0, 0.0], atol=1e-5)


@pytest.mark.parametrize(
    "accept_old, accept_new, drop, picked, count",
    [
        # o0, n0 | o1 (3 gathered: stop after iteration 1) -> o0, n0, o1
        ([1, 1, 0], [1, 0, 1], 0.0, [0, 1, 2], 3),
        # o0 | o1, n1 -> 3 > N = 2: drop the k-th taken, k = floor(0.5 * 3) = 1 (o1)
        ([1, 1], [0, 1], 0.5, [0, 3], 2),
        # ... k = floor(0.9 * 3) = 2 (n1)
        ([1, 1], [0, 1], 0.9, [0, 2], 2),
        # only n0: one candidate, two fresh samples fill up
        ([0, 0, 0], [1, 0, 0], 0.0, [1], 1),
        # every old one, no new one: the whole old generation is reused
        ([1, 1, 1], [0, 0, 0], 0.0, [0, 2, 4], 3),
        # stop after iteration 0: later acceptances are never looked at
        ([1, 1], [1, 1], 0.0, [0, 1], 2),
    ],
)
def test_assemble_follows_algorithm_2(accept_old, accept_new, drop, picked, count):
    got_picked, got_count = assemble(
        jnp.array(accept_old, bool), jnp.array(accept_new, bool), jnp.float32(drop)
    )
    assert int(got_count) == count
    np.testing.assert_array_equal(np.asarray(got_picked)[:count], picked)


OLD_1D = {"w": jnp.array([0.0])}, {"w": jnp.array([1.0])}
NEW_1D = {"w": jnp.array([0.5])}, {"w": jnp.array([2.25])}


@jax.vmap
def sample_old(key):
    """An old generation of 4 drawn from OLD_1D."""
    return im.sample(key, *OLD_1D, 4)


@jax.vmap
def mix_old(key, samples, valid):
    """`samples` (fitness 10 w) mixed into NEW_1D."""
    state = im.MixingState(samples, 10.0 * samples["w"][:, 0], valid, *OLD_1D)
    return im.mix(key, state, *NEW_1D)


NUM = 20_000  # mixings per test


@pytest.fixture(scope="module")
def mixer():
    """(key [NUM], valid [NUM, 4]) -> (old generation, mixed one): the old generation drawn in
    a program of its own and mixed in another, as a run keeps it in its state between
    generations (so a reused individual is the old one's very bits)."""
    keys, valid = jax.random.split(jax.random.key(0), NUM), jnp.ones((NUM, 4), bool)
    sample = compile_fast(sample_old, keys)
    mix = compile_fast(mix_old, keys, sample(keys), valid)

    def run(keys, valid):
        key_old, key_mix = jnp.moveaxis(jax.vmap(jax.random.split)(keys), 1, 0)
        old = sample(key_old)
        return old, mix(key_mix, old, valid)

    return run


def test_mixed_generation_is_distributed_as_the_new_one_and_keeps_its_fitness(mixer):
    old, mixed = mixer(jax.random.split(jax.random.key(0), NUM), jnp.ones((NUM, 4), bool))
    w = np.asarray(mixed.samples["w"][..., 0])  # [num, 4]
    reused = np.asarray(mixed.reused)
    assert abs(w.mean() - 0.5) < 0.03 and abs(w.var() - 2.25) < 0.08
    assert 0.3 < reused.mean() < 0.9  # both sources contribute
    # A reused individual is one of the old ones, with that individual's own fitness.
    np.testing.assert_allclose(np.asarray(mixed.fitness)[reused], 10.0 * w[reused], rtol=1e-6)
    old_w = np.asarray(old["w"][..., 0])
    assert all(w[i, j] in old_w[i] for i, j in zip(*np.nonzero(reused[:200]), strict=True))


def test_invalid_old_individuals_are_never_reused(mixer):
    valid = jnp.zeros((NUM, 4), bool).at[:, 1].set(True)  # e.g. the elite slot stays invalid
    old, mixed = mixer(jax.random.split(jax.random.key(1), NUM), valid)
    w, old_w = np.asarray(mixed.samples["w"][..., 0]), np.asarray(old["w"][..., 0])
    reused = np.asarray(mixed.reused)
    assert reused.sum(axis=1).max() == 1  # only old individual 1 may come back
    np.testing.assert_array_equal(w[reused], old_w[:, 1][reused.any(axis=1)])


@pytest.fixture(scope="module")
def cem_mixing_run():
    config = tiny_config(algo="cem", importance_mixing=True, total_steps=600, num_eval_episodes=1)
    key = jax.random.key(0)
    _, metrics = compile_fast(make_train(config), key)(key)
    return config, jax.tree.map(np.asarray, metrics)


def test_cem_counts_only_simulated_individuals(cem_mixing_run):
    config, m = cem_mixing_run
    valid = m["valid"] & ~m["final_eval"]  # the generations
    steps = np.diff(np.concatenate([[0], m["env_steps"][valid]]))
    simulated = config.pop_size - m["num_reused"][valid]
    # `toy` never terminates: every simulated episode lasts episode_length steps.
    np.testing.assert_array_equal(steps, simulated * config.episode_length)
    assert m["num_reused"][valid][0] == 0  # nothing to reuse in the first generation
    assert m["num_reused"][valid].sum() > 0
    assert (m["nonfinite"][valid] == 0).all()


def test_reused_individuals_are_not_played():
    """A generation that reuses every individual plays only the mean's evaluation episodes.

    The archive holds still-standing individuals (zero parameters: action 0, so on
    `toy_terminating` they would mostly last the whole time limit) and its distribution is the
    current one, so Algorithm 2 keeps every one of them (p_new / p_old = 1) and accepts no new
    sample (1 - p_old / p_new = 0). The mean runs away (action +1 on both axes) and leaves the
    radius within 19 steps from any start, so the batch must stop then, not at the time limit.
    """
    from cemrl_jax import make_trainer
    from cemrl_jax.rollout import rollout

    config = tiny_config(
        algo="cem", env="toy_terminating", importance_mixing=True, pop_size=4, num_learners=0,
        episode_length=40, total_steps=400,
    )  # fmt: skip
    trainer = make_trainer(config)
    state = trainer.init(jax.random.key(3))
    out = f"TorchDense_{len(config.actor_hidden)}"

    def runaway(path, x):
        is_bias = any(getattr(k, "key", None) == out for k in path) and x.ndim == 1
        return jnp.full_like(x, 5.0) if is_bias else jnp.zeros_like(x)

    mean = jax.tree_util.tree_map_with_path(runaway, state.cem.mean)
    still = jax.tree.map(lambda m: jnp.zeros((config.pop_size, *m.shape)), mean)
    old_fitness = jnp.array([3.0, -1.0, 2.0, 0.5])
    archive = im.MixingState(still, old_fitness, jnp.ones(4, bool), mean, state.cem.var)
    state = state.replace(cem=state.cem.replace(mean=mean), mixing=archive)
    # Played, a still-standing individual lasts the whole time limit from most starts.
    lengths = [
        int(rollout(k, trainer.env, trainer.actor.apply, jax.tree.map(lambda x: x[0], still), 40)
            .length)
        for k in jax.random.split(jax.random.key(4), 4)
    ]  # fmt: skip
    assert max(lengths) == config.episode_length

    _, m = compile_fast(trainer.step, state)(state)
    assert int(m["num_reused"]) == config.pop_size
    assert int(m["env_steps"]) == 0  # nothing counted
    np.testing.assert_allclose(float(m["fitness_mean"]), float(old_fitness.mean()), rtol=1e-6)
    # The batch ran as long as the mean's runaway episodes, not as the reused ones would have.
    assert 1 <= int(m["play_steps"]) <= 19 < config.episode_length
