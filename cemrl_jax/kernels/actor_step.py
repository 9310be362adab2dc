"""CEM-RL's actor step as layer kernels: `Config.actor_step_impl="pallas"`.

The maths of `td3.update_actor` for the paper's networks (a 2-hidden-layer tanh actor; critic
head 1, 2 hidden leaky-ReLU layers): L_pi = -mean Q_1(s, pi(s)), then Adam. Every launch is
spread over the card (`common.forward` / `backward` / `make_layer_update`):

  forward   h1 = tanh(s W1 + b1), h2 = tanh(h1 W2 + b2), then u = tanh(h2 W3 + b3) and the
            critic's first layer on (s, max_action u), g1 = leaky(x V1 + c1), in one launch
            (`common.policy_input`), and z2 = g1 V2 + c2 straight into
            dL/dz2 = dL/dq v3^T * leaky'(z2) (dL/dq = -1/B does not depend on q) beside each
            row's terms of q (for the loss);
  backward  dz1 = dz2 V2^T * leaky'(g1), da3 = dz1 V1[action rows]^T * max_action (1 - u^2),
            da2 = da3 W3^T * (1 - h2^2), da1 = da2 W2^T * (1 - h1^2);
  update    one per actor layer: dW = X^T dY and Adam.

11 kernel launches (XLA's step: 24).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cemrl_jax.kernels import common
from cemrl_jax.kernels.common import Dims, leaky, leaky_slope, pad_to
from cemrl_jax.kernels.layouts import pad_actor, pad_critic, unpad_actor


class PaddedActor(NamedTuple):
    """An actor block's state in the padded layout: params, Adam's moments, its step count."""

    params: dict  # {w1, b1, w2, b2, w3, b3}: w [n_in, n_out], b [1, n_out], padded
    mu: dict  # Adam's first moments, the same tree
    nu: dict  # Adam's second moments
    count: jax.Array  # [] int32 steps taken


def init_padded(dims: Dims, actor_params) -> PaddedActor:
    params = pad_actor(dims, actor_params)
    zeros = jax.tree.map(jnp.zeros_like, params)
    return PaddedActor(params, zeros, zeros, jnp.zeros((), jnp.int32))


def critic_head(dims: Dims, critic_params) -> dict:
    """Critic head 1 for an actor block (fixed over it): `layouts.pad_critic`'s layers of the
    first head, with its output layer's real column as a row, v3_row [1, C2]."""
    head = jax.tree.map(lambda x: x[0], pad_critic(dims, critic_params))
    return {**head, "v3_row": head["v3"][:, 0][None]}


def make_actor_step(dims: Dims, *, lr: float, max_action: float, precision,
                    backend: common.Backend):
    """`step(PaddedActor, critic_head(...), obs [B, obs]) -> (PaddedActor, loss)`."""
    p = dims.padded
    adam = common.AdamConst(lr)
    layer_update = common.make_layer_update(adam, precision, backend)
    layer = functools.partial(common.forward, backend=backend, precision=precision)
    back = functools.partial(common.backward, backend=backend, precision=precision)

    def dz2_and_q(z2, v3_col):  # [rows, cols]: dL/dz2, and the tile's terms of q
        real = common.batch_mask(dims.batch, z2.shape[0])  # the tile's rows that are real
        return (jnp.where(real, -v3_col / dims.batch, 0.0) * leaky_slope(z2),
                jnp.where(real, leaky(z2) * v3_col, 0.0))

    def step(state: PaddedActor, head: dict, obs):
        w = state.params
        obs = pad_to(obs, (p["B"], p["O"]))
        h1 = layer(obs, w["w1"], w["b1"], jnp.tanh, name="actor_h1")
        h2 = layer(h1, w["w2"], w["b2"], jnp.tanh, name="actor_h2")
        # u [B, A]: pi(s) / max_action; g1: the critic's first layer on (s, max_action u)
        g1, u = common.policy_input(obs, h2, w["w3"], w["b3"], head["v1"], head["c1"],
                                    lambda u: max_action * u, backend=backend,
                                    precision=precision, name="actor_u_and_critic_g1")
        dz2, q_terms = layer(g1, head["v2"], head["c2"], dz2_and_q, col_rows=(head["v3_row"],),
                             n_out=2, name="actor_critic_dz2")
        dz1 = back(dz2, head["v2"], g1, common.leaky_grad, name="actor_critic_dz1")
        da3 = back(dz1, head["v1"], u, lambda acc, u: max_action * common.tanh_grad(acc, u),
                   first_row=p["O"], name="actor_da3")
        da2 = back(da3, w["w3"], h2, common.tanh_grad, name="actor_da2")
        da1 = back(da2, w["w2"], h1, common.tanh_grad, name="actor_da1")
        count = state.count + 1
        bc = common.bias_correction(adam, count)
        new, mu, nu = common.update_layers(
            (w, state.mu, state.nu),
            [("w1", "b1", obs, da1), ("w2", "b2", h1, da2), ("w3", "b3", h2, da3)],
            lambda w_state, b_state, w_key, x, dy: layer_update(
                x, dy, bc, w_state, b_state, name=f"actor_adam_{w_key}"))
        loss = -(jnp.sum(q_terms) / dims.batch + head["c3"][0, 0])
        return PaddedActor(new, mu, nu, count), loss

    return step


def actor_block_steps(config, actor_params, critic_params):
    """(init, step, finish) of an actor block through the kernels, for
    `gradient_schedule.run_block`: a fresh Adam, steps against the fixed `critic_params`, and
    Flax actor params at the end."""
    dims, kwargs = common.block_setup(config, actor_params)
    step = make_actor_step(dims, lr=config.actor_lr, **kwargs)
    head = critic_head(dims, critic_params)
    return (
        init_padded(dims, actor_params),
        lambda state, batch, _: step(state, head, batch.obs),
        lambda state: unpad_actor(dims, state.params),
    )
