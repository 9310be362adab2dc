"""What a run shows while it trains, and the logging it shows it through.

`announce` is a run's first line (algorithm, task, seeds, device, memory). `Progress` is a tqdm bar
on a terminal, elsewhere a status line every 30 s, with an ETA measured on learning generations
only. `nonfinite_report` is the error of a generation that produced NaN/inf.
`setup_logging` sends the `experiments` logger's lines to stderr unless the caller configured
logging already; `quiet_libraries` keeps orbax's, JAX's and MJX's chatter out of them.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import shutil
import sys
import time

import jax

from cemrl_jax import guards
from cemrl_jax.envs import TOY_ENVS
from experiments.interrupt import fmt_duration

log = logging.getLogger("experiments")


class Progress:
    """tqdm bar on a terminal; elsewhere a status line at most every `every_s` seconds.

    Steps are counted env steps of the slowest seed (the run ends when it reaches the budget);
    with several seeds the throughput of all of them together is shown as well.
    """

    def __init__(
        self,
        total: int,
        steps,
        enabled: bool,
        every_s: float = 30.0,
        start_steps: int | None = None,
    ):
        """`steps`: [num_seeds] counted steps so far; `start_steps`: learning (gradient steps)
        starts once the counted steps exceed it, None if the algorithm never learns from them.

        The ETA is estimated from learning generations only: the earlier ones are far cheaper.
        """
        self.total, self.enabled, self.every_s = total, enabled, every_s
        self.start_steps = start_steps
        self.num_seeds = len(steps)
        initial = int(min(steps))
        self._bar = None
        self._start, self._start_steps, self._start_all = time.monotonic(), initial, sum(steps)
        self._last_line, self._last_generation = -math.inf, None
        # time, slowest and fastest seed's steps at the previous update
        self._previous = (self._start, initial, int(max(steps)))
        learning = start_steps is None or int(max(steps)) > start_steps
        self._learning_from = self._previous[:2] if learning else None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            size = shutil.get_terminal_size((0, 0))
            known = size.columns > 0 and size.lines > 0  # some ptys report no size: tqdm hides
            self._bar = tqdm(
                total=total,
                initial=initial,
                unit="step",
                unit_scale=True,
                smoothing=0.05,
                dynamic_ncols=known,
                ncols=None if known else 100,
                nrows=None if known else 20,
                desc="training",
                bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}, {rate_fmt}{postfix}]",
            )

    def redirect_logging(self):
        if self._bar is None:
            return contextlib.nullcontext()
        from tqdm.contrib.logging import logging_redirect_tqdm

        return logging_redirect_tqdm()

    def eta(self, steps: int, now: float) -> str:
        """Time left at the rate of the learning generations so far."""
        if self._learning_from is None:
            return f"ETA known once learning starts (after {self.start_steps:,} steps)"
        t0, s0 = self._learning_from
        if now <= t0 or steps <= s0:
            return "ETA ?"
        return f"ETA {fmt_duration(max(self.total - steps, 0) * (now - t0) / (steps - s0))}"

    def update(self, steps, generation: int, ret: float, force=False):
        """`steps`: [num_seeds] counted steps; `ret`: the latest mean-actor return."""
        now = time.monotonic()
        most = int(max(steps))
        steps, all_steps = int(min(steps)), int(sum(steps))
        if self._learning_from is None and self._previous[2] > self.start_steps:
            self._learning_from = self._previous[:2]  # the generation just measured learnt
        self._previous = (now, steps, most)
        all_rate = (all_steps - self._start_all) / max(now - self._start, 1e-9)
        seeds = f" | {self.num_seeds} seeds: {all_rate:,.0f} steps/s" if self.num_seeds > 1 else ""
        if self._bar is not None:
            self._bar.update(max(0, min(steps, self.total) - self._bar.n))
            self._bar.set_postfix_str(
                f"gen {generation} | return {ret:.4g}{seeds} | {self.eta(steps, now)}"
            )
            return
        if not self.enabled or (not force and now - self._last_line < self.every_s):
            return
        if force and generation == self._last_generation:
            return  # the last line said it already
        self._last_line, self._last_generation = now, generation
        rate = (steps - self._start_steps) / max(now - self._start, 1e-9)
        log.info(
            f"gen {generation} | {steps:,}/{self.total:,} steps ({100 * steps / self.total:.1f}%)"
            f" | {rate:,.0f} steps/s{seeds} | return {ret:.4g} | {self.eta(steps, now)}"
        )

    def close(self):
        if self._bar is not None:
            self._bar.close()


def announce(config, trainer, seeds: list[int], need: int, run_dir, deterministic: bool) -> None:
    """The run's first lines: what trains where, and a warning if no GPU is there."""
    device = jax.devices()[0]
    if device.platform != "gpu" and config.env not in TOY_ENVS:
        log.warning(
            f"warning: no GPU found, training on {device.platform} ({device.device_kind}); "
            "this will be slow (the README shows a short run)"
        )
    seed_text = f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {seeds[0]}..{seeds[-1]}"
    env = trainer.env
    log.info(
        f"{config.algo} on {config.env} ({env.backend}, obs {trainer.obs_size}, action "
        f"{env.action_size}) | {seed_text} | {config.total_steps:,} steps | "
        f"{device.device_kind} | ~{need / 2**30:.2f} GiB | {run_dir}"
    )
    if deterministic:
        log.info(f"deterministic: XLA_FLAGS={os.environ.get('XLA_FLAGS', '')}")


def nonfinite_report(
    bad: dict, config, multi_seed: bool, last_checkpoint: int | None, directory
) -> list[str]:
    """The error lines for `bad`, the first metrics row whose `nonfinite` flags are set, naming
    the checkpoint that is left in `directory` (the state of this generation is not saved)."""
    if last_checkpoint is not None:
        kept = f"the last good checkpoint is generation {last_checkpoint} in {directory}"
    else:
        kept = "no checkpoint was written before it"
    where = f"generation {int(bad['generation'])}"
    if multi_seed:
        where += f" (seed {bad['seed']})"
    mask = int(bad["nonfinite"])
    names = list(guards.describe(mask)) or [f"bitmask {mask:#x}"]
    lines = []
    if "physics_overflow" in names:  # a full buffer of MuJoCo Warp, not a NaN
        names.remove("physics_overflow")
        lines.append(
            f"error: MuJoCo Warp ran out of contact or constraint slots at {where} "
            f"(warp_worlds={config.warp_worlds}, warp_contacts_per_world="
            f"{config.warp_contacts_per_world}): raise warp_contacts_per_world. "
            f"Stopped without saving this state; {kept}"
        )
    if names:
        lines.append(
            f"error: non-finite values at {where}: {', '.join(names)}. "
            f"Stopped without saving this state; {kept}"
        )
    return lines


class _LibraryNoise(logging.Filter):
    """Drops MJX's "Using JAX default device" (logged on the root logger, once per model), and
    orbax's tracebacks of a failed background write (the runner reports the error itself)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.name == "root" and f"{os.sep}mujoco{os.sep}" in record.pathname:
            return record.levelno >= logging.WARNING
        if record.name == "absl" and record.exc_info and record.levelno >= logging.ERROR:
            return not isinstance(record.exc_info[1], OSError)
        return True


_NOISE_FILTER = _LibraryNoise()


def quiet_libraries() -> None:
    """Orbax and MJX (through absl) and JAX log their every step at INFO: keep warnings only;
    drop MJX's device notice and Brax's notice that its own pipelines are unmaintained (we
    default to MJX). Idempotent; call it again after logging is configured."""
    import warnings

    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.WARNING)
    for name in ("absl", "jax", "orbax"):
        logging.getLogger(name).setLevel(logging.WARNING)
    for logger in (logging.getLogger(), logging.getLogger("absl")):
        if _NOISE_FILTER not in logger.filters:
            logger.addFilter(_NOISE_FILTER)
    warnings.filterwarnings("ignore", message="Brax System, piplines and environments")


def setup_logging() -> None:
    """Lines of the `experiments` logger on stderr (unless logging is configured), libraries
    quiet."""
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(message)s")
    quiet_libraries()
