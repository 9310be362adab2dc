"""CEM-RL's critic step as layer kernels: `Config.critic_step_impl="pallas"`.

The maths of `td3.update_critic_with_noise` for the paper's networks (a 2-hidden-layer tanh
actor, 2 hidden leaky-ReLU layers a critic head), then Adam and the Polyak update. Every launch
is spread over the card (`common.forward` / `backward` / `make_layer_update`); the heads of a
layer go in one launch (`jax.vmap` adds a grid axis):

  target    a' = pi(s') through the actor's three layers (+ the clipped noise, clipped to the
            action range, for TD3), its last layer in the launch of every target head's first
            layer on (s', a') (`common.policy_input`), then their second layers;
  forward   every head's g1 = leaky(x V1 + c1), g2 = leaky(g1 V2 + c2), then in one launch
            y = r + discount (1 - done) min_j Q'_j, q_j, dL/dq_j = 2 (q_j - y) / B and
            dL/dz2 = dL/dq v3^T * leaky'(g2) (`_q_kernel`);
  backward  dz1 = dz2 V2^T * leaky'(g1);
  update    one per critic layer, every head in one launch (`common.make_layer_update` with the
            Polyak step): dW = X^T dY, Adam, target <- tau W + (1 - tau) target.

11 kernel launches (XLA's step: 34).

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
from cemrl_jax.kernels.actor_step import pad_actor
from cemrl_jax.kernels.common import Dims, leaky, leaky_slope, pad_to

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


def _column_0(rows: int):
    """[rows, 16]: the real column of a head's padded output layer."""
    return lax.broadcasted_iota(jnp.int32, (rows, OUT), 1) == 0


def _output_q(dot, g2, v3, c3, rows: int, width: int):
    """q [rows] of a head's output layer: g2(k), v3(k) load its last hidden layer's columns k
    and v3's rows k, c3 [1, 16]."""
    q = common.k_sum(dot, g2, v3, width, jnp.zeros((rows, OUT)))
    return jnp.sum(jnp.where(_column_0(rows), q + c3, 0.0), axis=1)


def _q_kernel(g2_next, v3_next, c3_next, reward, done, g2, v3, c3, y_out, q_out, dq_out, dz2_out,
              *, discount: float, batch: int, precision):
    """One head, a block of rows: y = r + discount (1 - done) min_j Q'_j (g2_next: every target
    head's [heads, rows, C2]), q, dL/dq = 2 (q - y) / B (column 0 of [rows, 16]) and
    dL/dz2 = dL/dq v3^T * leaky'(g2)."""
    dot, dot_t = common.dots(precision)
    heads, rows, width = g2_next.shape
    next_q = [_output_q(dot, lambda k, j=j: g2_next[j, :, k], lambda k, j=j: v3_next[j, k, :],
                        c3_next[j], rows, width) for j in range(heads)]
    y = reward[...] + discount * (1.0 - done[...]) * functools.reduce(jnp.minimum, next_q)
    y_out[...] = y
    q = _output_q(dot, lambda k: g2[:, k], lambda k: v3[k, :], c3[...], rows, width)
    q_out[...] = q
    dq = jnp.where(common.batch_mask(batch, rows) & _column_0(rows),
                   2.0 * (q - y)[:, None] / batch, 0.0)
    dq_out[...] = dq

    def back(cols):
        dz2_out[:, cols] = dot_t(dq, v3[cols, :]) * leaky_slope(g2[:, cols])

    common.for_chunks(width, back)


def make_critic_step(dims: Dims, config, *, max_action: float, precision,
                     backend: common.Backend):
    """`step(PaddedCritic, padded actor params, batch, noise) -> (PaddedCritic, loss)`:
    `td3.update_critic_with_noise` for one learner's target actions."""
    p = dims.padded
    adam = common.AdamConst(config.critic_lr)
    layer_update = common.make_layer_update(adam, precision, backend, tau=config.tau)
    layer = functools.partial(common.forward, backend=backend, precision=precision)
    back = functools.partial(common.backward, backend=backend, precision=precision)

    def heads(x, w, b, act, name: str, x_per_head: bool = False):  # every head's layer, a launch
        return jax.vmap(lambda x, w, b: layer(x, w, b, act, name=name),
                        in_axes=(0 if x_per_head else None, 0, 0))(x, w, b)

    per_head = functools.partial(heads, x_per_head=True)  # each head on its own input
    rows = backend.rows_for_batch(p["B"])
    n_rows = p["B"] // rows
    twin = config.twin_critic

    def target_action(u, noise):  # u = tanh(...) of the target actor's output layer
        action = max_action * u
        return jnp.clip(action + noise, -max_action, max_action) if twin else action

    def q_call(g2_next, target, reward, done, g2, v3, c3):  # one head; vmapped below
        kernel = functools.partial(_q_kernel, discount=config.discount, batch=dims.batch,
                                   precision=precision)
        row, row_c2 = common.row_spec(rows), common.row_spec(rows, p["C2"])
        return pl.pallas_call(
            kernel,
            grid=(n_rows,),
            in_specs=[pl.BlockSpec((g2_next.shape[0], rows, p["C2"]), lambda i: (0, i, 0)),
                      common.whole_spec(target["v3"]), common.whole_spec(target["c3"]),
                      row, row, row_c2, common.whole_spec(v3), common.whole_spec(c3)],
            out_specs=[row, row, common.row_spec(rows, OUT), row_c2],
            out_shape=[jax.ShapeDtypeStruct((p["B"],), jnp.float32)] * 2
            + [jax.ShapeDtypeStruct((p["B"], OUT), jnp.float32),
               jax.ShapeDtypeStruct((p["B"], p["C2"]), jnp.float32)],
            name="critic_y_q_dz2",
            **backend.params(),
        )(g2_next, target["v3"], target["c3"], reward, done, g2, v3, c3)

    def update_heads(x, dy, bc, state: PaddedCritic, w: str, b: str, x_per_head: bool):
        def one(x, dy, w_state, b_state):
            return layer_update(x, dy, bc, w_state, b_state, name=f"critic_adam_{w}")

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
        target, online = state.target, state.params
        # y: the target actor's action on s', every target head on (s', a')
        h1 = layer(next_obs, actor["w1"], actor["b1"], jnp.tanh, name="critic_target_h1")
        h2 = layer(h1, actor["w2"], actor["b2"], jnp.tanh, name="critic_target_h2")
        g1_next, _ = jax.vmap(  # every target head's first layer on (s', a'), a' in the launch
            lambda v1, c1: common.policy_input(next_obs, h2, actor["w3"], actor["b3"], v1, c1,
                                               target_action, backend=backend,
                                               precision=precision, tiles=(noise,),
                                               name="critic_target_a_and_g1")
        )(target["v1"], target["c1"])
        g2_next = per_head(g1_next, target["v2"], target["c2"], leaky, name="critic_target_g2")
        # every head's forward pass on (s, a), y, its loss gradient and backward pass
        g1 = heads(x, online["v1"], online["c1"], leaky, name="critic_g1")  # [heads, B, C1]
        g2 = per_head(g1, online["v2"], online["c2"], leaky, name="critic_g2")
        ys, q, dq, dz2 = jax.vmap(q_call, in_axes=(None, None, None, None, 0, 0, 0))(
            g2_next, target, reward, done, g2, online["v3"], online["c3"])
        y = ys[0]  # [B], the same for every head
        dz1 = jax.vmap(lambda dz2, v2, g1: back(dz2, v2, g1, common.leaky_grad,
                                                name="critic_dz1"))(dz2, online["v2"], g1)
        loss = jnp.mean(jnp.square(q[:, : dims.batch] - y[: dims.batch]), axis=-1).sum()
        count = state.count + 1
        bc = common.bias_correction(adam, count)
        new = [dict(t) for t in (state.params, state.mu, state.nu, state.target)]
        for (w, b), (xs, dy, x_per_head) in zip(
            [("v1", "c1"), ("v2", "c2"), ("v3", "c3")],
            [(x, dz1, False), (g1, dz2, True), (g2, dq, True)], strict=True,
        ):
            w_state, b_state = update_heads(xs, dy, bc, state, w, b, x_per_head)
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
