"""CEM-RL's actor step as four kernels: `Config.actor_step_impl="pallas"`.

The maths of `td3.update_actor` for the paper's networks (a 2-hidden-layer tanh actor; critic
head 1, 2 hidden leaky-ReLU layers): L_pi = -mean Q_1(s, pi(s)), then Adam.

  rows kernel    grid: blocks of `kernel_rows` batch rows. The forward pass through the actor
                 and critic head 1 and the backward pass to the actor's pre-activation
                 gradients (da1, da2, da3), in one launch; dL/dq = -1/B does not depend on q,
                 so dL/dz2 comes out of the critic's forward pass.
  layer kernels  one per actor layer (`common.make_layer_update`): dW = X^T dY and Adam.

In the rows kernels (this one and the critic's) every hidden-layer-wide array goes through
memory, the program's block of an output, and every matmul runs over COLS x COLS tiles loaded
from refs (`common.k_sum`): Triton keeps a dot's operands in registers whole, so wider operands
spill (`python -m benchmarks.kernel_resources` reports registers and spills).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

from cemrl_jax.kernels import common
from cemrl_jax.kernels.common import Dims, chunk, leaky, leaky_slope, pad_to


class PaddedActor(NamedTuple):
    """An actor block's state in the padded layout: params, Adam's moments, its step count."""

    params: dict  # {w1, b1, w2, b2, w3, b3}: w [n_in, n_out], b [1, n_out], padded
    mu: dict  # Adam's first moments, the same tree
    nu: dict  # Adam's second moments
    count: jax.Array  # [] int32 steps taken


def pad_actor(dims: Dims, actor_params) -> dict:
    p = dims.padded
    shapes = [(p["O"], p["H1"]), (p["H1"], p["H2"]), (p["H2"], p["A"])]
    out = {}
    for i, shape in enumerate(shapes):
        layer = common.dense(actor_params, "MLP_0", i)
        out[f"w{i + 1}"] = pad_to(layer["kernel"], shape)
        out[f"b{i + 1}"] = pad_to(layer["bias"][None], (1, shape[1]))
    return out


def unpad_actor(dims: Dims, padded: dict) -> dict:
    """The inverse of `pad_actor`: Flax actor params."""
    sizes = [dims.obs, *dims.actor_hidden, dims.action]
    layers = {
        f"TorchDense_{i}": {
            "kernel": padded[f"w{i + 1}"][: sizes[i], : sizes[i + 1]],
            "bias": padded[f"b{i + 1}"][0, : sizes[i + 1]],
        }
        for i in range(3)
    }
    return {"params": {"MLP_0": layers}}


def init_padded(dims: Dims, actor_params) -> PaddedActor:
    params = pad_actor(dims, actor_params)
    zeros = jax.tree.map(jnp.zeros_like, params)
    return PaddedActor(params, zeros, zeros, jnp.zeros((), jnp.int32))


def actor_forward(dot, barrier, obs, w1, b1, w2, b2, w3, b3, h1_out, h2_out=None):
    """pi(s) / max_action for this program's rows: u = tanh(a3) [rows, A]. h1 goes to
    `h1_out` (read back by the next layer), h2 to `h2_out` if given."""
    rows, (n_obs, n_h1), n_h2 = obs.shape[0], w1.shape, w2.shape[1]

    def layer_1(cols):
        z = common.k_sum(dot, lambda k: obs[:, k], lambda k: w1[k, cols], n_obs,
                         jnp.zeros((rows, common.COLS)))
        h1_out[:, cols] = jnp.tanh(z + b1[:, cols])

    common.for_chunks(n_h1, layer_1)
    barrier()  # h1, stored by this program's threads, is read by all of them

    def layer_2(j, a3):
        cols = chunk(j)
        z = common.k_sum(dot, lambda k: h1_out[:, k], lambda k: w2[k, cols], n_h1,
                         jnp.zeros((rows, common.COLS)))
        h2_j = jnp.tanh(z + b2[:, cols])  # [rows, COLS]
        if h2_out is not None:
            h2_out[:, cols] = h2_j
        return a3 + dot(h2_j, w3[cols, :])

    a3 = lax.fori_loop(0, n_h2 // common.COLS, layer_2, jnp.zeros((rows, w3.shape[1])))
    return jnp.tanh(a3 + b3[...])


def _rows_kernel(
    obs, w1, b1, w2, b2, w3, b3, v1, c1, v2, c2, v3, c3,  # inputs
    q_out, h1_out, h2_out, da1_out, da2_out, da3_out,  # outputs, blocks of rows
    g1_out, dz2_out,  # scratch: the critic's, read back by this program
    *, batch: int, max_action: float, precision, barrier,
):  # fmt: skip
    """Every hidden-layer-wide array goes through memory (this program's block of an output),
    and every matmul runs over COLS x COLS tiles (`common.k_sum`): no operand wider than a tile
    lives in registers."""
    dot, dot_t = common.dots(precision)
    (rows, n_obs), n_act = obs.shape, w3.shape[1]
    n_c1, n_c2 = v2.shape
    zeros = jnp.zeros((rows, common.COLS))
    u = actor_forward(dot, barrier, obs, w1, b1, w2, b2, w3, b3, h1_out, h2_out)
    action = max_action * u  # [rows, A]; 0 in padded action columns
    action_rows = pl.ds(n_obs, n_act)  # of the critic's first layer (obs rows: [0, n_obs))

    def critic_1(cols):  # critic head 1's first layer on (s, pi(s))
        # the obs rows of v1 are its first n_obs rows
        z = common.k_sum(dot, lambda k: obs[:, k], lambda k: v1[k, cols], n_obs,
                         dot(action, v1[action_rows, cols]))
        g1_out[:, cols] = leaky(z + c1[:, cols])

    common.for_chunks(n_c1, critic_1)
    barrier()
    # dL/dq = -1/B on real rows, in column 0 of the [rows, 16] layout of v3 ([C2, 16]).
    col0 = lax.broadcasted_iota(jnp.int32, (rows, v3.shape[1]), 1) == 0
    dq = jnp.where(common.batch_mask(batch, rows) & col0, -1.0 / batch, 0.0)

    def critic_2(j, q):  # its second layer, with dL/dz2 (dL/dq does not depend on q)
        cols = chunk(j)
        z2 = common.k_sum(dot, lambda k: g1_out[:, k], lambda k: v2[k, cols], n_c1, zeros)
        z2 = z2 + c2[:, cols]  # [rows, COLS]
        dz2_out[:, cols] = dot_t(dq, v3[cols, :]) * leaky_slope(z2)
        return q + dot(leaky(z2), v3[cols, :])  # [rows, 16], column 0

    q = lax.fori_loop(0, n_c2 // common.COLS, critic_2, jnp.zeros(dq.shape))
    q_out[...] = jnp.sum(jnp.where(col0, q + c3[...], 0.0), axis=1)
    barrier()

    def critic_back(c, da3):  # dL/dz1 a chunk at a time, into dL/da [rows, A]
        cols = chunk(c)
        dg1 = common.k_sum(dot_t, lambda k: dz2_out[:, k], lambda k: v2[cols, k], n_c2, zeros)
        dz1 = dg1 * leaky_slope(g1_out[:, cols])
        return da3 + dot_t(dz1, v1[action_rows, cols])

    da3 = lax.fori_loop(0, n_c1 // common.COLS, critic_back, jnp.zeros(u.shape))
    da3 = da3 * (max_action * (1.0 - u * u))  # through tanh and the action scale
    da3_out[...] = da3

    def actor_back_2(cols):
        h2 = h2_out[:, cols]
        da2_out[:, cols] = dot_t(da3, w3[cols, :]) * (1.0 - h2 * h2)  # [rows, COLS]

    n_h1, n_h2 = w2.shape
    common.for_chunks(n_h2, actor_back_2)
    barrier()

    def actor_back_1(cols):
        dh1 = common.k_sum(dot_t, lambda k: da2_out[:, k], lambda k: w2[cols, k], n_h2, zeros)
        h1 = h1_out[:, cols]
        da1_out[:, cols] = dh1 * (1.0 - h1 * h1)

    common.for_chunks(n_h1, actor_back_1)


ACTOR_KEYS = ("w1", "b1", "w2", "b2", "w3", "b3")
HEAD_KEYS = ("v1", "c1", "v2", "c2", "v3", "c3")


def make_actor_step(dims: Dims, *, lr: float, max_action: float, precision,
                    backend: common.Backend):
    """`step(PaddedActor, critic head [critic_step.pad_critic's, one head], obs [B, obs])
    -> (PaddedActor, loss)`."""
    p = dims.padded
    adam = common.AdamConst(lr)
    layer_update = common.make_layer_update(adam, precision, backend)
    kernel = functools.partial(_rows_kernel, batch=dims.batch, max_action=max_action,
                               precision=precision, barrier=backend.barrier())
    widths = [p["H1"], p["H2"], p["H1"], p["H2"], p["A"], p["C1"], p["C2"]]  # h1 .. da3, g1, dz2
    rows = backend.rows_for(dims)

    def rows_call(obs, actor, head):
        def row_block(width):
            return pl.BlockSpec((rows, width), lambda i: (i, 0))

        def whole(x):
            return pl.BlockSpec(x.shape, lambda i: (0,) * x.ndim)

        inputs = [obs, *(actor[k] for k in ACTOR_KEYS), *(head[k] for k in HEAD_KEYS)]
        return pl.pallas_call(
            kernel,
            grid=(p["B"] // rows,),
            in_specs=[row_block(p["O"]), *(whole(x) for x in inputs[1:])],
            out_specs=[pl.BlockSpec((rows,), lambda i: (i,)), *(row_block(w) for w in widths)],
            out_shape=[jax.ShapeDtypeStruct((p["B"],), jnp.float32),
                       *(jax.ShapeDtypeStruct((p["B"], w), jnp.float32) for w in widths)],
            **backend.params(),
        )(*inputs)

    def step(state: PaddedActor, head: dict, obs):
        obs = pad_to(obs, (p["B"], p["O"]))
        q, h1, h2, da1, da2, da3, _, _ = rows_call(obs, state.params, head)
        count = state.count + 1
        bc = common.bias_correction(adam, count)
        new, mu, nu = dict(state.params), dict(state.mu), dict(state.nu)
        for i, (x, dy) in enumerate([(obs, da1), (h1, da2), (h2, da3)], start=1):
            w, b = f"w{i}", f"b{i}"
            (new[w], mu[w], nu[w]), (new[b], mu[b], nu[b]) = layer_update(
                x, dy, bc, (new[w], mu[w], nu[w]), (new[b], mu[b], nu[b])
            )
        loss = -jnp.sum(q[: dims.batch]) / dims.batch
        return PaddedActor(new, mu, nu, count), loss

    return step


def actor_block_steps(config, actor_params, critic_params):
    """(init, step, finish) of an actor block through the kernels, for
    `gradient_schedule.run_block`: a fresh Adam, steps against the fixed `critic_params`, and
    Flax actor params at the end."""
    from cemrl_jax.kernels.critic_step import pad_critic

    dims, kwargs = common.block_setup(config, actor_params)
    step = make_actor_step(dims, lr=config.actor_lr, **kwargs)
    head = jax.tree.map(lambda x: x[0], pad_critic(dims, critic_params))  # fixed for the block
    return (
        init_padded(dims, actor_params),
        lambda state, batch, _: step(state, head, batch.obs),
        lambda state: unpad_actor(dims, state.params),
    )
