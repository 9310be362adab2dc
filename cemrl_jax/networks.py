"""Actor and critic networks of the reference code (PyTorch defaults reproduced in Flax).

Actor: obs -> [Linear -> (LayerNorm) -> tanh] x len(hidden) -> Linear -> tanh (x max_action).
Critic (each of the twins): concat(obs, act) -> [Linear -> (LayerNorm) -> leaky_relu(0.01)] x
len(hidden) -> Linear -> 1. The twins are one `nn.vmap`ped module, so both run as one batched
matmul and their parameters carry a leading `[num_critics]` axis.

Initialisation is PyTorch's `nn.Linear` default, which the reference relies on: weights and biases
uniform in +-1/sqrt(fan_in). `precision` is that of every matmul (`Config.matmul_precision`): None
is JAX's default (TF32 on recent NVIDIA GPUs), "float32" exact float32.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from cemrl_jax.config import Config


def _uniform_fan_in(fan_in: int):
    bound = 1.0 / jnp.sqrt(float(fan_in))

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def matmul_precision(name: str) -> str | None:
    """`Config.matmul_precision` -> the `precision` of `jnp.matmul` (None: JAX's default)."""
    return None if name == "default" else name


class TorchDense(nn.Module):
    """`nn.Dense` with PyTorch's default `nn.Linear` initialisation."""

    features: int
    precision: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        fan_in = x.shape[-1]
        kernel = self.param("kernel", _uniform_fan_in(fan_in), (fan_in, self.features))
        bias = self.param("bias", _uniform_fan_in(fan_in), (self.features,))
        return jnp.matmul(x, kernel, precision=self.precision) + bias


class MLP(nn.Module):
    hidden: Sequence[int]
    out_size: int
    activation: str  # "tanh" | "relu" | "leaky_relu"
    layer_norm: bool = False
    precision: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = {"tanh": jnp.tanh, "relu": nn.relu, "leaky_relu": lambda h: nn.leaky_relu(h, 0.01)}[
            self.activation
        ]
        for size in self.hidden:
            x = TorchDense(size, self.precision)(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = act(x)
        return TorchDense(self.out_size, self.precision)(x)


class Actor(nn.Module):
    """Deterministic policy pi(s) in [-max_action, max_action]^action_size."""

    action_size: int
    hidden: Sequence[int] = (400, 300)
    activation: str = "tanh"
    layer_norm: bool = False
    max_action: float = 1.0
    precision: str | None = None

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = MLP(self.hidden, self.action_size, self.activation, self.layer_norm,
                self.precision)(obs)
        return self.max_action * jnp.tanh(x)


class Critic(nn.Module):
    """`num_critics` independent Q(s, a) heads; returns `[num_critics, *batch]`."""

    hidden: Sequence[int] = (400, 300)
    num_critics: int = 2
    layer_norm: bool = False
    precision: str | None = None

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )
        q = ensemble(self.hidden, 1, "leaky_relu", self.layer_norm, self.precision)(
            jnp.concatenate([obs, action], axis=-1)
        )
        return q[..., 0]


def make_actor(config: Config, action_size: int) -> Actor:
    return Actor(
        action_size=action_size,
        hidden=config.actor_hidden,
        activation=config.actor_activation,
        layer_norm=config.layer_norm,
        precision=matmul_precision(config.matmul_precision),
    )


def make_critic(config: Config) -> Critic:
    return Critic(
        hidden=config.critic_hidden,
        num_critics=2 if config.twin_critic else 1,
        layer_norm=config.layer_norm,
        precision=matmul_precision(config.matmul_precision),
    )
