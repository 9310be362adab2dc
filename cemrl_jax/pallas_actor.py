"""The TD3 actor step as two hand-written kernels (Pallas): `Config.actor_step_impl="pallas"`.

The same maths as `td3.update_actor` for the paper's networks (a 2-hidden-layer tanh actor, a
2-hidden-layer leaky-ReLU critic whose head 1 gives L_pi = -mean Q_1(s, pi(s))), then Adam:

  rows kernel    grid: blocks of ROWS batch rows. Forward through the actor and critic head 1,
                 backward to every pre-activation gradient (da1, da2, da3) and the actor's
                 activations (h1, h2), all in one launch: dL/dq = -1/B does not depend on q, so
                 the critic's backward runs in the same pass over its second layer as its
                 forward, one COLS-wide chunk of the layer at a time.
  layer kernels  one per actor layer, grid: tiles of its weight matrix. dW = X^T dY over the
                 whole batch, the bias gradient (first row of tiles), and Adam on the tile.

XLA's path launches ~40 kernels an actor step (matmuls, their epilogues, Adam per leaf); this
one launches 4 beside the minibatch gather. Every axis is padded to a power of two (Triton's
tiles), once per actor block: `pad_actor` / `unpad_actor`. Zero padding stays zero (its
gradients are zero, so Adam never moves it), and padded batch rows carry dL/dq = 0.

Matmuls follow `Config.matmul_precision` (default: TF32 on recent NVIDIA cards, as XLA's;
float32: exact). On a CPU the kernels run in Pallas' interpreter: the same arithmetic as the
GPU path, for tests (`tests/test_pallas_actor.py` holds them to `td3.update_actor`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

ROWS = 16  # batch rows of one rows-kernel program
COLS = 64  # columns of one chunk of a hidden layer, and of one layer-kernel tile
LEAK = 0.01  # the critic's leaky-ReLU slope (networks.MLP)


def _pow2(n: int, least: int = 16) -> int:
    return max(least, 1 << (int(n) - 1).bit_length())


class Dims(NamedTuple):
    """Real sizes and their padded (power-of-two) sizes."""

    batch: int
    obs: int
    action: int
    actor_hidden: tuple[int, int]
    critic_hidden: tuple[int, int]

    @classmethod
    def of(cls, config, actor_params) -> Dims:
        obs, hidden_1 = _dense(actor_params, 0)["kernel"].shape[-2:]
        hidden_2, action = _dense(actor_params, 2)["kernel"].shape[-2:]
        del hidden_1, hidden_2  # the same as config.actor_hidden (Config checks the depth)
        return cls(config.batch_size, obs, action, tuple(config.actor_hidden),
                   tuple(config.critic_hidden))

    @property
    def padded(self) -> dict[str, int]:
        return {
            "B": _pow2(self.batch, ROWS),
            "O": _pow2(self.obs),
            "A": _pow2(self.action),
            "H1": _pow2(self.actor_hidden[0], COLS),
            "H2": _pow2(self.actor_hidden[1], COLS),
            "C1": _pow2(self.critic_hidden[0], COLS),
            "C2": _pow2(self.critic_hidden[1], COLS),
        }


# --- layouts --------------------------------------------------------------------------------


def _pad_to(x, shape):
    return jnp.pad(x, [(0, s - d) for d, s in zip(x.shape, shape, strict=True)])


def _dense(params, i):
    return params["params"]["MLP_0"][f"TorchDense_{i}"]


def pad_actor(dims: Dims, actor_params) -> dict:
    """Flax actor params -> {w1, b1, w2, b2, w3, b3}, padded; biases as [1, n] rows."""
    p = dims.padded
    shapes = [(p["O"], p["H1"]), (p["H1"], p["H2"]), (p["H2"], p["A"])]
    out = {}
    for i, shape in enumerate(shapes):
        layer = _dense(actor_params, i)
        out[f"w{i + 1}"] = _pad_to(layer["kernel"], shape)
        out[f"b{i + 1}"] = _pad_to(layer["bias"][None], (1, shape[1]))
    return out


def unpad_actor(dims: Dims, padded: dict, like) -> dict:
    """The inverse of `pad_actor`, into the tree of `like` (Flax actor params)."""
    sizes = [dims.obs, *dims.actor_hidden, dims.action]
    layers = {
        f"TorchDense_{i}": {
            "kernel": padded[f"w{i + 1}"][: sizes[i], : sizes[i + 1]],
            "bias": padded[f"b{i + 1}"][0, : sizes[i + 1]],
        }
        for i in range(3)
    }
    assert set(layers) == set(like["params"]["MLP_0"])
    return {"params": {"MLP_0": layers}}


def pad_critic_head(dims: Dims, critic_params) -> dict:
    """Head 1 of the (vmapped) critic, padded: its first layer split into obs and action rows."""
    p = dims.padded
    l0, l1, l2 = (jax.tree.map(lambda x: x[0], _vdense(critic_params, i)) for i in range(3))
    return {
        "v1s": _pad_to(l0["kernel"][: dims.obs], (p["O"], p["C1"])),
        "v1a": _pad_to(l0["kernel"][dims.obs :], (p["A"], p["C1"])),
        "c1": _pad_to(l0["bias"][None], (1, p["C1"])),
        "v2": _pad_to(l1["kernel"], (p["C1"], p["C2"])),
        "c2": _pad_to(l1["bias"][None], (1, p["C2"])),
        "v3": _pad_to(l2["kernel"][:, 0][None], (1, p["C2"])),
        "c3": l2["bias"].reshape(1, 1),
    }


def _vdense(params, i):
    return params["params"]["VmapMLP_0"][f"TorchDense_{i}"]


# --- the rows kernel -----------------------------------------------------------------------


def _rows_kernel(
    obs, w1, b1, w2, b2, w3, b3, v1s, v1a, c1, v2, c2, v3, c3,  # inputs
    q_out, h1_out, h2_out, da1_out, da2_out, da3_out,  # outputs, blocks of ROWS rows
    *, batch: int, max_action: float, precision, barrier,
):  # fmt: skip
    dot = functools.partial(jnp.dot, precision=precision, preferred_element_type=jnp.float32)

    def dot_t(a, b):  # a @ b.T
        return lax.dot_general(a, b, (((1,), (1,)), ((), ())), precision=precision,
                               preferred_element_type=jnp.float32)

    rows = pl.program_id(0) * ROWS + lax.broadcasted_iota(jnp.int32, (ROWS, 1), 0)
    dq = jnp.where(rows < batch, -1.0 / batch, 0.0)  # dL/dq, [ROWS, 1]; 0 on padded rows
    s = obs[...]  # [ROWS, O]
    n_h2, n_c2 = w2.shape[1] // COLS, v2.shape[1] // COLS

    # Actor forward: h1 whole, h2 a chunk at a time (stored), a3 accumulated.
    h1 = jnp.tanh(dot(s, w1[...]) + b1[...])  # [ROWS, H1]
    h1_out[...] = h1

    def actor_chunk(j, a3):
        cols = pl.ds(pl.multiple_of(j * COLS, COLS), COLS)
        h2_j = jnp.tanh(dot(h1, w2[:, cols]) + b2[:, cols])  # [ROWS, COLS]
        h2_out[:, cols] = h2_j
        return a3 + dot(h2_j, w3[cols, :])

    a3 = lax.fori_loop(0, n_h2, actor_chunk, jnp.zeros((ROWS, w3.shape[1]), jnp.float32))
    u = jnp.tanh(a3 + b3[...])  # [ROWS, A]; 0 in padded action columns
    action = max_action * u

    # Critic head 1 forward and backward together, a chunk of its second layer at a time.
    z1 = dot(s, v1s[...]) + dot(action, v1a[...]) + c1[...]
    g1 = jnp.where(z1 > 0, z1, LEAK * z1)  # [ROWS, C1]

    def critic_chunk(j, carry):
        q, dg1 = carry
        cols = pl.ds(pl.multiple_of(j * COLS, COLS), COLS)
        z2_j = dot(g1, v2[:, cols]) + c2[:, cols]  # [ROWS, COLS]
        v3_j = v3[:, cols]  # [1, COLS]
        q = q + jnp.sum(jnp.where(z2_j > 0, z2_j, LEAK * z2_j) * v3_j, axis=1)
        dz2_j = dq * v3_j * jnp.where(z2_j > 0, 1.0, LEAK)
        return q, dg1 + dot_t(dz2_j, v2[:, cols])

    q, dg1 = lax.fori_loop(
        0, n_c2, critic_chunk, (jnp.zeros((ROWS,), jnp.float32), jnp.zeros_like(g1))
    )
    q_out[...] = q + c3[0, 0]
    dz1 = dg1 * jnp.where(g1 > 0, 1.0, LEAK)  # sign(g1) = sign(z1)
    da3 = dot_t(dz1, v1a[...]) * (max_action * (1.0 - u * u))  # [ROWS, A]
    da3_out[...] = da3
    barrier()  # h1 and h2 were stored by other threads of this program

    # Actor backward: da2 a chunk at a time (stored), dh1 accumulated.
    def actor_back(j, dh1):
        cols = pl.ds(pl.multiple_of(j * COLS, COLS), COLS)
        h2_j = h2_out[:, cols]
        da2_j = dot_t(da3, w3[cols, :]) * (1.0 - h2_j * h2_j)  # [ROWS, COLS]
        da2_out[:, cols] = da2_j
        return dh1 + dot_t(da2_j, w2[:, cols])

    dh1 = lax.fori_loop(0, n_h2, actor_back, jnp.zeros_like(h1))
    h1 = h1_out[...]  # read back rather than kept in registers through both passes
    da1_out[...] = dh1 * (1.0 - h1 * h1)


# --- the layer kernel -------------------------------------------------------------------------


class AdamConst(NamedTuple):
    lr: float
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8


def _adam(adam: AdamConst, g, p, m, v, bc):
    """optax.adam on one tile; bc = [1 - b1^t, 1 - b2^t]."""
    m = adam.b1 * m + (1.0 - adam.b1) * g
    v = adam.b2 * v + (1.0 - adam.b2) * (g * g)
    update = (m / bc[0]) / (jnp.sqrt(v / bc[1]) + adam.eps)
    return p - adam.lr * update, m, v


def _layer_kernel(
    x, dy, bc_ref, w, mw, vw, b, mb, vb,  # inputs
    w_out, mw_out, vw_out, b_out, mb_out, vb_out,  # outputs (aliased to w .. vb)
    *, adam: AdamConst, precision,
):  # fmt: skip
    bc = (bc_ref[0], bc_ref[1])
    dy_ = dy[...]  # [B, tile_cols]
    g = lax.dot_general(x[...], dy_, (((0,), (0,)), ((), ())), precision=precision,
                        preferred_element_type=jnp.float32)  # [tile_rows, tile_cols]
    w_out[...], mw_out[...], vw_out[...] = _adam(adam, g, w[...], mw[...], vw[...], bc)

    @pl.when(pl.program_id(0) == 0)
    def _bias():
        gb = jnp.sum(dy_, axis=0, keepdims=True)  # [1, tile_cols]
        b_out[...], mb_out[...], vb_out[...] = _adam(adam, gb, b[...], mb[...], vb[...], bc)


# --- one actor step ---------------------------------------------------------------------------


class PaddedActor(NamedTuple):
    """An actor block's state in the padded layout: params, Adam's moments, its step count."""

    params: dict  # {w1, b1, w2, b2, w3, b3}
    mu: dict  # Adam's first moments, the same tree
    nu: dict  # Adam's second moments
    count: jax.Array  # [] int32 steps taken


def init_padded(dims: Dims, actor_params) -> PaddedActor:
    params = pad_actor(dims, actor_params)
    zeros = jax.tree.map(jnp.zeros_like, params)
    return PaddedActor(params, zeros, zeros, jnp.zeros((), jnp.int32))


def make_actor_step(dims: Dims, *, lr: float, max_action: float, precision, interpret: bool):
    """`step(PaddedActor, padded critic head, obs [B, obs]) -> (PaddedActor, loss)`."""
    p = dims.padded
    adam = AdamConst(lr)
    barrier = (lambda: None) if interpret else _triton_barrier()
    params = {"interpret": True} if interpret else {"compiler_params": _triton_params()}
    n_rows = p["B"] // ROWS

    def rows_call(obs, actor, head):
        row_block = lambda width: pl.BlockSpec((ROWS, width), lambda i: (i, 0))  # noqa: E731
        whole = lambda x: pl.BlockSpec(x.shape, lambda i: (0,) * x.ndim)  # noqa: E731
        inputs = [obs, *(actor[k] for k in ("w1", "b1", "w2", "b2", "w3", "b3")),
                  *(head[k] for k in ("v1s", "v1a", "c1", "v2", "c2", "v3", "c3"))]
        widths = [p["H1"], p["H2"], p["H1"], p["H2"], p["A"]]
        return pl.pallas_call(
            functools.partial(_rows_kernel, batch=dims.batch, max_action=max_action,
                              precision=precision, barrier=barrier),
            grid=(n_rows,),
            in_specs=[row_block(p["O"]), *(whole(x) for x in inputs[1:])],
            out_specs=[pl.BlockSpec((ROWS,), lambda i: (i,)), *(row_block(w) for w in widths)],
            out_shape=[jax.ShapeDtypeStruct((p["B"],), jnp.float32),
                       *(jax.ShapeDtypeStruct((p["B"], w), jnp.float32) for w in widths)],
            **params,
        )(*inputs)

    def layer_call(x, dy, bc, w, mw, vw, b, mb, vb):
        tile_r, tile_c = min(COLS, w.shape[0]), min(COLS, w.shape[1])
        tile = pl.BlockSpec((tile_r, tile_c), lambda i, j: (i, j))
        bias = pl.BlockSpec((1, tile_c), lambda i, j: (0, j))
        return pl.pallas_call(
            functools.partial(_layer_kernel, adam=adam, precision=precision),
            grid=(w.shape[0] // tile_r, w.shape[1] // tile_c),
            in_specs=[pl.BlockSpec((x.shape[0], tile_r), lambda i, j: (0, i)),
                      pl.BlockSpec((dy.shape[0], tile_c), lambda i, j: (0, j)),
                      pl.BlockSpec((2,), lambda i, j: (0,)),
                      tile, tile, tile, bias, bias, bias],
            out_specs=[tile, tile, tile, bias, bias, bias],
            out_shape=[jax.ShapeDtypeStruct(a.shape, a.dtype) for a in (w, mw, vw, b, mb, vb)],
            input_output_aliases={3: 0, 4: 1, 5: 2, 6: 3, 7: 4, 8: 5},
            **params,
        )(x, dy, bc, w, mw, vw, b, mb, vb)

    def step(state: PaddedActor, head: dict, obs):
        obs = _pad_to(obs, (p["B"], p["O"]))
        q, h1, h2, da1, da2, da3 = rows_call(obs, state.params, head)
        count = state.count + 1
        t = count.astype(jnp.float32)
        bc = jnp.stack([1.0 - adam.b1**t, 1.0 - adam.b2**t])
        new, mu, nu = dict(state.params), dict(state.mu), dict(state.nu)
        for i, (x, dy) in enumerate([(obs, da1), (h1, da2), (h2, da3)], start=1):
            w, b = f"w{i}", f"b{i}"
            new[w], mu[w], nu[w], new[b], mu[b], nu[b] = layer_call(
                x, dy, bc, new[w], mu[w], nu[w], new[b], mu[b], nu[b]
            )
        loss = -jnp.sum(q[: dims.batch]) / dims.batch
        return PaddedActor(new, mu, nu, count), loss

    return step


def actor_block(config, draw, actor_params, critic_params, num_steps):
    """`gradient_schedule.actor_block` through the kernels: `num_steps` actor steps from a fresh
    Adam against the fixed `critic_params`; `draw(i) -> (batch, _)` gives step i's minibatch."""
    from cemrl_jax.core import fori_loop
    from cemrl_jax.networks import make_actor, matmul_precision

    dims = Dims.of(config, actor_params)
    step = make_actor_step(
        dims,
        lr=config.actor_lr,
        max_action=make_actor(config, dims.action).max_action,
        precision=matmul_precision(config.matmul_precision),
        interpret=jax.default_backend() != "gpu",
    )
    head = pad_critic_head(dims, critic_params)  # once a block: the critic does not change

    def body(i, carry):
        state, loss_sum = carry
        batch, _ = draw(i)
        state, loss = step(state, head, batch.obs)
        return state, loss_sum + loss

    init = (init_padded(dims, actor_params), jnp.zeros(()))
    state, loss_sum = fori_loop(num_steps, body, init, config.loop_unroll)
    return unpad_actor(dims, state.params, actor_params), loss_sum / jnp.maximum(num_steps, 1)


def _triton_params():
    from jax.experimental.pallas import triton as plt

    return plt.CompilerParams(num_warps=4, num_stages=1)


def _triton_barrier():
    from jax.experimental.pallas import triton as plt

    return plt.debug_barrier
