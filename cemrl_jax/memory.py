"""Device-memory estimate of a run, checked before anything compiles.

The replay buffer dominates (1M transitions of ant: ~0.25 GB per seed); the per-generation
trajectories of the population and the parameters come next. The estimate is deliberately simple
and slightly pessimistic; `check_fits` compares it with what the device says it can hold.
"""

from __future__ import annotations

import jax

from cemrl_jax import replay
from cemrl_jax.config import Config


def _mlp_params(sizes: list[int], layer_norm: bool) -> int:
    total = sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=True))
    if layer_norm:
        total += 2 * sum(sizes[1:-1])
    return total


def estimate_bytes(config: Config, obs_size: int, action_size: int, num_seeds: int = 1) -> int:
    """Bytes of device memory one run needs (times num_seeds when vmapped)."""
    actor = _mlp_params([obs_size, *config.actor_hidden, action_size], config.layer_norm)
    num_critics = 2 if config.twin_critic else 1
    critic = num_critics * _mlp_params(
        [obs_size + action_size, *config.critic_hidden, 1], config.layer_norm
    )
    # CEM mean, var, elite (or the baselines' targets), one per episode of the batch, the
    # learners' Adam (x3).
    actor_copies = 3 + config.spec.play_rows(config) + 3 * config.num_learners
    params = 4 * (actor * actor_copies + critic * (4 + config.num_learners))
    buffer = replay.nbytes(config.buffer_size, obs_size, action_size) if config.uses_critic else 0
    rows = config.spec.play_rows(config)  # the episodes of one generation's physics batch
    trajectories = 4 * rows * config.episode_length * (2 * obs_size + action_size + 3)
    draws = 0
    if config.presample_draws and config.uses_critic:  # a block's indices (and noise) up front
        steps = config.episodes_per_generation * config.episode_length  # train.block_step_bound
        learners = max(config.num_learners, 1)
        draws = 4 * config.batch_size * (learners * steps + steps // learners * (1 + action_size))
    # The buffer insert may hold one extra copy of the buffer; trajectories a few copies.
    per_seed = 2 * buffer + 4 * trajectories + params + draws
    return num_seeds * per_seed


def device_bytes_limit(device: jax.Device | None = None) -> int | None:
    """What the device can hold, or None where it does not say (then host RAM for the CPU)."""
    device = device or jax.devices()[0]
    try:
        stats = device.memory_stats() or {}
    except Exception:  # some backends raise instead of returning None
        stats = {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    if device.platform == "cpu":
        try:
            import psutil

            return int(psutil.virtual_memory().available)
        except ImportError:
            return None
    return None


def check_fits(config: Config, obs_size: int, action_size: int, num_seeds: int = 1) -> int:
    """Raises ValueError if the run cannot fit on the device; returns the estimate in bytes."""
    need = estimate_bytes(config, obs_size, action_size, num_seeds)
    limit = device_bytes_limit()
    if limit is not None and need > limit:
        gib = 2**30
        buffer = replay.nbytes(config.buffer_size, obs_size, action_size) * num_seeds
        raise ValueError(
            f"this run needs about {need / gib:.2f} GiB of device memory but "
            f"{limit / gib:.2f} GiB is available ({jax.devices()[0].device_kind}); the replay "
            f"buffers take {buffer / gib:.2f} GiB: lower buffer_size={config.buffer_size}, "
            f"num_seeds={num_seeds} or pop_size={config.pop_size}"
        )
    return need
