"""What the hand-written learner steps share: padded sizes, Adam, and the layer kernel.

Triton's tiles have power-of-two sides, so every axis is padded once per gradient block (never
per step). Zero padding stays zero: its gradients are zero, so Adam never moves it.

The layer kernel is the second half of every step: for one weight matrix W [n_in, n_out] and its
bias, the gradient dW = X^T dY over the whole batch (X: the layer's inputs, dY: the gradients of
its pre-activations, both written by a step's rows kernel), the bias gradient sum(dY), Adam on
both and, for a critic, the Polyak update of their targets. Its grid tiles W, COLS x COLS.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

MIN_ROWS = 16  # Triton's smallest dot: the least batch rows of a rows-kernel program
COLS = 64  # columns of one chunk of a hidden layer, and the side of a layer-kernel tile
LEAK = 0.01  # the critic's leaky-ReLU slope (networks.MLP)


def pow2(n: int, least: int = 16) -> int:
    return max(least, 1 << (int(n) - 1).bit_length())


class Dims(NamedTuple):
    """Real sizes; `padded` gives their power-of-two sizes."""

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
        o, a = pow2(self.obs), pow2(self.action)
        return {
            "B": pow2(self.batch, MIN_ROWS),
            "O": o,
            "A": a,
            "X": pow2(o + a),  # the critic's input: obs rows [0, O), action rows [O, O + A)
            "H1": pow2(self.actor_hidden[0], COLS),
            "H2": pow2(self.actor_hidden[1], COLS),
            "C1": pow2(self.critic_hidden[0], COLS),
            "C2": pow2(self.critic_hidden[1], COLS),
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
    num_stages: int = 2  # software-pipelined loads in the tiles' loops (Config.kernel_stages)
    rows: int = 16  # batch rows of a rows-kernel program (Config.kernel_rows)

    @classmethod
    def of(cls, config) -> Backend:
        return cls(jax.default_backend() != "gpu", config.kernel_warps, config.kernel_stages,
                   config.kernel_rows)

    def rows_for(self, dims: Dims) -> int:
        """The rows a program takes for `dims`' padded batch (all of it, if it is smaller)."""
        return min(self.rows, dims.padded["B"])

    def params(self) -> dict:
        """`pallas_call` keywords."""
        if self.interpret:
            return {"interpret": True}
        from jax.experimental.pallas import triton as plt

        return {"compiler_params": plt.CompilerParams(num_warps=self.num_warps,
                                                      num_stages=self.num_stages)}

    def barrier(self):
        """A barrier between a program's threads (stores, then loads of other threads')."""
        if self.interpret:
            return lambda: None
        from jax.experimental.pallas import triton as plt

        return plt.debug_barrier


def dots(precision):
    """(a @ b, a @ b.T), float32 accumulation at `precision`."""
    dot = functools.partial(jnp.dot, precision=precision, preferred_element_type=jnp.float32)

    def dot_t(a, b):
        return lax.dot_general(a, b, (((1,), (1,)), ((), ())), precision=precision,
                               preferred_element_type=jnp.float32)

    return dot, dot_t


def leaky(z):
    return jnp.where(z > 0, z, LEAK * z)


def leaky_slope(z):  # also right for leaky(z) in place of z: it has z's sign
    return jnp.where(z > 0, 1.0, LEAK)


def chunk(j, size: int = COLS):
    """Indices [j * size, (j + 1) * size)."""
    return pl.ds(pl.multiple_of(j * size, size), size)


def k_sum(dot, a, b, k: int, init):
    """sum over chunks ks of `k` (COLS wide, or all of k if narrower) of dot(a(ks), b(ks)).

    `a`, `b` load a chunk's tiles from refs, so no operand wider than COLS lives in registers
    (Triton keeps a dot's operands there whole): the rows kernels' matmuls all go this way.
    """
    size = min(COLS, k)
    return lax.fori_loop(0, k // size, lambda i, acc: acc + dot(a(chunk(i, size)),
                                                                 b(chunk(i, size))), init)


def for_chunks(n: int, body) -> None:
    """body(cols) for every COLS-wide chunk of n columns."""

    def run(j, carry):
        body(chunk(j))
        return carry

    lax.fori_loop(0, n // COLS, run, 0)


def batch_mask(batch: int, rows: int):
    """[rows, 1]: whether this program's `rows` rows are real batch rows (not padding)."""
    index = pl.program_id(0) * rows + lax.broadcasted_iota(jnp.int32, (rows, 1), 0)
    return index < batch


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


def _layer_kernel(*refs, adam: AdamConst, precision, tau):
    n = 4 if tau is not None else 3  # per tensor: param, mu, nu (, target)
    x, dy, bc_ref, *rest = refs
    w_in, b_in = rest[:n], rest[n : 2 * n]
    w_out, b_out = rest[2 * n : 3 * n], rest[3 * n :]
    bc = (bc_ref[0], bc_ref[1])
    dy_ = dy[...]  # [B, tile_cols]
    g = lax.dot_general(x[...], dy_, (((0,), (0,)), ((), ())), precision=precision,
                        preferred_element_type=jnp.float32)  # [tile_rows, tile_cols]

    def update(grad, ins, outs):
        p, m, v = adam_update(adam, grad, ins[0][...], ins[1][...], ins[2][...], bc)
        outs[0][...], outs[1][...], outs[2][...] = p, m, v
        if tau is not None:  # optax.incremental_update(new, old, tau)
            outs[3][...] = tau * p + (1.0 - tau) * ins[3][...]

    update(g, w_in, w_out)

    @pl.when(pl.program_id(0) == 0)
    def _bias():
        update(jnp.sum(dy_, axis=0, keepdims=True), b_in, b_out)


def make_layer_update(adam: AdamConst, precision, backend: Backend, tau: float | None = None):
    """`update(x, dy, bc, w_state, b_state) -> (w_state, b_state)`: one layer's Adam step.

    x [B, n_in], dy [B, n_out]; w_state = (W, mu, nu[, target]) [n_in, n_out] each; b_state the
    same for the bias, [1, n_out]; with `tau`, the targets' Polyak update too.
    """
    kernel = functools.partial(_layer_kernel, adam=adam, precision=precision, tau=tau)
    params = backend.params()

    def update(x, dy, bc, w_state, b_state):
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
            **params,
        )(*operands)
        return tuple(outs[:n]), tuple(outs[n:])

    return update
