"""TD3 / DDPG losses and updates against a NumPy forward pass written from the Flax parameters."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tiny_config

from cemrl_jax.networks import make_actor, make_critic
from cemrl_jax.replay import Transition
from cemrl_jax.td3 import make_td3

OBS, ACT, BATCH = 2, 2, 8


# --- the networks in NumPy (float64) --------------------------------------------------------------


def np_layers(params: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    layers = sorted(params, key=lambda name: int(name.rsplit("_", 1)[1]))  # TorchDense_0, 1, ...
    return [
        (np.asarray(params[n]["kernel"], np.float64), np.asarray(params[n]["bias"], np.float64))
        for n in layers
    ]


def np_mlp(layers, x, activation):
    for kernel, bias in layers[:-1]:
        x = activation(x @ kernel + bias)
    kernel, bias = layers[-1]
    return x @ kernel + bias


def np_actor(params, obs):
    """obs -> tanh hidden layers -> linear -> tanh (max_action 1)."""
    return np.tanh(np_mlp(np_layers(params["params"]["MLP_0"]), obs, np.tanh))


def np_critic(params, obs, action):
    """[num_critics, B]: each twin is concat(obs, act) -> leaky_relu(0.01) layers -> 1."""
    stacked = params["params"]["VmapMLP_0"]
    num_critics = next(iter(stacked.values()))["kernel"].shape[0]
    x = np.concatenate([obs, action], axis=-1)
    leaky = lambda h: np.where(h > 0, h, 0.01 * h)
    heads = []
    for j in range(num_critics):
        one = jax.tree.map(lambda p, j=j: p[j], stacked)
        heads.append(np_mlp(np_layers(one), x, leaky)[..., 0])
    return np.stack(heads)


def np_critic_loss(config, critic, target, actor, batch, noise):
    """sum_j mean((Q_j(s, a) - y)^2), y = r + gamma (1 - d) min_j Q'_j(s', a'), in float64."""
    b = jax.tree.map(lambda x: np.asarray(x, np.float64), batch)
    next_action = np_actor(actor, b.next_obs)
    if noise is not None:
        next_action = np.clip(next_action + noise, -1.0, 1.0)
    next_q = np_critic(target, b.next_obs, next_action).min(axis=0)
    y = b.reward + config.discount * (1.0 - b.done) * next_q
    q = np_critic(critic, b.obs, b.action)
    return np.mean((q - y) ** 2, axis=-1).sum()


def np_target_noise(config, key, shape):
    """The target-policy smoothing noise drawn the way td3.py draws it, then clipped."""
    normal = np.asarray(jax.random.normal(key, shape), np.float64)
    return np.clip(config.policy_noise * normal, -config.noise_clip, config.noise_clip)


# --- fixtures -------------------------------------------------------------------------------------


def make_batch(seed: int, obs_scale: float = 1.0) -> Transition:
    rng = np.random.default_rng(seed)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return Transition(
        obs=f32(obs_scale * rng.standard_normal((BATCH, OBS))),
        action=f32(rng.uniform(-1, 1, (BATCH, ACT))),
        reward=f32(rng.standard_normal(BATCH)),
        next_obs=f32(obs_scale * rng.standard_normal((BATCH, OBS))),
        done=f32(np.arange(BATCH) % 3 == 0),  # some terminal rows: no bootstrap there
    )


TD3_CONFIG = tiny_config(actor_hidden=(5,), critic_hidden=(6, 4), discount=0.9)
DDPG_CONFIG = TD3_CONFIG.replace(algo="cem_ddpg")


@functools.cache
def network_params(twin_critic: bool):
    """Actor, critic and (different) target parameters, initialised once per critic count."""
    config = TD3_CONFIG if twin_critic else DDPG_CONFIG
    actor, critic = make_actor(config, ACT), make_critic(config)
    key_actor, key_critic, key_target = jax.random.split(jax.random.key(0), 3)
    actor_params = jax.jit(actor.init)(key_actor, jnp.zeros(OBS))  # jit: eager init is slow
    critic_init = jax.jit(critic.init)
    critic_params = critic_init(key_critic, jnp.zeros(OBS), jnp.zeros(ACT))
    # A target unlike the critic, so that using the wrong one shows.
    target_params = critic_init(key_target, jnp.zeros(OBS), jnp.zeros(ACT))
    return actor_params, critic_params, target_params


def setup(config, actor_scale=1.0):
    actor_params, critic_params, target_params = network_params(config.twin_critic)
    actor_params = jax.tree.map(lambda p: actor_scale * p, actor_params)
    td3 = make_td3(config, make_actor(config, ACT), make_critic(config))
    td3 = td3._replace(critic_loss=jax.jit(td3.critic_loss), actor_loss=jax.jit(td3.actor_loss))
    return td3, actor_params, critic_params, target_params


def test_numpy_networks_match_flax():
    td3, actor_params, critic_params, _ = setup(TD3_CONFIG)
    actor, critic = make_actor(TD3_CONFIG, ACT), make_critic(TD3_CONFIG)
    batch = make_batch(1)
    pi = jax.jit(actor.apply)(actor_params, batch.obs)
    # float32 against float64: atol for outputs near 0 (an action of 3e-3 is off by 5e-8 on
    # some CPUs, where XLA's matmul kernels sum in another order)
    np.testing.assert_allclose(pi, np_actor(actor_params, batch.obs), rtol=1e-5, atol=1e-7)
    q = jax.jit(critic.apply)(critic_params, batch.obs, batch.action)
    assert q.shape == (2, BATCH)
    np.testing.assert_allclose(q, np_critic(critic_params, batch.obs, batch.action), rtol=1e-5,
                               atol=1e-7)
    assert not np.allclose(q[0], q[1])  # two independent twins


def test_critic_loss_without_target_noise():
    config = TD3_CONFIG.replace(policy_noise=0.0)
    td3, actor_params, critic_params, target_params = setup(config)
    batch = make_batch(2)
    for seed in (0, 1):  # no noise: the key does not matter
        loss = td3.critic_loss(
            critic_params, target_params, actor_params, batch, jax.random.key(seed)
        )
        expected = np_critic_loss(config, critic_params, target_params, actor_params, batch, None)
        np.testing.assert_allclose(loss, expected, rtol=1e-5)


def test_critic_loss_with_clipped_target_noise():
    """Large noise: every component is clipped to +-noise_clip, and a' is clipped to [-1, 1]."""
    config = TD3_CONFIG.replace(policy_noise=5.0, noise_clip=0.3)
    # A saturated actor (|pi| ~ 1), so that pi + noise leaves [-1, 1] and the action clip matters.
    td3, actor_params, critic_params, target_params = setup(config, actor_scale=4.0)
    batch = make_batch(3, obs_scale=3.0)
    key = jax.random.key(11)
    noise = np_target_noise(config, key, (BATCH, ACT))
    assert np.mean(np.isclose(np.abs(noise), 0.3)) > 0.8  # the noise clip is active
    pi = np_actor(actor_params, np.asarray(batch.next_obs, np.float64))
    assert np.any(np.abs(pi + noise) > 1.0)  # the action clip is active
    loss = td3.critic_loss(critic_params, target_params, actor_params, batch, key)
    expected = np_critic_loss(config, critic_params, target_params, actor_params, batch, noise)
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    # Without either clip the value would differ: the test can tell.
    unclipped = np_critic_loss(
        config.replace(noise_clip=100.0),
        critic_params,
        target_params,
        actor_params,
        batch,
        5.0 * np.asarray(jax.random.normal(key, (BATCH, ACT))),
    )
    assert not np.isclose(unclipped, expected, rtol=1e-3)


def test_critic_loss_with_default_noise():
    config = TD3_CONFIG  # policy_noise 0.2, noise_clip 0.5: some components clipped, most not
    td3, actor_params, critic_params, target_params = setup(config)
    batch = make_batch(4)
    key = jax.random.key(5)
    noise = np_target_noise(config, key, (BATCH, ACT))
    loss = td3.critic_loss(critic_params, target_params, actor_params, batch, key)
    expected = np_critic_loss(config, critic_params, target_params, actor_params, batch, noise)
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    noiseless = np_critic_loss(config, critic_params, target_params, actor_params, batch, None)
    assert not np.isclose(loss, noiseless, rtol=1e-4)  # the noise is really there


@pytest.mark.parametrize("offset", [-10.0, 10.0])
def test_actor_loss_is_minus_mean_q1(offset):
    """Q2 = Q1 + offset everywhere: min, max or Q2 instead of Q1 would all give another value."""
    td3, actor_params, critic_params, _ = setup(TD3_CONFIG)
    last = sorted(critic_params["params"]["VmapMLP_0"])[-1]  # the output layer

    def twin_of_q1(path, p):  # twin 1 := twin 0, its output bias shifted by `offset`
        p = p.at[1].set(p[0])
        if last in jax.tree_util.keystr(path) and "bias" in jax.tree_util.keystr(path):
            p = p.at[1].add(offset)
        return p

    critic_params = jax.tree_util.tree_map_with_path(twin_of_q1, critic_params)
    batch = make_batch(5)
    obs = np.asarray(batch.obs, np.float64)
    q = np_critic(critic_params, obs, np_actor(actor_params, obs))
    np.testing.assert_allclose(q[1] - q[0], offset, rtol=1e-5)
    loss = td3.actor_loss(actor_params, critic_params, batch)
    np.testing.assert_allclose(loss, -q[0].mean(), rtol=1e-5)


def test_update_critic_is_adam_then_polyak():
    config = TD3_CONFIG.replace(tau=0.25, critic_lr=1e-2)
    td3, actor_params, critic_params, target_params = setup(config)
    state = td3.init_critic(critic_params)
    state = state.replace(target_params=target_params)
    batch = make_batch(6)
    key = jax.random.key(9)
    new, loss = jax.jit(td3.update_critic)(key, state, actor_params, batch)
    np.testing.assert_allclose(
        loss, td3.critic_loss(critic_params, target_params, actor_params, batch, key), rtol=1e-6
    )
    grads = jax.grad(td3.critic_loss)(critic_params, target_params, actor_params, batch, key)
    for p0, p1, g, t0, t1 in zip(
        *map(jax.tree.leaves, (critic_params, new.params, grads, target_params, new.target_params)),
        strict=True,
    ):
        # Adam's first step moves every parameter by lr * g / (|g| + eps) ~ lr * sign(g).
        step = np.asarray(g) / (np.abs(np.asarray(g)) + 1e-8)
        np.testing.assert_allclose(p1, np.asarray(p0) - 1e-2 * step, rtol=1e-5, atol=1e-7)
        # Polyak: target' = tau * critic' + (1 - tau) * target, with the *updated* critic.
        np.testing.assert_allclose(
            t1, 0.25 * np.asarray(p1) + 0.75 * np.asarray(t0), rtol=1e-5, atol=1e-7
        )
    assert int(new.opt_state[0].count) == 1


def test_update_actor_leaves_the_critic_and_improves_q1():
    config = TD3_CONFIG.replace(actor_lr=1e-2)
    td3, actor_params, critic_params, _ = setup(config)
    batch = make_batch(7)
    state = td3.init_actor(actor_params)
    new, loss = jax.jit(td3.update_actor)(state, critic_params, batch)
    np.testing.assert_allclose(loss, td3.actor_loss(actor_params, critic_params, batch), rtol=1e-6)
    assert td3.actor_loss(new.params, critic_params, batch) < loss


def test_ddpg_variant():
    config = DDPG_CONFIG
    assert not config.twin_critic
    td3, actor_params, critic_params, target_params = setup(config)
    assert jax.tree.leaves(critic_params)[0].shape[0] == 1  # one critic
    batch = make_batch(8)
    loss0 = td3.critic_loss(critic_params, target_params, actor_params, batch, jax.random.key(0))
    loss1 = td3.critic_loss(critic_params, target_params, actor_params, batch, jax.random.key(1))
    # No target noise (even with policy_noise=0.2 set): y = r + g (1 - d) Q'(s', pi(s')).
    expected = np_critic_loss(config, critic_params, target_params, actor_params, batch, None)
    np.testing.assert_allclose(loss0, expected, rtol=1e-5)
    np.testing.assert_allclose(loss1, expected, rtol=1e-5)
    obs = np.asarray(batch.obs, np.float64)
    q = np_critic(critic_params, obs, np_actor(actor_params, obs))
    np.testing.assert_allclose(
        td3.actor_loss(actor_params, critic_params, batch), -q[0].mean(), rtol=1e-5
    )


@functools.cache
def probe_fit(twin_critic: bool):
    """A jitted `fit(key, critic_state, actor_params, data)`: 1500 critic updates (batch 64)."""
    config = (TD3_CONFIG if twin_critic else DDPG_CONFIG).replace(
        discount=0.5, tau=0.05, critic_lr=3e-3
    )
    td3, _, _, _ = setup(config)

    @jax.jit
    def fit(key, state, actor_params, data):
        num = data.reward.shape[0]

        def body(state, key):
            key_batch, key_noise = jax.random.split(key)
            idx = jax.random.randint(key_batch, (64,), 0, num)
            batch = jax.tree.map(lambda x: x[idx], data)
            return td3.update_critic(key_noise, state, actor_params, batch)[0], None

        return jax.lax.scan(body, state, jax.random.split(key, 1500))[0]

    return config, td3, fit


@pytest.mark.parametrize(
    "twin_critic, done, expected",
    [
        (True, 0.0, 2.0),  # Q = 1 + 0.5 Q  =>  1 / (1 - 0.5)
        (True, 1.0, 1.0),  # terminal: no bootstrap
        (False, 0.0, 2.0),  # DDPG
    ],
    ids=["td3", "td3-done", "ddpg"],
)
def test_probe_constant_reward_gives_q_of_the_geometric_series(twin_critic, done, expected):
    config, td3, fit = probe_fit(twin_critic)
    _, actor_params, critic_params, _ = setup(config)
    rng = np.random.default_rng(0)
    num = 256
    data = Transition(
        obs=jnp.asarray(rng.uniform(-1, 1, (num, OBS)), jnp.float32),
        action=jnp.asarray(rng.uniform(-1, 1, (num, ACT)), jnp.float32),
        reward=jnp.ones(num),
        next_obs=jnp.asarray(rng.uniform(-1, 1, (num, OBS)), jnp.float32),
        done=jnp.full(num, done),
    )
    state = fit(jax.random.key(0), td3.init_critic(critic_params), actor_params, data)
    q = jax.jit(make_critic(config).apply)(state.params, data.obs, data.action)  # [critics, num]
    assert abs(float(q.mean()) - expected) < 0.02
    np.testing.assert_allclose(q, expected, atol=0.1)


def _dot_precisions(fn, *args) -> list:
    """The `precision` of every dot_general in the jaxpr of `fn(*args)`, nested jaxprs included."""
    found = []

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "dot_general":
                found.append(eqn.params["precision"])
            for value in eqn.params.values():
                for sub in value if isinstance(value, (list, tuple)) else (value,):
                    if hasattr(sub, "jaxpr"):  # ClosedJaxpr
                        walk(sub.jaxpr)
                    elif hasattr(sub, "eqns"):
                        walk(sub)

    walk(jax.make_jaxpr(fn)(*args).jaxpr)
    return found


def test_matmul_precision_float32_reaches_every_matmul_forward_and_backward():
    """`matmul_precision=float32` asks for HIGHEST on every dot of the actor and critic losses
    (their gradients included); `default` leaves JAX's choice (None). On the CPU, whose default
    is exact float32 already, both give the same bits."""
    td3_default, actor_params, critic_params, target_params = setup(TD3_CONFIG)
    exact = TD3_CONFIG.replace(matmul_precision="float32")
    td3_exact = make_td3(exact, make_actor(exact, ACT), make_critic(exact))
    batch = make_batch(1)
    highest = (jax.lax.Precision.HIGHEST, jax.lax.Precision.HIGHEST)
    losses = {}
    for name, td3, expected in (("default", td3_default, None), ("float32", td3_exact, highest)):
        actor_grad = jax.grad(lambda p, td3=td3: td3.actor_loss(p, critic_params, batch))
        precisions = _dot_precisions(actor_grad, actor_params)
        # forward: 3 actor + 3 critic layers; backward: the critic's input grads, the actor's
        # input and weight grads
        assert len(precisions) >= 10
        assert all(p == expected for p in precisions), (name, set(map(str, precisions)))
        losses[name] = jax.jit(jax.value_and_grad(td3.actor_loss))(
            actor_params, critic_params, batch)
    with pytest.raises(ValueError, match="matmul_precision='tf32' must be one of"):
        TD3_CONFIG.replace(matmul_precision="tf32")
    jax.tree.map(np.testing.assert_array_equal, losses["default"], losses["float32"])
