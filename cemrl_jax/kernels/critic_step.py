"""CEM-RL's critic step as layer kernels: `Config.critic_step_impl="pallas"`.

The maths of `td3.update_critic_with_noise` for the paper's networks (a 2-hidden-layer tanh
actor, 2 hidden leaky-ReLU layers a critic head), then Adam and the Polyak update. Every launch
is spread over the card (`common.forward` / `backward` / `make_layer_update`); the heads of a
layer go in one launch (`jax.vmap` adds a grid axis):

  target    a' = pi(s') through the actor's three layers (+ the clipped noise, clipped to the
            action range, for TD3), its last layer in the launch of every target head's first
            layer on (s', a') (`common.policy_input`), then their second layers;
  forward   every head's g1 = leaky(x V1 + c1), g2 = leaky(g1 V2 + c2); the second layers'
            launches (target and online) also write each element's term of q, g2 * v3^T, so
            y = r + discount (1 - done) min_j Q'_j, q_j, dL/dq_j = 2 (q_j - y) / B and
            dL/dz2 = dL/dq v3^T * leaky'(g2) are row sums and elementwise terms, left to XLA
            (a kernel would take every row's sums in one program: a chain of ~20 tiles);
  backward  dz1 = dz2 V2^T * leaky'(g1);
  update    one per critic layer, every head in one launch (`common.make_layer_update` with the
            Polyak step): dW = X^T dY, Adam, target <- tau W + (1 - tau) target.

10 kernel launches and XLA's fusions for y, q and the loss gradient (XLA's step: 34 launches).

The padded layout of a critic is `layouts.pad_critic`'s.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from cemrl_jax.kernels import common
from cemrl_jax.kernels.common import Dims, leaky, leaky_slope, pad_to
from cemrl_jax.kernels.layouts import OUT, pad_actor, pad_critic, unpad_critic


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


def make_critic_step(dims: Dims, config, *, max_action: float, precision,
                     backend: common.Backend):
    """`step(PaddedCritic, padded actor params, batch, noise) -> (PaddedCritic, loss)`:
    `td3.update_critic_with_noise` for one learner's target actions."""
    p = dims.padded
    adam = common.AdamConst(config.critic_lr)
    layer_update = common.make_layer_update(adam, precision, backend, tau=config.tau)
    layer = functools.partial(common.forward, backend=backend, precision=precision)
    back = functools.partial(common.backward, backend=backend, precision=precision)

    def heads(x, w, b, act, name: str, x_per_head: bool = False, col_rows=(), n_out=1):
        """Every head's layer in one launch: w, b and `col_rows` [heads, 1, N] per head; x
        shared by the heads, or with `x_per_head` [heads, B, n_in], each head's own."""
        return jax.vmap(lambda x, w, b, *cols: layer(x, w, b, act, col_rows=cols, n_out=n_out,
                                                      name=name),
                        in_axes=(0 if x_per_head else None, 0, 0, *[0] * len(col_rows)))(
            x, w, b, *col_rows)

    per_head = functools.partial(heads, x_per_head=True)  # each head on its own input
    twin = config.twin_critic
    real = jnp.arange(p["B"]) < dims.batch  # [B]: the batch's real rows

    def target_action(u, noise):  # u = tanh(...) of the target actor's output layer
        action = max_action * u
        return jnp.clip(action + noise, -max_action, max_action) if twin else action

    def v3_row(head):  # [heads, 1, C2]: the output layer's real column, as a row
        return head["v3"][:, :, 0][:, None]

    def q_of(terms, head):  # [heads, B]: q from a second layer's terms, g2 * v3^T
        return jnp.sum(terms, axis=-1) + head["c3"][:, :, 0]

    def update_heads(w_state, b_state, w_key: str, x, dy, x_per_head: bool, *, bc):
        """Every head's Adam and Polyak step of one layer in one launch: w_state, b_state its
        weight's and bias's (params, mu, nu, target), each [heads, ...]; bc Adam's bias
        correction."""
        def one(x, dy, w_state, b_state):
            return layer_update(x, dy, bc, w_state, b_state, name=f"critic_adam_{w_key}")

        return jax.vmap(one, in_axes=(0 if x_per_head else None, 0, 0, 0))(
            x, dy, w_state, b_state)

    def target_q(target: dict, actor: dict, next_obs, noise):
        """[heads, B]: every target head's Q'(s', a'), a' the target actor's action on s'."""
        h1 = layer(next_obs, actor["w1"], actor["b1"], jnp.tanh, name="critic_target_h1")
        h2 = layer(h1, actor["w2"], actor["b2"], jnp.tanh, name="critic_target_h2")
        # every target head's first layer on (s', a') [heads, B, C1], a' (unused) in the launch
        g1_next, _ = jax.vmap(
            lambda v1, c1: common.policy_input(next_obs, h2, actor["w3"], actor["b3"], v1, c1,
                                               target_action, backend=backend,
                                               precision=precision, tiles=(noise,),
                                               name="critic_target_a_and_g1")
        )(target["v1"], target["c1"])
        next_terms = per_head(g1_next, target["v2"], target["c2"],
                              lambda z, v3: leaky(z) * v3, col_rows=(v3_row(target),),
                              name="critic_target_g2")  # [heads, B, C2]
        return q_of(next_terms, target)

    def step(state: PaddedCritic, actor: dict, batch, noise):
        obs = pad_to(batch.obs, (p["B"], p["O"]))
        next_obs = pad_to(batch.next_obs, (p["B"], p["O"]))
        action = pad_to(batch.action, (p["B"], p["A"]))
        x = pad_to(jnp.concatenate([obs, action], axis=1), (p["B"], p["X"]))
        noise = jnp.zeros_like(action) if noise is None else pad_to(noise, (p["B"], p["A"]))
        reward, done = pad_to(batch.reward, (p["B"],)), pad_to(batch.done, (p["B"],))
        online = state.params
        next_q = target_q(state.target, actor, next_obs, noise)  # [heads, B]
        # every head's forward pass on (s, a), y, its loss gradient and backward pass
        g1 = heads(x, online["v1"], online["c1"], leaky, name="critic_g1")  # [heads, B, C1]
        g2, terms = per_head(g1, online["v2"], online["c2"],
                             lambda z, v3: (leaky(z), leaky(z) * v3),
                             col_rows=(v3_row(online),), n_out=2, name="critic_g2")
        y = reward + config.discount * (1.0 - done) * jnp.min(next_q, axis=0)  # [B]
        q = q_of(terms, online)  # [heads, B]
        dq = jnp.where(real, 2.0 * (q - y) / dims.batch, 0.0)  # [heads, B]
        dz2 = dq[..., None] * v3_row(online) * leaky_slope(g2)  # [heads, B, C2]
        dq_col = pad_to(dq[..., None], (*dq.shape, OUT))  # [heads, B, 16]: dq in column 0
        dz1 = jax.vmap(lambda dz2, v2, g1: back(dz2, v2, g1, common.leaky_grad,
                                                name="critic_dz1"))(dz2, online["v2"], g1)
        loss = jnp.mean(jnp.square(q[:, : dims.batch] - y[: dims.batch]), axis=-1).sum()
        count = state.count + 1
        bc = common.bias_correction(adam, count)
        params, mu, nu, target = common.update_layers(
            (state.params, state.mu, state.nu, state.target),
            [("v1", "c1", x, dz1, False), ("v2", "c2", g1, dz2, True),
             ("v3", "c3", g2, dq_col, True)],
            functools.partial(update_heads, bc=bc))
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
