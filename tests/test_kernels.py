"""`actor_step_impl` / `critic_step_impl = pallas`: the hand-written steps against `td3`'s.

On a CPU the kernels run in Pallas' interpreter, the same program the GPU compiles apart from
the tiles' arithmetic; on a GPU the same tests run the compiled kernels. They hold the maths:
the padded layouts, the fused forward and backward passes, the bias and weight gradients, Adam,
the Polyak update. The lowering tests lower the paper-sized steps for a CUDA card (no GPU
needed), which catches what Triton cannot express.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import compile_fast, tiny_config

from cemrl_jax.config import Config
from cemrl_jax.kernels import actor_step, critic_step, layouts
from cemrl_jax.kernels.common import Backend, Dims
from cemrl_jax.networks import make_actor, make_critic, matmul_precision
from cemrl_jax.replay import Transition
from cemrl_jax.td3 import make_td3

# Odd sizes on purpose: every axis is padded (obs 5 -> 16, hidden 24 -> 64, batch 20 -> 32).
OBS, ACTION = 5, 3
# Exact float32 matmuls (on a CPU the same as the default): on a GPU, where these tests run the
# Triton kernels themselves, the default's TF32 would round both sides differently.
CONFIG = Config(env="toy", actor_hidden=(24, 20), critic_hidden=(20, 12), batch_size=20,
                matmul_precision="float32")
ON_GPU = jax.default_backend() == "gpu"
BACKEND = Backend(interpret=not ON_GPU)  # Triton on a GPU, else Pallas' interpreter
EXACT = matmul_precision("float32")


def _setup(config: Config, seed: int = 0):
    actor, critic = make_actor(config, ACTION), make_critic(config)
    k_actor, k_critic, k_obs = jax.random.split(jax.random.key(seed), 3)
    actor_params = actor.init(k_actor, jnp.zeros((1, OBS)))
    critic_params = critic.init(k_critic, jnp.zeros((1, OBS)), jnp.zeros((1, ACTION)))
    obs = jax.random.normal(k_obs, (4, config.batch_size, OBS))  # 4 steps' minibatches
    return actor, critic, actor_params, critic_params, obs


def _batch(obs):  # the actor loss reads obs only
    n = obs.shape[0]
    return Transition(obs, jnp.zeros((n, ACTION)), jnp.zeros(n), obs, jnp.zeros(n))


def _xla_steps(config, actor, critic, actor_params, critic_params, obs):
    td3 = make_td3(config, actor, critic)
    state, losses = td3.init_actor(actor_params), []
    for batch_obs in obs:
        state, loss = td3.update_actor(state, critic_params, _batch(batch_obs))
        losses.append(loss)
    return state.params, jnp.stack(losses)


def _head(dims, critic_params):
    return actor_step.critic_head(dims, critic_params)


def _pallas_steps(config, actor_params, critic_params, obs, backend=BACKEND):
    dims = Dims.of(config, OBS, ACTION)
    step = actor_step.make_actor_step(
        dims, lr=config.actor_lr, max_action=1.0, precision=EXACT, backend=backend
    )
    head = _head(dims, critic_params)
    state, losses = actor_step.init_padded(dims, actor_params), []
    for batch_obs in obs:
        state, loss = step(state, head, batch_obs)
        losses.append(loss)
    return state, layouts.unpad_actor(dims, state.params), jnp.stack(losses)


@pytest.mark.parametrize("rows", [16, 32])  # two programs of 16 rows, or one of the whole batch
def test_the_pallas_step_is_td3_update_actor(rows):
    """Four steps from a fresh Adam: every parameter and loss within float32 rounding of XLA's,
    against steps that move the parameters by ~lr each."""
    actor, critic, actor_params, critic_params, obs = _setup(CONFIG)
    args = (actor_params, critic_params, obs)
    want, want_losses = compile_fast(
        lambda *a: _xla_steps(CONFIG, actor, critic, *a), *args)(*args)
    backend = BACKEND._replace(rows=rows)
    _, got, got_losses = compile_fast(lambda *a: _pallas_steps(CONFIG, *a, backend), *args)(*args)
    np.testing.assert_allclose(got_losses, want_losses, rtol=1e-5, atol=1e-6)
    for path, w in jax.tree_util.tree_leaves_with_path(want):
        name = jax.tree_util.keystr(path)
        moved = np.abs(np.asarray(w) - np.asarray(_leaf(actor_params, path))).max()
        assert moved > 0.5 * 4 * CONFIG.actor_lr, name  # Adam moved it by ~lr a step
        np.testing.assert_allclose(_leaf(got, path), w, atol=1e-3 * moved, err_msg=name)


def _leaf(tree, path):
    for key in path:
        tree = tree[key.key]
    return tree


def test_padding_stays_zero_and_adam_counts_the_steps():
    actor, critic, actor_params, critic_params, obs = _setup(CONFIG, seed=1)
    state, _, _ = _pallas_steps(CONFIG, actor_params, critic_params, obs)
    dims = Dims.of(CONFIG, OBS, ACTION)
    real = [OBS, *CONFIG.actor_hidden, ACTION]
    assert int(state.count) == len(obs)
    for tree in (state.params, state.mu, state.nu):
        for i in range(3):
            w, b = np.asarray(tree[f"w{i + 1}"]), np.asarray(tree[f"b{i + 1}"])
            assert w.shape == (_padded_width(dims, i), _padded_width(dims, i + 1))
            outside = np.ones(w.shape, bool)
            outside[: real[i], : real[i + 1]] = False
            assert not w[outside].any() and not b[0, real[i + 1] :].any()
    assert np.abs(state.nu["w2"][: real[1], : real[2]]).max() > 0


def test_the_critics_padding_stays_zero():
    """Three critic steps (twin heads, a first layer of 72 -> two tiles of 64, the second
    mostly padding): every padded row and column of the parameters, their targets and Adam's
    moments still zero (the unpadding would drop whatever leaked there)."""
    config = CONFIG.replace(critic_hidden=(72, 20))
    actor, critic, actor_params, critic_params, _ = _setup(config, seed=4)
    td3 = make_td3(config, actor, critic)
    dims = Dims.of(config, OBS, ACTION)
    p = dims.padded
    step = critic_step.make_critic_step(dims, config, max_action=1.0, precision=EXACT,
                                        backend=BACKEND)
    batches = _critic_batches(config, seed=5)

    def run(state):
        padded = critic_step.to_padded(dims, state)
        actor_padded = layouts.pad_actor(dims, actor_params)
        for i, batch in enumerate(batches):
            noise = td3.target_noise(jax.random.key(20 + i), config.batch_size)
            padded, _ = step(padded, actor_padded, batch, noise)
        return padded

    padded = compile_fast(run, td3.init_critic(critic_params))(td3.init_critic(critic_params))
    c1, c2 = config.critic_hidden
    real = {  # each layer's real (rows, columns) in the padded layout
        "v1": [np.r_[0:OBS, p["O"] : p["O"] + ACTION], np.r_[0:c1]], "c1": [[0], np.r_[0:c1]],
        "v2": [np.r_[0:c1], np.r_[0:c2]], "c2": [[0], np.r_[0:c2]],
        "v3": [np.r_[0:c2], [0]], "c3": [[0], [0]],
    }
    for field in ("params", "target", "mu", "nu"):
        tree = getattr(padded, field)
        for name, (rows, cols) in real.items():
            x = np.asarray(tree[name])  # [heads, rows, columns]
            outside = np.ones(x.shape[1:], bool)
            outside[np.ix_(rows, cols)] = False
            assert not x[:, outside].any(), f"{field}.{name} leaked into its padding"
            assert np.abs(x[:, ~outside]).max() > 0, f"{field}.{name}"


def _padded_width(dims, i):
    p = dims.padded
    return [p["O"], p["H1"], p["H2"], p["A"]][i]


def test_vmapped_over_learners_each_is_its_own_step():
    """Under `jax.vmap` (learners, seeds) the grid grows an axis; each learner's result is the
    one it gets alone (to the last bits: XLA's CPU dots round batched and single alike only
    mostly)."""
    _, _, _, critic_params, obs = _setup(CONFIG)
    actor = make_actor(CONFIG, ACTION)
    learners = jax.vmap(lambda k: actor.init(k, jnp.zeros((1, OBS))))(
        jax.random.split(jax.random.key(3), 2)
    )
    each_obs = jnp.stack([obs[:2], obs[2:]])  # two steps each
    run = jax.jit(lambda a, o: _pallas_steps(CONFIG, a, critic_params, o)[1:])
    together = jax.vmap(run)(learners, each_obs)
    for i in range(2):
        alone = run(jax.tree.map(lambda x, i=i: x[i], learners), each_obs[i])
        for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(together), strict=True):
            np.testing.assert_allclose(a, b[i], rtol=1e-6, atol=1e-7)


def _ant_sized():
    dims = Dims(100, 27, 8, (400, 300), (400, 300))
    config = Config(env="toy")
    actor, critic = make_actor(config, 8), make_critic(config)
    learners = jax.vmap(lambda k: actor.init(k, jnp.zeros((1, 27))))(
        jax.random.split(jax.random.key(0), 5)
    )
    critic_params = critic.init(jax.random.key(1), jnp.zeros((1, 27)), jnp.zeros((1, 8)))
    return dims, config, learners, critic_params


def _triton_calls(fn, *args) -> int:
    lowered = jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",))
    return lowered.as_text().count("xla.gpu.triton")


def test_the_actor_step_lowers_to_triton():
    """The ant-sized step of 5 vmapped learners lowers for a CUDA card: 11 Triton calls (3
    forward, the policy's output with the critic's input, 4 backward, 3 layer updates), the
    learners an axis of each one's grid."""
    dims, _, learners, critic_params = _ant_sized()
    head = _head(dims, critic_params)
    step = actor_step.make_actor_step(dims, lr=1e-3, max_action=1.0, precision=None,
                                      backend=Backend(interpret=False))

    def one(params, obs):
        state, loss = step(actor_step.init_padded(dims, params), head, obs)
        return state.params, loss

    assert _triton_calls(jax.vmap(one), learners, jnp.zeros((5, 100, 27))) == 11


@pytest.mark.parametrize("precision, tf32", [("default", True), ("float32", False)])
def test_every_kernel_and_its_matmul_precision_reach_triton(precision, tf32):
    """`benchmarks.kernel_resources` takes each kernel's Triton IR as JAX lowers it; every dot
    is TF32 under matmul_precision=default (as XLA's on these cards), none under float32."""
    import re

    from benchmarks.kernel_resources import capture_triton_ir

    kernels = capture_triton_ir(Config(env="toy", matmul_precision=precision), 27, 8)
    names = [name for name, _ in kernels]
    assert names == [
        "actor_h1", "actor_h2", "actor_u_and_critic_g1", "actor_critic_dz2", "actor_critic_dz1",
        "actor_da3", "actor_da2", "actor_da1", "actor_adam_w1", "actor_adam_w2", "actor_adam_w3",
        "critic_target_h1", "critic_target_h2", "critic_target_a_and_g1", "critic_target_g2",
        "critic_g1", "critic_g2", "critic_dz1", "critic_adam_v1",
        "critic_adam_v2", "critic_adam_v3",
    ], names
    for name, ir in kernels:
        dots = re.findall(r"tt\.dot [^\n]*", ir)
        assert dots, name
        assert all(("inputPrecision = tf32" in d) == tf32 for d in dots), (name, dots[0])


# --- the critic step ------------------------------------------------------------------------


def _critic_batches(config, seed: int):
    keys = jax.random.split(jax.random.key(seed), 5)
    n, b = 3, config.batch_size
    return [
        Transition(
            jax.random.normal(jax.random.fold_in(keys[0], i), (b, OBS)),
            jax.random.uniform(jax.random.fold_in(keys[1], i), (b, ACTION), minval=-1, maxval=1),
            jax.random.normal(jax.random.fold_in(keys[2], i), (b,)),
            jax.random.normal(jax.random.fold_in(keys[3], i), (b, OBS)),
            (jax.random.uniform(jax.random.fold_in(keys[4], i), (b,)) < 0.2).astype(jnp.float32),
        )
        for i in range(n)
    ]


@pytest.mark.parametrize("algo", ["cem_td3", "cem_ddpg"])
def test_the_pallas_critic_step_is_td3_update_critic(algo):
    """Three steps (TD3: twin heads, clipped target noise; DDPG: one head): parameters, their
    targets and Adam's state within float32 rounding of `td3.update_critic_with_noise`'s."""
    config = CONFIG.replace(algo=algo)
    actor, critic, actor_params, critic_params, _ = _setup(config, seed=2)
    td3 = make_td3(config, actor, critic)
    batches = _critic_batches(config, seed=3)
    noises = [td3.target_noise(jax.random.key(10 + i), config.batch_size)
              if config.twin_critic else None for i in range(len(batches))]
    dims = Dims.of(config, OBS, ACTION)
    step = critic_step.make_critic_step(dims, config, max_action=1.0, precision=EXACT,
                                        backend=BACKEND)

    def xla(state):
        losses = []
        for batch, noise in zip(batches, noises, strict=True):
            state, loss = td3.update_critic_with_noise(noise, state, actor_params, batch)
            losses.append(loss)
        return state, jnp.stack(losses)

    def pallas(state):
        padded, losses = critic_step.to_padded(dims, state), []
        actor_padded = layouts.pad_actor(dims, actor_params)
        for batch, noise in zip(batches, noises, strict=True):
            padded, loss = step(padded, actor_padded, batch, noise)
            losses.append(loss)
        return critic_step.from_padded(dims, padded, state), jnp.stack(losses)

    start = td3.init_critic(critic_params)
    want, want_losses = compile_fast(xla, start)(start)
    got, got_losses = compile_fast(pallas, start)(start)
    np.testing.assert_allclose(got_losses, want_losses, rtol=1e-5)
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for (path, w), g, s in zip(jax.tree_util.tree_leaves_with_path(want), jax.tree.leaves(got),
                               jax.tree.leaves(start), strict=True):
        # Within 0.1% of how far the step moved it, or the last bits of its value (the
        # targets move by tau times the parameters' steps).
        scale = float(np.abs(np.asarray(w) - np.asarray(s)).max())
        np.testing.assert_allclose(g, w, rtol=1e-6, atol=1e-3 * scale + 1e-12,
                                   err_msg=jax.tree_util.keystr(path))


def test_a_cem_td3_run_with_both_pallas_steps_follows_the_xla_run():
    """Three generations of CEM-TD3 (two of them learning): the same losses and fitness to
    float32 rounding, so the kernels sit in the schedule where `td3`'s steps do."""
    from cemrl_jax import make_train

    config = tiny_config(actor_hidden=(16, 16), total_steps=300, start_steps=100,
                         matmul_precision="float32")
    key = jax.random.key(0)
    runs = {
        impl: compile_fast(
            make_train(config.replace(actor_step_impl=impl, critic_step_impl=impl)), key
        )(key)
        for impl in ("xla", "pallas")
    }
    (_, xla), (_, pallas) = runs["xla"], runs["pallas"]
    assert float(np.asarray(xla["critic_steps"]).max()) > 0  # learning generations ran
    np.testing.assert_allclose(pallas["actor_loss"], xla["actor_loss"], rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(pallas["critic_loss"], xla["critic_loss"], rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(pallas["fitness_mean"], xla["fitness_mean"], rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"actor_step_impl": "triton"}, "actor_step_impl='triton' must be one of"),
        ({"critic_step_impl": "pallas", "critic_hidden": (8, 8, 8)}, "two hidden layers"),
        ({"critic_step_impl": "pallas", "flat_optimizer": True}, "flat_optimizer=false"),
        ({"kernel_warps": 3}, "kernel_warps=3 must be one of"),
        ({"kernel_stages": 0}, "kernel_stages=0 must be in"),
        ({"kernel_rows": 48}, "kernel_rows=48 must be one of"),
        ({"critic_step_impl": "pallas", "algo": "td3"}, "algo=td3 needs critic_step_impl=xla"),
        ({"actor_step_impl": "pallas", "actor_hidden": (16,)}, "two hidden layers"),
        ({"actor_step_impl": "pallas", "actor_activation": "relu"}, "actor_activation=tanh"),
        ({"actor_step_impl": "pallas", "algo": "td3"}, "algo=td3 needs actor_step_impl=xla"),
        (  # ERL's defaults bring a layer norm
            {"actor_step_impl": "pallas", "algo": "erl", "layer_norm": False},
            "algo=erl needs actor_step_impl=xla",
        ),
    ],
)
def test_what_the_kernels_cannot_run_fails_at_config(overrides, message):
    with pytest.raises(ValueError, match=message):
        Config(env="toy", **overrides)


def test_a_population_over_devices_refuses_the_kernels():
    """A population split over devices goes through XLA's partitioner, which cannot split a
    Pallas kernel: refused before anything compiles (seeds over devices are per-device
    programs and keep them)."""
    from cemrl_jax import distributed

    pallas = Config(env="toy", critic_step_impl="pallas")
    with pytest.raises(ValueError, match="critic_step_impl=pallas runs on one device"):
        distributed.check_population_devices(2, pallas, available=2)
    distributed.check_population_devices(1, pallas, available=2)
    distributed.check_population_devices(2, Config(env="toy"), available=2)


PAPER = Config(env="toy")  # 400-300 networks, a tanh actor, batch 100: the shapes auto measured


@pytest.mark.parametrize("algo", ["cem_td3", "cem_ddpg"])
def test_auto_picks_the_kernels_for_one_seed_on_a_hopper_card(algo):
    from cemrl_jax.config import choose_step_impls

    config = PAPER.replace(algo=algo)
    assert (config.actor_step_impl, config.critic_step_impl) == ("auto", "auto")
    chosen = choose_step_impls(config, 1, hopper_gpu=True)
    assert (chosen.actor_step_impl, chosen.critic_step_impl) == ("pallas", "pallas")
    # everything else is unchanged
    assert chosen.replace(actor_step_impl="auto", critic_step_impl="auto") == config


@pytest.mark.parametrize(
    "num_seeds, hopper_gpu, overrides",
    [
        (10, True, {}),  # ten seeds vmapped: XLA's steps are faster
        (None, True, {}),  # seed count not known (sharded by the caller)
        (1, False, {}),  # a CPU, or a card older than Hopper
        (1, True, {"algo": "td3"}),  # TD3's iterations: the kernels cover CEM-RL's blocks only
        (1, True, {"algo": "multi_td3"}),
        (1, True, {"algo": "erl"}),
        (1, True, {"algo": "cem"}),  # no learners
        (1, True, {"actor_hidden": (256, 256)}),  # not the shapes measured
        (1, True, {"critic_hidden": (400, 300, 200)}),
        (1, True, {"actor_activation": "relu"}),
        (1, True, {"layer_norm": True}),
        (1, True, {"batch_size": 256}),
    ],
)
def test_auto_is_xla_where_the_kernels_were_not_measured_faster(num_seeds, hopper_gpu, overrides):
    from cemrl_jax.config import choose_step_impls

    chosen = choose_step_impls(PAPER.replace(**overrides), num_seeds, hopper_gpu)
    assert (chosen.actor_step_impl, chosen.critic_step_impl) == ("xla", "xla")


def test_auto_keeps_what_was_given_and_the_flat_optimizer_keeps_xlas_critic():
    from cemrl_jax.config import choose_step_impls

    chosen = choose_step_impls(PAPER.replace(flat_optimizer=True), 1, hopper_gpu=True)
    assert (chosen.actor_step_impl, chosen.critic_step_impl) == ("pallas", "xla")
    given = PAPER.replace(actor_step_impl="xla", critic_step_impl="pallas")
    assert choose_step_impls(given, 10, hopper_gpu=False) == given
    # auto is no explicit pallas: the kernels' own limits do not refuse it
    Config(env="toy", actor_hidden=(8, 8, 8), actor_activation="relu", flat_optimizer=True)


def test_resolve_decides_auto_for_this_device():
    from cemrl_jax.train import on_hopper_gpu, resolve

    expected = "pallas" if on_hopper_gpu() else "xla"
    assert resolve(PAPER).actor_step_impl == expected
    assert resolve(PAPER, 10).actor_step_impl == "xla"
    if jax.default_backend() == "cpu":
        assert not on_hopper_gpu()


def _random_batch(key, batch: int, obs: int, action: int) -> Transition:
    keys = jax.random.split(key, 5)
    return Transition(
        jax.random.normal(keys[0], (batch, obs)),
        jax.random.uniform(keys[1], (batch, action), minval=-1, maxval=1),
        jax.random.normal(keys[2], (batch,)),
        jax.random.normal(keys[3], (batch, obs)),
        (jax.random.uniform(keys[4], (batch,)) < 0.1).astype(jnp.float32),
    )


def _one_step_each(config, dims, actor_params, critic_params, backend=BACKEND):
    """One critic step and one actor step from td3's fresh states, td3's and the kernels':
    [(td3's Adam first moments, the kernels', unpadded)] for the critic and the actor, and
    [(td3's loss, the kernels')] for both."""
    actor, critic = make_actor(config, dims.action), make_critic(config)
    td3 = make_td3(config, actor, critic)
    batch = _random_batch(jax.random.key(4), dims.batch, dims.obs, dims.action)
    noise = td3.target_noise(jax.random.key(5), dims.batch)
    kwargs = dict(max_action=1.0, precision=EXACT, backend=backend)
    critic_step_fn = critic_step.make_critic_step(dims, config, **kwargs)
    actor_step_fn = actor_step.make_actor_step(dims, lr=config.actor_lr, **kwargs)
    start = td3.init_critic(critic_params)

    def both(start, actor_params):
        xla_critic, xla_critic_loss = td3.update_critic_with_noise(noise, start, actor_params,
                                                                   batch)
        padded, critic_loss = critic_step_fn(critic_step.to_padded(dims, start),
                                             layouts.pad_actor(dims, actor_params), batch,
                                             noise)
        xla_actor, xla_actor_loss = td3.update_actor(td3.init_actor(actor_params),
                                                     critic_params, batch)
        pallas_actor, actor_loss = actor_step_fn(actor_step.init_padded(dims, actor_params),
                                                 actor_step.critic_head(dims, critic_params),
                                                 batch.obs)
        mus = [(xla_critic.opt_state[0].mu, layouts.unpad_critic(dims, padded.mu)),
               (xla_actor.opt_state[0].mu, layouts.unpad_actor(dims, pallas_actor.mu))]
        return mus, [(xla_critic_loss, critic_loss), (xla_actor_loss, actor_loss)]

    return jax.jit(both)(start, actor_params)


def _assert_mus_match(mus, atol_of_scale: float):
    for want, got in mus:
        assert jax.tree.structure(want) == jax.tree.structure(got)
        for (path, w), g in zip(jax.tree_util.tree_leaves_with_path(want), jax.tree.leaves(got),
                                strict=True):
            scale = float(np.abs(np.asarray(w)).max())
            assert scale > 0, jax.tree_util.keystr(path)
            np.testing.assert_allclose(g, w, rtol=0, atol=atol_of_scale * scale,
                                       err_msg=jax.tree_util.keystr(path))


def test_at_the_papers_sizes_both_steps_take_td3s_gradients():
    """400-300 networks, batch 100, ant's obs 27 and action 8: every layer is 8 programs of rows
    by 8 of columns, summing over 8 chunks, where the small tests above fit one chunk. One step
    each from td3's states: Adam's first moments (0.1 x the gradient) within float32 rounding
    of `td3`'s, element by element, and the losses. (The parameters themselves are not: after
    one step Adam moves each by ~lr g / (|g| + eps), which for the few |g| near eps rounds
    differently.)"""
    dims, config, learners, critic_params = _ant_sized()
    config = config.replace(matmul_precision="float32")
    actor_params = jax.tree.map(lambda x: x[0], learners)
    mus, losses = _one_step_each(config, dims, actor_params, critic_params)
    _assert_mus_match(mus, 1e-5)
    for want, got in losses:
        np.testing.assert_allclose(got, want, rtol=1e-5)


@pytest.mark.parametrize("obs, action, batch, rows", [
    (70, 17, 37, 16),  # obs over 2 chunks, action padded to 32, a batch of 3 row programs
    (130, 70, 20, 64),  # action padded to 128: the critic's action rows span 2 programs
    (5, 3, 450, 16),  # a batch of 512 padded rows: the layer kernel sums 4 chunks of 128
])
def test_at_odd_sizes_and_large_batches_both_steps_take_td3s_gradients(obs, action, batch, rows):
    """Tiny hidden layers, but inputs, actions and batches that the other tests keep narrow:
    one step each, Adam's first moments and the losses within float32 rounding of td3's."""
    config = CONFIG.replace(batch_size=batch)
    dims = Dims.of(config, obs, action)
    actor, critic = make_actor(config, action), make_critic(config)
    actor_params = actor.init(jax.random.key(0), jnp.zeros((1, obs)))
    critic_params = critic.init(jax.random.key(1), jnp.zeros((1, obs)), jnp.zeros((1, action)))
    mus, losses = _one_step_each(config, dims, actor_params, critic_params,
                                 BACKEND._replace(rows=rows))
    _assert_mus_match(mus, 1e-5)
    for want, got in losses:
        np.testing.assert_allclose(got, want, rtol=1e-5)


def test_the_runner_decides_auto_for_the_seeds_of_one_device(monkeypatch, tmp_path, caplog):
    """The runner resolves `auto` for its seed count (one device here) and says when it picked
    the kernels; config.yaml keeps `auto`."""
    import logging

    from conftest import TINY

    from experiments import runner
    from experiments.driver import RunOptions

    asked = []

    def resolve(config, num_seeds=1):  # a Hopper card's choice (built here, never run)
        asked.append(num_seeds)
        return config.replace(actor_step_impl="pallas", critic_step_impl="xla")

    monkeypatch.setattr(runner, "resolve", resolve)
    config = Config(**{**TINY, "actor_hidden": (16, 16)})
    with caplog.at_level(logging.INFO, logger="experiments"):
        run = runner.Runner(config, RunOptions(num_seeds=3), tmp_path / "run", resume=False)
    run.close()
    assert asked == [3]
    assert run.config.actor_step_impl == "auto"
    assert "auto learner steps: actor_step_impl=pallas" in caplog.text
