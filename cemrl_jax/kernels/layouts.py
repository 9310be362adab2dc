"""The padded layouts of the hand-written steps: Flax params <-> padded trees, and back.

Sizes are `common.Dims.padded`'s. Zero padding stays zero through every step (its gradients are
zero), so unpadding takes back the real rows and columns.

An actor: {w1, b1, w2, b2, w3, b3}, w_i [n_in, n_out] and b_i [1, n_out], padded to O, H1, H2, A.

A critic keeps every head's layers with a leading [num_critics] axis: v1 [X, C1] (obs rows
[0, O), action rows [O, O + A) of the padded sizes), c1 [1, C1], v2 [C1, C2], c2 [1, C2], and
the output layer as a column v3 [C2, OUT], c3 [1, OUT] (column 0 is real: Triton's dots need 16
columns).
"""

from __future__ import annotations

import jax.numpy as jnp

from cemrl_jax.kernels.common import Dims, dense, pad_to

OUT = 16  # the padded width of a critic head's output layer


def pad_actor(dims: Dims, actor_params) -> dict:
    """Flax actor params -> {w1, b1, w2, b2, w3, b3}, zero-padded."""
    p = dims.padded
    shapes = [(p["O"], p["H1"]), (p["H1"], p["H2"]), (p["H2"], p["A"])]
    out = {}
    for i, shape in enumerate(shapes):
        layer = dense(actor_params, "MLP_0", i)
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


def pad_critic(dims: Dims, critic_params) -> dict:
    """Flax (vmapped) critic params -> {v1, c1, v2, c2, v3, c3}, each [num_critics, ...]."""
    p, o, a = dims.padded, dims.obs, dims.action
    l0, l1, l2 = (dense(critic_params, "VmapMLP_0", i) for i in range(3))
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
