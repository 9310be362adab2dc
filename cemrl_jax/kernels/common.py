"""What the hand-written learner steps share: padded sizes, the layer kernels, Adam.

Triton's tiles have power-of-two sides, so every axis is padded once per gradient block (never
per step): the batch and the narrow inputs and outputs to powers of two, a hidden layer's width
to a multiple of COLS (400 -> 448, 300 -> 320), since a kernel only ever loads a hidden layer
COLS columns at a time (a block may be any size; a load must be a power of two). Zero padding
stays zero: its gradients are zero, so Adam never moves it.

A step is a chain of layer kernels, each spread over the card: its grid tiles the layer's output
(`kernel_rows` batch rows x COLS columns a program), and each program sums its tile over the
layer's inputs, COLS at a time. One launch a layer pass, with the activation, its derivative or a
loss term fused in:

  forward   out = epilogue(X W + b)      (tanh, leaky ReLU, the action's scale and noise, ...)
  backward  dX = dact(dY W^T, h)         (h: the layer input's activation, for its derivative)
  update    dW = X^T dY, the bias gradient sum(dY), Adam on both and, for a critic, the Polyak
            update of their targets; its grid tiles W, COLS x COLS.

(A first version took a block of batch rows through every layer in one program: a chain of
150-320 dependent tiles on a few SMs, 3-5x slower than XLA's steps on an H200.)
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

MIN_ROWS = 16  # Triton's smallest dot: the least batch rows of a program's tile
COLS = 64  # columns of one chunk of a hidden layer, and the side of a layer-kernel tile
# Batch rows one dot of the layer kernel sums over: a larger batch is summed in chunks of this
# many (at 256 rows in one dot, sm_90 spills registers; at 512 it needs 256 KiB of shared
# memory: `benchmarks.kernel_resources --set batch_size=...`).
UPDATE_ROWS = 128
LEAK = 0.01  # the critic's leaky-ReLU slope (networks.MLP)


def pow2(n: int, least: int = 16) -> int:
    return max(least, 1 << (int(n) - 1).bit_length())


def cols_multiple(n: int) -> int:
    """n rounded up to a multiple of COLS: a hidden layer's padded width."""
    return -(-int(n) // COLS) * COLS


class Dims(NamedTuple):
    """Real sizes; `padded` gives their padded sizes."""

    batch: int
    obs: int
    action: int
    actor_hidden: tuple[int, int]
    critic_hidden: tuple[int, int]

    @classmethod
    def of(cls, config, obs_size: int, action_size: int) -> Dims:
        return cls(config.batch_size, obs_size, action_size, tuple(config.actor_hidden),
                   tuple(config.critic_hidden))

    @property
    def padded(self) -> dict[str, int]:
        # obs padded to at least the action's width: the action's rows of the critic's first
        # layer start at O, a multiple of A (a backward kernel's tiles of W's rows)
        a = pow2(self.action)
        o = max(pow2(self.obs), a)
        return {
            "B": pow2(self.batch, MIN_ROWS),
            "O": o,
            "A": a,
            "X": pow2(o + a),  # the critic's input: obs rows [0, O), action rows [O, O + A)
            "H1": cols_multiple(self.actor_hidden[0]),
            "H2": cols_multiple(self.actor_hidden[1]),
            "C1": cols_multiple(self.critic_hidden[0]),
            "C2": cols_multiple(self.critic_hidden[1]),
        }


def pad_to(x, shape):
    return jnp.pad(x, [(0, s - d) for d, s in zip(x.shape, shape, strict=True)])


def dense(params, module: str, i: int):
    return params["params"][module][f"TorchDense_{i}"]


def block_setup(config, actor_params) -> tuple[Dims, dict]:
    """A gradient block's Dims (sizes read off the Flax actor params) and the keywords every
    step builder takes: max_action, precision, backend."""
    from cemrl_jax.networks import make_actor, matmul_precision

    obs_size = dense(actor_params, "MLP_0", 0)["kernel"].shape[-2]
    action_size = dense(actor_params, "MLP_0", 2)["kernel"].shape[-1]
    return Dims.of(config, obs_size, action_size), {
        "max_action": make_actor(config, action_size).max_action,
        "precision": matmul_precision(config.matmul_precision),
        "backend": Backend.of(config),
    }


class Backend(NamedTuple):
    """Where the kernels run: Pallas' interpreter (a CPU), or Triton with these options."""

    interpret: bool
    num_warps: int = 4  # per program (Config.kernel_warps)
    num_stages: int = 3  # software-pipelined loads in the tiles' loops (Config.kernel_stages)
    rows: int = 16  # batch rows of a program's output tile (Config.kernel_rows)

    @classmethod
    def of(cls, config) -> Backend:
        return cls(jax.default_backend() != "gpu", config.kernel_warps, config.kernel_stages,
                   config.kernel_rows)

    def rows_for_batch(self, batch: int) -> int:
        """The rows a program takes of a padded batch (all of it, if it is smaller)."""
        return min(self.rows, batch)

    def params(self) -> dict:
        """`pallas_call` keywords."""
        if self.interpret:
            return {"interpret": True}
        from jax.experimental.pallas import triton as plt

        return {"compiler_params": plt.CompilerParams(num_warps=self.num_warps,
                                                      num_stages=self.num_stages)}


def dots(precision):
    """(a @ b, a @ b.T), float32 accumulation at `precision`."""
    dot = functools.partial(jnp.dot, precision=precision, preferred_element_type=jnp.float32)

    def dot_t(a, b):
        return lax.dot_general(a, b, (((1,), (1,)), ((), ())), precision=precision,
                               preferred_element_type=jnp.float32)

    return dot, dot_t


def leaky(z):  # the critic's activation, as networks.MLP applies it
    return jax.nn.leaky_relu(z, LEAK)


def leaky_slope(z):
    """d leaky(z) / dz as JAX's autodiff takes it (slope 1 at z = 0). Also right for leaky(z)
    in place of z, which has z's sign (but for a z so small that LEAK z rounds to -0)."""
    return jnp.where(z >= 0, 1.0, LEAK)


def chunk(j, size: int = COLS):
    """Indices [j * size, (j + 1) * size)."""
    return pl.ds(pl.multiple_of(j * size, size), size)


def k_sum(dot, a, b, k: int, init):
    """sum over chunks ks of `k` (COLS wide, or all of k if narrower) of dot(a(ks), b(ks)).

    `a`, `b` load a chunk's tiles from refs, so no operand wider than COLS lives in registers
    (Triton keeps a dot's operands there whole): the forward and backward kernels' matmuls go
    this way (the layer kernel sums over the batch UPDATE_ROWS rows at a time).
    """
    size = min(COLS, k)
    return lax.fori_loop(0, k // size, lambda i, acc: acc + dot(a(chunk(i, size)),
                                                                 b(chunk(i, size))), init)


def batch_mask(batch: int, rows: int):
    """[rows, 1]: whether this program's `rows` rows are real batch rows (not padding)."""
    index = pl.program_id(0) * rows + lax.broadcasted_iota(jnp.int32, (rows, 1), 0)
    return index < batch


# --- the forward and backward layer kernels ---------------------------------------------------


def row_spec(rows: int, width: int) -> pl.BlockSpec:
    """Row block i of a [B, width] array (grid (i, ...))."""
    return pl.BlockSpec((rows, width), lambda i, *_: (i, 0))


def whole_spec(x) -> pl.BlockSpec:
    """All of `x` in every program."""
    return pl.BlockSpec(x.shape, lambda *_: (0,) * x.ndim)


def _forward_kernel(x, w, b, *refs, epilogue, n_tiles: int, n_cols: int, precision):
    """A tile of epilogue(X W + b): refs = `n_tiles` [rows, cols] inputs, `n_cols` [1, cols]
    inputs, then the outputs."""
    dot, _ = dots(precision)
    tiles, col_rows = refs[:n_tiles], refs[n_tiles : n_tiles + n_cols]
    outs = refs[n_tiles + n_cols :]
    rows, cols = outs[0].shape
    z = k_sum(dot, lambda k: x[:, k], lambda k: w[k, :], x.shape[1], jnp.zeros((rows, cols)))
    results = epilogue(z + b[...], *(t[...] for t in tiles), *(c[...] for c in col_rows))
    for out, value in zip(outs, results if isinstance(results, tuple) else (results,),
                          strict=True):
        out[...] = value


def forward(x, w, b, epilogue, *, backend: Backend, precision, tiles=(), col_rows=(),
            n_out: int = 1, name: str | None = None):
    """epilogue(x @ w + b, *tiles, *col_rows) -> `n_out` arrays [B, N]: one launch, a program a
    [rows, cols] tile of the output (cols = min(COLS, N)).

    x [B, K], w [K, N], b [1, N]; `tiles` are [B, N] arrays and `col_rows` [1, N] arrays, each
    given to the epilogue as the program's tile (e.g. target noise, a column of the next
    layer). The epilogue may call `batch_mask` (the grid's axis 0 is the row blocks). `name`
    names the kernel (in a profiler's trace, `benchmarks.kernel_trace`).
    """
    (n_rows, k), n = x.shape, w.shape[1]
    rows, cols = backend.rows_for_batch(n_rows), min(COLS, n)
    tile, col_row = (pl.BlockSpec((rows, cols), lambda i, j: (i, j)),
                     pl.BlockSpec((1, cols), lambda i, j: (0, j)))
    kernel = functools.partial(_forward_kernel, epilogue=epilogue, n_tiles=len(tiles),
                               n_cols=len(col_rows), precision=precision)
    outs = pl.pallas_call(
        kernel,
        grid=(n_rows // rows, n // cols),
        in_specs=[pl.BlockSpec((rows, k), lambda i, j: (i, 0)),
                  pl.BlockSpec((k, cols), lambda i, j: (0, j)), col_row,
                  *[tile] * len(tiles), *[col_row] * len(col_rows)],
        out_specs=[tile] * n_out,
        out_shape=[jax.ShapeDtypeStruct((n_rows, n), jnp.float32)] * n_out,
        name=name,
        **backend.params(),
    )(x, w, b, *tiles, *col_rows)
    return outs[0] if n_out == 1 else tuple(outs)


def _backward_kernel(dy, w, h, dx, *, dact, first_row: int, precision):
    """A tile of dact(dY W[rows]^T, h): W's rows [first_row + j cols, ... + cols)."""
    _, dot_t = dots(precision)
    rows, cols = dx.shape
    w_rows = pl.ds(pl.multiple_of(first_row + pl.program_id(1) * cols, cols), cols)
    acc = k_sum(dot_t, lambda k: dy[:, k], lambda k: w[w_rows, k], dy.shape[1],
                jnp.zeros((rows, cols)))
    dx[...] = dact(acc, h[...])


def backward(dy, w, h, dact, *, backend: Backend, precision, first_row: int = 0,
             name: str | None = None):
    """dact(dy @ w[first_row : first_row + M].T, h) [B, M], M = h's width: the gradient of a
    layer's input (its rows of W) through the input's activation. One launch, a program a tile.

    dy [B, N], w [K, N], h [B, M]."""
    n_rows, m = h.shape
    rows, cols = backend.rows_for_batch(n_rows), min(COLS, m)
    assert first_row % cols == 0, (first_row, cols)
    tile = pl.BlockSpec((rows, cols), lambda i, j: (i, j))
    kernel = functools.partial(_backward_kernel, dact=dact, first_row=first_row,
                               precision=precision)
    return pl.pallas_call(
        kernel,
        grid=(n_rows // rows, m // cols),
        in_specs=[row_spec(rows, dy.shape[1]), whole_spec(w), tile],
        out_specs=tile,
        out_shape=jax.ShapeDtypeStruct((n_rows, m), jnp.float32),
        name=name,
        **backend.params(),
    )(dy, w, h)


def _policy_input_kernel(obs, h2, w3, b3, v1, c1, *refs, act, n_tiles: int, precision):
    """A tile of g1 = leaky([s, act(u)] V1 + c1) with u = tanh(h2 W3 + b3), the policy's output
    for the program's rows (every column program computes it; the first one stores it)."""
    dot, _ = dots(precision)
    tiles, (g1_out, u_out) = refs[:n_tiles], refs[n_tiles:]
    (rows, n_obs), n_act = obs.shape, u_out.shape[1]
    u = jnp.tanh(k_sum(dot, lambda k: h2[:, k], lambda k: w3[k, :], h2.shape[1],
                       jnp.zeros((rows, n_act))) + b3[...])
    action = act(u, *(t[...] for t in tiles))
    z = k_sum(dot, lambda k: obs[:, k], lambda k: v1[k, :], n_obs,
              dot(action, v1[pl.ds(n_obs, n_act), :]))
    g1_out[...] = leaky(z + c1[...])

    @pl.when(pl.program_id(1) == 0)
    def _store_u():
        u_out[...] = u


def policy_input(obs, h2, w3, b3, v1, c1, act, *, backend: Backend, precision, tiles=(),
                 name: str | None = None):
    """(g1, u): the policy's output layer u = tanh(h2 W3 + b3) [B, A] and, in the same launch,
    the critic's first layer on (s, act(u, *tiles)), g1 = leaky(x V1 + c1) [B, C1].

    obs [B, O], h2 [B, H2], w3 [H2, A], b3 [1, A], v1 [X, C1] (obs rows [0, O), action rows
    [O, O + A)), c1 [1, C1]; `tiles` [B, A] (the target noise) go to `act` as row blocks."""
    (n_rows, n_obs), n_act, n_c1 = obs.shape, w3.shape[1], v1.shape[1]
    rows, cols = backend.rows_for_batch(n_rows), min(COLS, n_c1)
    kernel = functools.partial(_policy_input_kernel, act=act, n_tiles=len(tiles),
                               precision=precision)
    return tuple(pl.pallas_call(
        kernel,
        grid=(n_rows // rows, n_c1 // cols),
        in_specs=[row_spec(rows, n_obs), row_spec(rows, h2.shape[1]), whole_spec(w3),
                  whole_spec(b3), pl.BlockSpec((v1.shape[0], cols), lambda i, j: (0, j)),
                  pl.BlockSpec((1, cols), lambda i, j: (0, j)),
                  *[row_spec(rows, n_act)] * len(tiles)],
        out_specs=[pl.BlockSpec((rows, cols), lambda i, j: (i, j)), row_spec(rows, n_act)],
        out_shape=[jax.ShapeDtypeStruct((n_rows, n_c1), jnp.float32),
                   jax.ShapeDtypeStruct((n_rows, n_act), jnp.float32)],
        name=name,
        **backend.params(),
    )(obs, h2, w3, b3, v1, c1, *tiles))


def tanh_grad(acc, h):  # d tanh(z) / dz = 1 - tanh(z)^2
    return acc * (1.0 - h * h)


def leaky_grad(acc, h):
    return acc * leaky_slope(h)


# --- Adam and the layer kernel -----------------------------------------------------------------


class AdamConst(NamedTuple):
    lr: float
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8


def adam_update(adam: AdamConst, g, p, m, v, bc):
    """optax.adam on one tile, in its order of operations; bc = [1 - b1^t, 1 - b2^t]."""
    m = adam.b1 * m + (1.0 - adam.b1) * g
    v = adam.b2 * v + (1.0 - adam.b2) * (g * g)
    update = (m / bc[0]) / (jnp.sqrt(v / bc[1]) + adam.eps)
    return p - adam.lr * update, m, v


def bias_correction(adam: AdamConst, count):
    """[1 - b1^t, 1 - b2^t] for step t = count (optax counts from 1)."""
    t = count.astype(jnp.float32)
    return jnp.stack([1.0 - adam.b1**t, 1.0 - adam.b2**t])


def update_layers(trees: tuple[dict, ...], layers, update) -> list[dict]:
    """One Adam step of every layer of a padded network: `trees` its (params, mu, nu[, target])
    dicts, `layers` [(w_key, b_key, *args)], `update(w_state, b_state, w_key, *args) ->
    (w_state, b_state)` one layer's kernel (states: the layer's tensor in each tree, in order).
    The new trees, in `trees`' order."""
    new = [dict(t) for t in trees]
    for w_key, b_key, *args in layers:
        w_state, b_state = update(tuple(t[w_key] for t in new), tuple(t[b_key] for t in new),
                                  w_key, *args)
        for tree, w_new, b_new in zip(new, w_state, b_state, strict=True):
            tree[w_key], tree[b_key] = w_new, b_new
    return new


def _weight_grad(x, dy, precision):  # x [rows, tile_rows], dy [rows, tile_cols]: x^T dy
    return lax.dot_general(x, dy, (((0,), (0,)), ((), ())), precision=precision,
                           preferred_element_type=jnp.float32)


def _layer_kernel(*refs, adam: AdamConst, precision, tau):
    # refs: x [B, tile_rows], dy [B, tile_cols], bc [2], then the weight's n tiles [tile_rows,
    # tile_cols] and the bias's n [1, tile_cols], then the same 2n as outputs
    n = 4 if tau is not None else 3  # per tensor: param, mu, nu (, target)
    x, dy, bc_ref, *rest = refs
    w_in, b_in = rest[:n], rest[n : 2 * n]
    w_out, b_out = rest[2 * n : 3 * n], rest[3 * n :]
    bc = (bc_ref[0], bc_ref[1])
    batch = x.shape[0]
    if batch <= UPDATE_ROWS:  # one dot over the batch; the bias gradient where it is used
        dy_ = dy[...]
        g = _weight_grad(x[...], dy_, precision)  # [tile_rows, tile_cols]
        g_bias = None
    else:  # B is a power of two: whole chunks of UPDATE_ROWS rows, both gradients summed

        def add_chunk(i, acc):
            rows = chunk(i, UPDATE_ROWS)
            dy_rows = dy[rows, :]
            return (acc[0] + _weight_grad(x[rows, :], dy_rows, precision),
                    acc[1] + jnp.sum(dy_rows, axis=0, keepdims=True))

        zeros = (jnp.zeros((x.shape[1], dy.shape[1]), jnp.float32),
                 jnp.zeros((1, dy.shape[1]), jnp.float32))
        g, g_bias = lax.fori_loop(0, batch // UPDATE_ROWS, add_chunk, zeros)

    def update(grad, ins, outs):
        p, m, v = adam_update(adam, grad, ins[0][...], ins[1][...], ins[2][...], bc)
        outs[0][...], outs[1][...], outs[2][...] = p, m, v
        if tau is not None:  # optax.incremental_update(new, old, tau)
            outs[3][...] = tau * p + (1.0 - tau) * ins[3][...]

    update(g, w_in, w_out)

    @pl.when(pl.program_id(0) == 0)
    def _bias():
        grad = jnp.sum(dy_, axis=0, keepdims=True) if g_bias is None else g_bias  # [1, tile_cols]
        update(grad, b_in, b_out)


def make_layer_update(adam: AdamConst, precision, backend: Backend, tau: float | None = None):
    """`update(x, dy, bc, w_state, b_state, name) -> (w_state, b_state)`: one layer's Adam step.

    x [B, n_in], dy [B, n_out]; w_state = (W, mu, nu[, target]) [n_in, n_out] each; b_state the
    same for the bias, [1, n_out]; with `tau`, the targets' Polyak update too.
    """
    kernel = functools.partial(_layer_kernel, adam=adam, precision=precision, tau=tau)
    params = backend.params()

    def update(x, dy, bc, w_state, b_state, name: str | None = None):
        w = w_state[0]
        tile_r, tile_c = min(COLS, w.shape[0]), min(COLS, w.shape[1])
        tile = pl.BlockSpec((tile_r, tile_c), lambda i, j: (i, j))
        bias = pl.BlockSpec((1, tile_c), lambda i, j: (0, j))
        n = len(w_state)
        operands = [x, dy, bc, *w_state, *b_state]
        outs = pl.pallas_call(
            kernel,
            grid=(w.shape[0] // tile_r, w.shape[1] // tile_c),
            in_specs=[pl.BlockSpec((x.shape[0], tile_r), lambda i, j: (0, i)),
                      pl.BlockSpec((dy.shape[0], tile_c), lambda i, j: (0, j)),
                      pl.BlockSpec((2,), lambda i, j: (0,)),
                      *[tile] * n, *[bias] * n],
            out_specs=[*[tile] * n, *[bias] * n],
            out_shape=[jax.ShapeDtypeStruct(a.shape, a.dtype) for a in operands[3:]],
            input_output_aliases={3 + k: k for k in range(2 * n)},
            name=name,
            **params,
        )(*operands)
        return tuple(outs[:n]), tuple(outs[n:])

    return update
