"""CEM-RL's critic step as five kernels: `Config.critic_step_impl="pallas"`.

The maths of `td3.update_critic_with_noise` for the paper's networks (a 2-hidden-layer tanh
actor, 2 hidden leaky-ReLU layers a critic head), then Adam and the Polyak update:

  target kernel  grid: blocks of `kernel_rows` rows. a' = pi_i(s') (+ the clipped noise,
                 clipped to the action range, for TD3), every target head's Q'_j(s', a'), and
                 y = r + discount (1 - done) min_j Q'_j.
  rows kernel    grid: heads x row blocks. q_j = Q_j(s, a), dL/dq_j = 2 (q_j - y) / B (a row's
                 own: forward, then backward, in one launch), and the pre-activation gradients
                 of the head's layers.
  layer kernels  one per critic layer, every head in one launch (`common.make_layer_update`
                 with the Polyak step): dW = X^T dY, Adam, target <- tau W + (1 - tau) target.

The padded critic keeps every head's layers with a leading [num_critics] axis: v1 [X, C1]
(obs rows [0, O), action rows [O, O + A) of the padded sizes), c1 [1, C1], v2 [C1, C2],
c2 [1, C2], and the output layer as a column v3 [C2, 16], c3 [1, 16] (column 0 is real:
Triton's dots need 16 columns).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

from cemrl_jax.kernels import common
from cemrl_jax.kernels.actor_step import ACTOR_KEYS, HEAD_KEYS, actor_forward, pad_actor
from cemrl_jax.kernels.common import Dims, chunk, leaky, leaky_slope, pad_to

OUT = 16  # the padded width of a head's output layer


def pad_critic(dims: Dims, critic_params) -> dict:
    """Flax (vmapped) critic params -> {v1, c1, v2, c2, v3, c3}, each [num_critics, ...]."""
    p, o, a = dims.padded, dims.obs, dims.action
    l0, l1, l2 = (common.dense(critic_params, "VmapMLP_0", i) for i in range(3))
    n = l0["kernel"].shape[0]
    v1 = jnp.zeros((n, p["X"], p["C1"]), l0["kernel"].dtype)
    v1 = v1.at[:, :o, : dims.critic_hidden[0]].set(l0["kernel"][:, :o])
    v1 = v1.at[:, p["O"] : p["O"] + a, : dims.critic_hidden[0]].set(l0["kernel"][:, o:])
    return {
        "v1": v1,
        "c1": pad_to(l0["bias"][:, None], (n, 1, p["C1"])),
        "v2": pad_to(l1["kernel"], (n, p["C1"], p["C2"])),
        "c2": pad_to(l1["bias"][:, None], (n, 1, p["C2"])),
        "v3": pad_to(l2["kernel"], (n, p["C2"], OUT)),
        "c3": pad_to(l2["bias"][:, None], (n, 1, OUT)),
    }


def unpad_critic(dims: Dims, padded: dict) -> dict:
    """The inverse of `pad_critic`: Flax critic params."""
    p, o, a = dims.padded, dims.obs, dims.action
    c1, c2 = dims.critic_hidden
    v1 = padded["v1"]
    kernel0 = jnp.concatenate([v1[:, :o, :c1], v1[:, p["O"] : p["O"] + a, :c1]], axis=1)
    layers = {
        "TorchDense_0": {"kernel": kernel0, "bias": padded["c1"][:, 0, :c1]},
        "TorchDense_1": {"kernel": padded["v2"][:, :c1, :c2], "bias": padded["c2"][:, 0, :c2]},
        "TorchDense_2": {"kernel": padded["v3"][:, :c2, :1], "bias": padded["c3"][:, 0, :1]},
    }
    return {"params": {"VmapMLP_0": layers}}


class PaddedCritic(NamedTuple):
    """A critic block's state in the padded layout (`pad_critic`'s trees)."""

    params: dict
    target: dict
    mu: dict  # Adam's moments, persistent over the run (the critic's optax state)
    nu: dict
    count: jax.Array  # [] int32 Adam's step count


def to_padded(dims: Dims, state) -> PaddedCritic:
    """td3.CriticState (optax.adam's state) -> PaddedCritic."""
    adam = state.opt_state[0]  # ScaleByAdamState(count, mu, nu)
    return PaddedCritic(
        pad_critic(dims, state.params),
        pad_critic(dims, state.target_params),
        pad_critic(dims, adam.mu),
        pad_critic(dims, adam.nu),
        adam.count,
    )


def from_padded(dims: Dims, padded: PaddedCritic, like) -> Any:
    """PaddedCritic -> td3.CriticState, in the structure of `like` (one)."""
    adam = like.opt_state[0]._replace(
        count=padded.count, mu=unpad_critic(dims, padded.mu), nu=unpad_critic(dims, padded.nu)
    )
    return like.replace(
        params=unpad_critic(dims, padded.params),
        target_params=unpad_critic(dims, padded.target),
        opt_state=(adam, *like.opt_state[1:]),
    )


def _head_q(dot, barrier, s, action, v1, c1, v2, c2, v3, c3, g1_out, head: int):
    """Q of head `head` of the stacked [num_critics, ...] refs for this program's rows, [rows];
    `s` is the obs ref, `g1_out` scratch for the head's first layer."""
    (rows, n_obs), n_act = s.shape, action.shape[1]
    n_c1, n_c2 = v2.shape[1:]
    zeros = jnp.zeros((rows, common.COLS))

    def layer_1(cols):
        z = common.k_sum(dot, lambda k: s[:, k], lambda k: v1[head, k, cols], n_obs,
                         dot(action, v1[head, pl.ds(n_obs, n_act), cols]))
        g1_out[:, cols] = leaky(z + c1[head, :, cols])

    barrier()  # every thread is done with the previous head's g1
    common.for_chunks(n_c1, layer_1)
    barrier()

    def layer_2(j, q):
        cols = chunk(j)
        z2 = common.k_sum(dot, lambda k: g1_out[:, k], lambda k: v2[head, k, cols], n_c1, zeros)
        return q + dot(leaky(z2 + c2[head, :, cols]), v3[head, cols, :])

    col0 = lax.broadcasted_iota(jnp.int32, (rows, OUT), 1) == 0
    q = lax.fori_loop(0, n_c2 // common.COLS, layer_2, jnp.zeros(col0.shape))
    return jnp.sum(jnp.where(col0, q + c3[head], 0.0), axis=1)


def _target_kernel(
    next_obs, noise, reward, done, w1, b1, w2, b2, w3, b3, v1, c1, v2, c2, v3, c3,  # inputs
    y_out,  # output [rows]
    h1_out, g1_out,  # scratch
    *, num_critics: int, max_action: float, discount: float, twin: bool, precision, barrier,
):  # fmt: skip
    dot, _ = common.dots(precision)
    u = actor_forward(dot, barrier, next_obs, w1, b1, w2, b2, w3, b3, h1_out)
    action = max_action * u
    if twin:
        action = jnp.clip(action + noise[...], -max_action, max_action)
    qs = [_head_q(dot, barrier, next_obs, action, v1, c1, v2, c2, v3, c3, g1_out, head=j)
          for j in range(num_critics)]
    next_q = functools.reduce(jnp.minimum, qs)
    y_out[...] = reward[...] + discount * (1.0 - done[...]) * next_q


def _rows_kernel(
    x, y, v1, c1, v2, c2, v3, c3,  # inputs: one head's layers
    q_out, g1_out, g2_out, dz1_out, dz2_out, dq_out,  # outputs, blocks of rows
    *, batch: int, precision, barrier,
):  # fmt: skip
    """As the actor's rows kernel: hidden-layer-wide arrays through memory, tiled matmuls."""
    dot, dot_t = common.dots(precision)
    (rows, n_x), (n_c1, n_c2) = x.shape, v2.shape
    zeros = jnp.zeros((rows, common.COLS))

    def layer_1(cols):
        z = common.k_sum(dot, lambda k: x[:, k], lambda k: v1[k, cols], n_x, zeros)
        g1_out[:, cols] = leaky(z + c1[:, cols])

    common.for_chunks(n_c1, layer_1)
    barrier()
    col0 = lax.broadcasted_iota(jnp.int32, (rows, OUT), 1) == 0

    def layer_2(j, q):
        cols = chunk(j)
        z2 = common.k_sum(dot, lambda k: g1_out[:, k], lambda k: v2[k, cols], n_c1, zeros)
        g2 = leaky(z2 + c2[:, cols])  # [rows, COLS]
        g2_out[:, cols] = g2
        return q + dot(g2, v3[cols, :])

    q = lax.fori_loop(0, n_c2 // common.COLS, layer_2, jnp.zeros(col0.shape))
    q = jnp.sum(jnp.where(col0, q + c3[...], 0.0), axis=1)  # [rows]
    q_out[...] = q
    dq = jnp.where(common.batch_mask(batch, rows) & col0, 2.0 * (q - y[...])[:, None] / batch, 0.0)
    dq_out[...] = dq  # [rows, 16], column 0
    barrier()

    def back_2(cols):
        dz2_out[:, cols] = dot_t(dq, v3[cols, :]) * leaky_slope(g2_out[:, cols])

    common.for_chunks(n_c2, back_2)
    barrier()

    def back_1(cols):
        dg1 = common.k_sum(dot_t, lambda k: dz2_out[:, k], lambda k: v2[cols, k], n_c2, zeros)
        dz1_out[:, cols] = dg1 * leaky_slope(g1_out[:, cols])

    common.for_chunks(n_c1, back_1)


def make_critic_step(dims: Dims, config, *, max_action: float, precision,
                     backend: common.Backend):
    """`step(PaddedCritic, padded actor params, batch, noise) -> (PaddedCritic, loss)`:
    `td3.update_critic_with_noise` for one learner's target actions."""
    p = dims.padded
    adam = common.AdamConst(config.critic_lr)
    layer_update = common.make_layer_update(adam, precision, backend, tau=config.tau)
    barrier = backend.barrier()
    rows = backend.rows_for(dims)
    n_rows = p["B"] // rows
    twin = config.twin_critic

    def row_block(width=None):
        if width is None:
            return pl.BlockSpec((rows,), lambda i: (i,))
        return pl.BlockSpec((rows, width), lambda i: (i, 0))

    def whole(x):
        return pl.BlockSpec(x.shape, lambda i: (0,) * x.ndim)

    def target_call(next_obs, noise, reward, done, actor, target):
        weights = [*(actor[k] for k in ACTOR_KEYS), *(target[k] for k in HEAD_KEYS)]
        kernel = functools.partial(
            _target_kernel, num_critics=target["v1"].shape[0], max_action=max_action,
            discount=config.discount, twin=twin, precision=precision, barrier=barrier,
        )
        y, _, _ = pl.pallas_call(
            kernel,
            grid=(n_rows,),
            in_specs=[row_block(p["O"]), row_block(p["A"]), row_block(), row_block(),
                      *(whole(w) for w in weights)],
            out_specs=[row_block(), row_block(p["H1"]), row_block(p["C1"])],
            out_shape=[jax.ShapeDtypeStruct((p["B"],), jnp.float32),
                       jax.ShapeDtypeStruct((p["B"], p["H1"]), jnp.float32),
                       jax.ShapeDtypeStruct((p["B"], p["C1"]), jnp.float32)],
            **backend.params(),
        )(next_obs, noise, reward, done, *weights)
        return y

    rows_kernel = functools.partial(_rows_kernel, batch=dims.batch, precision=precision,
                                    barrier=barrier)
    widths = [p["C1"], p["C2"], p["C1"], p["C2"], OUT]  # g1, g2, dz1, dz2, dq

    def rows_call(x, y, head):  # one head; vmapped over heads below
        weights = [head[k] for k in HEAD_KEYS]
        return pl.pallas_call(
            rows_kernel,
            grid=(n_rows,),
            in_specs=[row_block(p["X"]), row_block(), *(whole(w) for w in weights)],
            out_specs=[row_block(), *(row_block(w) for w in widths)],
            out_shape=[jax.ShapeDtypeStruct((p["B"],), jnp.float32),
                       *(jax.ShapeDtypeStruct((p["B"], w), jnp.float32) for w in widths)],
            **backend.params(),
        )(x, y, *weights)

    def update_heads(x, dy, bc, state: PaddedCritic, w: str, b: str, x_per_head: bool):
        def one(x, dy, w_state, b_state):
            return layer_update(x, dy, bc, w_state, b_state)

        trees = (state.params, state.mu, state.nu, state.target)
        return jax.vmap(one, in_axes=(0 if x_per_head else None, 0, 0, 0))(
            x, dy, tuple(t[w] for t in trees), tuple(t[b] for t in trees)
        )

    def step(state: PaddedCritic, actor: dict, batch, noise):
        obs = pad_to(batch.obs, (p["B"], p["O"]))
        next_obs = pad_to(batch.next_obs, (p["B"], p["O"]))
        action = pad_to(batch.action, (p["B"], p["A"]))
        x = pad_to(jnp.concatenate([obs, action], axis=1), (p["B"], p["X"]))
        noise = jnp.zeros_like(action) if noise is None else pad_to(noise, (p["B"], p["A"]))
        reward, done = pad_to(batch.reward, (p["B"],)), pad_to(batch.done, (p["B"],))
        y = target_call(next_obs, noise, reward, done, actor, state.target)  # [B]
        q, g1, g2, dz1, dz2, dq = jax.vmap(rows_call, in_axes=(None, None, 0))(x, y, state.params)
        loss = jnp.mean(jnp.square(q[:, : dims.batch] - y[: dims.batch]), axis=-1).sum()
        count = state.count + 1
        bc = common.bias_correction(adam, count)
        new = [dict(t) for t in (state.params, state.mu, state.nu, state.target)]
        for (w, b), (xs, dy, per_head) in zip(
            [("v1", "c1"), ("v2", "c2"), ("v3", "c3")],
            [(x, dz1, False), (g1, dz2, True), (g2, dq, True)], strict=True,
        ):
            w_state, b_state = update_heads(xs, dy, bc, state, w, b, per_head)
            for tree, w_new, b_new in zip(new, w_state, b_state, strict=True):
                tree[w], tree[b] = w_new, b_new
        params, mu, nu, target = new
        return PaddedCritic(params, target, mu, nu, count), loss

    return step


def critic_block_steps(config, critic, actor_params):
    """(init, step, finish) of a critic block through the kernels, for
    `gradient_schedule.run_block`: from td3.CriticState `critic`, target actions from
    `actor_params`, back to a CriticState at the end."""
    dims, kwargs = common.block_setup(config, actor_params)
    step = make_critic_step(dims, config, **kwargs)
    actor = pad_actor(dims, actor_params)  # fixed for the block
    return (
        to_padded(dims, critic),
        lambda state, batch, noise: step(state, actor, batch, noise),
        lambda state: from_padded(dims, state, critic),
    )
