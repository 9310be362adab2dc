"""The training loop behind `python -m experiments.run`, usable without Hydra.

A thin Python loop drives one jitted call per generation (or per `chunk` generations, a
`lax.scan`) with the state donated, and in between it logs (metrics.csv, TensorBoard, W&B), shows
progress, checkpoints the whole state (orbax), stops on a non-finite generation, and turns Ctrl-C
or SIGTERM into a checkpoint and a clean exit. Seeds are vmapped over a leading axis of the state;
a seed that has reached `config.total_steps` is frozen (its state is kept as it is) while the
others finish, so every seed ends at its own crossing generation, as in `make_train`.

`run(config, options, run_dir, resume=...)` returns the process exit status (see EXIT_*).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import logging
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import yaml

import cemrl_jax
from cemrl_jax import core, distributed, guards
from cemrl_jax.checkpoint import Checkpointer, save_policy
from cemrl_jax.config import Config
from cemrl_jax.core import final_evaluation
from cemrl_jax.envs import TOY_ENVS, with_warp_worlds
from cemrl_jax.logger import MetricsLogger, order_columns
from cemrl_jax.memory import check_fits
from cemrl_jax.train import make_trainer
from experiments import rundir
from experiments.checks import check_useful
from experiments.compiling import compile_notice
from experiments.interrupt import GenerationClock, StopRequest, fmt_duration
from experiments.resume import check_fixed_keys, restore_newest_intact

log = logging.getLogger("experiments")

EXIT_OK = 0
EXIT_USAGE = 2  # a bad option or config: nothing ran
EXIT_NONFINITE = 3  # a generation produced NaN/inf: stopped, the bad state was not saved
# Interrupted by a signal: 128 + its number (130 for Ctrl-C, 143 for SIGTERM), after a checkpoint.

CONFIG_FILE = "config.yaml"
DEFAULT_COMPILE_CACHE = "~/.cache/cemrl_jax/xla"
RETIRE_REMAINING = 0.1  # finished seeds leave the batch while another has > 10% of its steps to go


@dataclass(frozen=True)
class RunOptions:
    """How a run is driven (not what it computes: that is `cemrl_jax.Config`)."""

    seed: int = 0  # first seed; seeds are seed, seed+1, ..., each key = jax.random.key(seed_i)
    num_seeds: int = 1  # seeds trained at once, vmapped in one program
    chunk: int = 1  # generations per jitted call (a lax.scan); logs/checkpoints between calls
    checkpoint_every: int = 10  # generations between checkpoints (0: only at the end)
    keep_checkpoints: int = 3  # the last k checkpoints are kept
    async_checkpoint: bool = True  # write checkpoints in a background thread
    progress: bool = True  # a progress bar on a terminal, else a status line every 30 s
    tensorboard: bool = True  # TensorBoard event files under <run dir>/tb
    wandb: bool = False  # log to Weights & Biases too (needs `pip install wandb`)
    wandb_project: str = "cemrl_jax"  # the W&B project (wandb=true)
    wandb_entity: str | None = None  # the W&B entity (user or team); null: W&B's default
    deterministic: bool = False  # --xla_gpu_deterministic_ops=true (set before JAX starts)
    compile_cache: str | None = DEFAULT_COMPILE_CACHE  # JAX's persistent compilation cache
    retire_seeds: bool = True  # a finished seed leaves the vmapped batch (Runner._retire_finished)
    # devices the seeds are sharded over (cemrl_jax.distributed): a count that divides num_seeds,
    # or auto (0): every device when num_seeds divides evenly over them, else one
    devices: int | str = "auto"

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            kinds = [k for k in str(field.type).split(" | ") if k != "None"]
            kind = " or ".join(kinds)
            expected = tuple({"int": int, "bool": bool, "str": str}[k] for k in kinds)
            if value is None and "None" in str(field.type):
                continue
            wrong_bool = bool not in expected and isinstance(value, bool)
            if not isinstance(value, expected) or wrong_bool:
                raise ValueError(
                    f"{field.name}={value!r} must be of type {kind}, got {type(value).__name__}"
                )
        for name in ("num_seeds", "chunk", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.seed < 0:
            raise ValueError(f"seed={self.seed} must be >= 0")
        if self.checkpoint_every < 0:
            raise ValueError(f"checkpoint_every={self.checkpoint_every} must be >= 0")
        if self.devices != distributed.AUTO and (isinstance(self.devices, str) or self.devices < 0):
            raise ValueError(f"devices={self.devices!r} must be a count >= 1, or auto (or 0)")

    @property
    def seeds(self) -> list[int]:
        return list(range(self.seed, self.seed + self.num_seeds))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def last_complete_checkpoint(directory: str | os.PathLike) -> int | None:
    """The newest generation whose checkpoint orbax has finished (renamed from its temporary
    name): a plain directory listing, safe to call at any moment."""
    try:
        names = os.listdir(directory)
    except OSError:
        return None
    done = [int(n) for n in names if n.isdigit() and os.path.isdir(os.path.join(directory, n))]
    return max(done) if done else None


def config_to_yaml_dict(config: Config) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in config.to_dict().items()}


def write_run_config(run_dir: Path, config: Config, options: RunOptions) -> None:
    """`<run dir>/config.yaml`: the resolved Config and runner options (read by resume, plot,
    evaluate)."""
    text = yaml.safe_dump(
        {"config": config_to_yaml_dict(config), "runner": options.to_dict()}, sort_keys=False
    )
    tmp = run_dir / f".{CONFIG_FILE}.tmp"
    tmp.write_text(text)
    os.replace(tmp, run_dir / CONFIG_FILE)


def read_run_config(run_dir: str | os.PathLike) -> dict[str, Any]:
    """`{"config": {...}, "runner": {...}}` of a run directory; ValueError if there is none."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        raise ValueError(f"{run_dir} is not a run directory ({CONFIG_FILE} is missing)")
    return yaml.safe_load(path.read_text())


# --- the jitted unit ----------------------------------------------------------------------------


def make_driver(options: RunOptions, trainer, mesh=None):
    """`(state, budget) -> (state, metrics, final, progress)` over a leading seed axis, `chunk`
    generations per call, the state donated; with a `mesh` (`distributed.seed_mesh`), the seed
    axis of the state and of every output is sharded over its devices.

    budget: [] int32, config.total_steps, an argument rather than a constant so that resuming
    with a larger budget reuses the compiled program. metrics: every leaf `[num_seeds, chunk]`,
    with `active` (a real generation: the seed had not reached the budget before it); final: the
    final evaluation's row of a seed that reached the budget in this call (`train.
    final_evaluation`, as in `make_train`), every leaf `[num_seeds, 1]`, `active` where it is
    one (the evaluation runs only in a call where some seed got there); progress: `total_steps`
    and `generation` after the call, `[num_seeds]`.
    """
    guard = options.num_seeds > 1 or options.chunk > 1

    def one_generation(state, budget):
        if not guard:  # the loop never calls past the budget, so nothing to freeze
            active = core.within_budget(state, budget)
            new_state, metrics = trainer.step(state)
        else:  # a finished seed keeps its state
            new_state, metrics, active = core.step_within_budget(trainer.step, state, budget)
        counters = {"generation": new_state.generation, "env_steps": new_state.total_steps}
        final_eval = jnp.bool_(False)
        return new_state, {**counters, **metrics, "final_eval": final_eval, "active": active}

    def drive(state, budget):
        if options.chunk == 1:
            state, metrics = one_generation(state, budget)
            metrics = jax.tree.map(lambda x: x[None], metrics)
        else:
            state, metrics = jax.lax.scan(
                lambda s, _: one_generation(s, budget), state, length=options.chunk
            )  # every leaf [chunk]
        progress = {"total_steps": state.total_steps, "generation": state.generation}
        return state, metrics, progress

    def evaluate(state):  # one seed
        row_shapes = jax.eval_shape(trainer.step, state)[1]
        counters = ("generation", "env_steps")
        shapes = {**{k: jax.ShapeDtypeStruct((), jnp.int32) for k in counters}, **row_shapes}
        return final_evaluation(trainer, state, shapes)

    def drive_all(state, budget):
        before = state.total_steps
        state, metrics, progress = jax.vmap(drive, in_axes=(0, None))(state, budget)
        crossed = (before < budget) & (state.total_steps >= budget)  # [num_seeds]
        if trainer.final_eval is None:
            return state, metrics, {"active": jnp.zeros_like(crossed)[:, None]}, progress
        batched = jax.vmap(evaluate)
        shapes = jax.eval_shape(batched, state)

        def skip(state):
            return state, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes[1])

        # An unbatched predicate: a real branch, taken only in the call where a seed crossed.
        evaluated, final = jax.lax.cond(crossed.any(), batched, skip, state)

        def keep_crossed(new, old):
            return jnp.where(crossed.reshape(crossed.shape + (1,) * (new.ndim - 1)), new, old)

        state = jax.tree.map(keep_crossed, evaluated, state)
        final = {k: v[:, None] for k, v in {**final, "active": crossed}.items()}
        return state, metrics, final, progress

    if mesh is None:
        return jax.jit(drive_all, donate_argnums=0)
    return distributed.jit_over_seeds(drive_all, mesh, num_replicated=1, donate_argnums=0)


# --- signals, progress --------------------------------------------------------------------------


_fmt_duration = fmt_duration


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
        return f"ETA {_fmt_duration(max(self.total - steps, 0) * (now - t0) / (steps - s0))}"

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


# --- the run -------------------------------------------------------------------------------------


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


def _describe_nonfinite(mask: int) -> list[str]:
    return list(guards.describe(mask)) or [f"bitmask {mask:#x}"]


def config_changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """`"key old -> new"` for every key of `new` that `old` holds with another value."""

    def norm(v):
        return list(v) if isinstance(v, tuple | list) else v

    return [
        f"{k} {norm(old[k])!r} -> {norm(v)!r}"
        for k, v in new.items()
        if k in old and norm(old[k]) != norm(v)
    ]


def run(
    config: Config, options: RunOptions, run_dir: str | os.PathLike, resume: bool = False
) -> int:
    """Trains `config` under `options`, writing everything into `run_dir`; returns the exit status.

    Raises ValueError before anything compiles for a run that cannot start: a config that does not
    fit the device, a run directory that already holds a run, or (resume) a checkpoint that does
    not fit the config.
    """
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(message)s")
    quiet_libraries()
    runner = Runner(config, options, Path(run_dir), resume)
    return runner.run_and_close()


class Runner:
    """One run: the checks and the restore happen in `__init__`, compiling and training in `run`."""

    def __init__(self, config: Config, options: RunOptions, run_dir: Path, resume: bool):
        self.lock = rundir.acquire(run_dir)  # before anything reads or writes the directory
        try:
            self._setup(config, options, run_dir, resume)
        except BaseException:
            self.lock.release()
            raise

    def _setup(self, config: Config, options: RunOptions, run_dir: Path, resume: bool):
        self.config, self.options, self.run_dir, self.resume = config, options, run_dir, resume
        check_useful(config)
        self.seeds = options.seeds
        if options.compile_cache:
            cache = os.path.expanduser(options.compile_cache)
            jax.config.update("jax_compilation_cache_dir", cache)
        if options.wandb and importlib.util.find_spec("wandb") is None:
            raise ValueError("wandb=true needs the wandb package: pip install wandb")
        if config.total_steps >= 2**31:
            raise ValueError(f"total_steps={config.total_steps} must be < 2**31 (int32 counters)")
        # Builds the environment and checks one seed fits; MuJoCo Warp's shared buffers are sized
        # for every seed's worlds (config.yaml keeps warp_worlds=0, automatic).
        self.trainer = make_trainer(with_warp_worlds(config, options.num_seeds))
        self.env = self.trainer.env
        self.obs_size = self.trainer.obs_size
        # The seeds' devices (ValueError before compiling if the count breaks the rule).
        self.num_devices, note = distributed.choose_devices(options.devices, options.num_seeds)
        if note:
            log.info(note)
        per_device = options.num_seeds // self.num_devices
        self.need = check_fits(config, self.obs_size, self.env.action_size, per_device)
        self._announce()
        self.keys = jax.vmap(jax.random.key)(jnp.asarray(self.seeds, dtype=jnp.uint32))
        self.init = jax.jit(jax.vmap(self.trainer.init))
        with rundir.doing("open the checkpoints folder", run_dir / "checkpoints"):
            self.checkpointer = Checkpointer(
                run_dir / "checkpoints", options.keep_checkpoints, options.async_checkpoint
            )
        self.logger: MetricsLogger | None = None
        self.history: list[dict[str, Any]] = []  # every row logged so far (checkpointed with it)
        self.columns: list[str] = []
        self.generation = 0  # generations run by the loop (the slowest seed may have fewer)
        self.total_steps = np.zeros(len(self.seeds), np.int64)  # [num_seeds] counted steps
        self.returns = {seed: math.nan for seed in self.seeds}  # the latest mean-actor returns
        self.wall_before = 0.0  # wall-clock of earlier sessions of a resumed run
        self.started = time.monotonic()
        self.last_checkpoint: int | None = None
        self.clock = GenerationClock()  # measured generation times (for a Ctrl-C's message)
        self.state = None  # the seeds in `active`, stacked on a leading axis
        self.active = list(range(len(self.seeds)))  # indices into seeds of the rows of state
        self.retired: dict[int, Any] = {}  # index into seeds -> the state of a finished seed
        try:
            latest = self.checkpointer.latest()
            if resume:
                self._restore(latest)
            elif latest is not None:
                raise ValueError(
                    f"{run_dir} already holds a run; continue it with resume={run_dir}, "
                    "or choose another directory"
                )
        except BaseException:
            self.checkpointer.close()
            raise

    # --- setup ---------------------------------------------------------------------------------

    def _restore(self, latest: int | None) -> None:
        if latest is None:
            raise ValueError(
                f"resume={self.run_dir}: no complete checkpoint in {self.checkpointer.directory}"
            )

        def check_meta(saved):
            check_fixed_keys(saved["config"], self.config.to_dict())
            if saved["seeds"] != self.seeds:
                raise ValueError(
                    f"cannot resume: the run trains seeds {saved['seeds']}, not {self.seeds}"
                )

        def changes_from(saved):
            return config_changes(saved["config"], self.config.to_dict())

        abstract = jax.eval_shape(self.init, self.keys)
        if self.num_devices > 1:  # restored straight onto this run's devices, whatever saved it
            abstract = distributed.sharded_shapes(abstract, distributed.seed_mesh(self.num_devices))
        restored = restore_newest_intact(self.checkpointer, abstract, check_meta, changes_from)
        saved = restored.meta
        changes = changes_from(saved)
        self.state = restored.state
        self.columns = list(saved["columns"])
        arrays = restored.arrays
        num_rows = len(arrays[self.columns[0]]) if self.columns else 0
        self.history = [{c: arrays[c][i] for c in self.columns} for i in range(num_rows)]
        for row in self.history:
            self.returns[int(row["seed"])] = float(row.get("eval_return", math.nan))
        self.generation = self.last_checkpoint = restored.generation
        self.total_steps = np.asarray(saved["total_steps"], np.int64)
        self.wall_before = float(saved["wall_time"])
        log.info(
            f"resuming {self.run_dir} at generation {restored.generation} "
            f"({int(self.total_steps.min()):,} steps)"
            + (f"; changed: {', '.join(changes)}" if changes else "")
        )

    def _announce(self) -> None:
        config, env, seeds = self.config, self.env, self.seeds
        device = jax.devices()[0]
        if device.platform != "gpu" and config.env not in TOY_ENVS:
            log.warning(
                f"warning: no GPU found, training on {device.platform} ({device.device_kind}); "
                "this will be slow (the README shows a short run)"
            )
        seed_text = f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {seeds[0]}..{seeds[-1]}"
        log.info(
            f"{config.algo} on {config.env} ({env.backend}, obs {self.obs_size}, action "
            f"{env.action_size}) | {seed_text} | {config.total_steps:,} steps | "
            f"{device.device_kind} | ~{self.need / 2**30:.2f} GiB | {self.run_dir}"
        )
        if self.options.deterministic:
            log.info(f"deterministic: XLA_FLAGS={os.environ.get('XLA_FLAGS', '')}")

    def _compile(self):
        start = time.monotonic()
        with compile_notice("compiling the training step", self.options.compile_cache) as notice:
            if self.state is None:
                self.state = self.init(self.keys)
            init_time = time.monotonic() - start
            self._retire_finished()  # a resumed run whose fast seeds are done compiles for the rest
            step = self._lower()
        step_time = time.monotonic() - start - init_time
        chunk = self.options.chunk
        parts = ([f"init {init_time:.1f} s"] if not self.resume else []) + [
            f"{chunk} generation{'s' if chunk > 1 else ''} {step_time:.1f} s"
        ]
        log.info(f"compiled in {init_time + step_time:.1f} s ({', '.join(parts)}){notice.cache}")
        return step

    def _lower(self):
        mesh = self._seed_mesh()
        driver = make_driver(self.options, self.trainer, mesh)
        self.budget = jnp.asarray(self.config.total_steps, jnp.int32)
        if mesh is not None:
            self.state = distributed.shard_seeds(self.state, mesh)
            self.budget = jax.device_put(self.budget, distributed.replicated(mesh))
        return driver.lower(self.state, self.budget).compile()

    def _seed_mesh(self):
        """The mesh the seeds in `active` are sharded over (None: one device): `num_devices`, or
        once seeds have retired, the most of them that the remaining seeds divide evenly."""
        count = distributed.fallback_devices(self.num_devices, len(self.active))
        if count != self.num_devices:
            log.info(f"{len(self.active)} seeds left: sharded over {count} of the devices")
        return None if count == 1 else distributed.seed_mesh(count)

    def _retire_finished(self) -> bool:
        """Takes the seeds that reached total_steps out of the vmapped batch; True if it did.

        Under vmap a finished seed's generation still runs (its result is then discarded), and a
        generation lasts as long as its slowest seed's: TD3's seeds, whose episodes differ in
        length, drift apart by tens of thousands of steps, and the last one would go on paying for
        the others' episodes and updates. Retiring costs one compilation for the smaller batch, so
        it happens only while a remaining seed has more than RETIRE_REMAINING of total_steps to
        go. A retired seed's state waits, unchanged, for the checkpoints (`_full_state`).
        """
        total = self.config.total_steps
        finished = [i for i in self.active if self.total_steps[i] >= total]
        running = [i for i in self.active if self.total_steps[i] < total]
        behind = total - min((self.total_steps[i] for i in running), default=total)
        if not (self.options.retire_seeds and finished and behind > RETIRE_REMAINING * total):
            return False
        for i in finished:
            row = self.active.index(i)
            self.retired[i] = self._one_seed(row)
        rows = np.array([self.active.index(i) for i in running])
        self.state = jax.tree.map(lambda x: x[rows], self.state)
        self.active = running

        def names(indices):
            seeds = ", ".join(str(self.seeds[i]) for i in indices)
            return f"seed{'s' if len(indices) > 1 else ''} {seeds}"

        log.info(
            f"{names(finished)} reached {total:,} steps: compiling for {names(running)} alone "
            f"({int(behind):,} steps to go)"
        )
        return True

    def _one_seed(self, row: int):
        """Row `row` of the state, on the first device (seeds sharded over several devices are
        gathered there to be stacked)."""
        one = jax.tree.map(lambda x: x[row], self.state)
        return one if self.num_devices == 1 else jax.device_put(one, jax.devices()[0])

    def _full_state(self):
        """The state of every seed, in the order of `seeds` (retired ones included)."""
        if not self.retired:
            return self.state
        by_index = dict(self.retired)
        for row, i in enumerate(self.active):
            by_index[i] = self._one_seed(row)
        return jax.tree.map(lambda *xs: jnp.stack(xs), *(by_index[i] for i in sorted(by_index)))

    # --- the loop ------------------------------------------------------------------------------

    @property
    def wall_time(self) -> float:
        return self.wall_before + time.monotonic() - self.started

    @property
    def done(self) -> bool:
        return bool((self.total_steps >= self.config.total_steps).all())

    def run_and_close(self) -> int:
        """`run`, then `close`; a file-system failure is one line and EXIT_IO."""
        try:
            status = self.run()
        except (rundir.FileSystemError, OSError) as e:
            if not isinstance(e, rundir.FileSystemError):
                e = rundir.FileSystemError("write into the run directory", self.run_dir, e)
            log.error(f"error: {e}; {self.intact_checkpoints()}")
            with contextlib.suppress(Exception):  # orbax re-raises the failed write: reported
                self.close()
            return rundir.EXIT_IO
        self.close()
        return status

    def intact_checkpoints(self) -> str:
        """Which checkpoints are complete on disk (a signal handler may call this)."""
        complete = last_complete_checkpoint(self.checkpointer.directory)
        if complete is None:
            return "no checkpoint was completed"
        where = self.checkpointer.directory
        return f"the last complete checkpoint is generation {complete} in {where}"

    def run(self) -> int:
        with rundir.doing("write", self.run_dir / CONFIG_FILE):
            write_run_config(self.run_dir, self.config, self.options)
        if self.done:  # a resumed run that had finished: nothing to compile
            self._save_policy()
            log.info(
                f"{self.run_dir} is complete ({int(self.total_steps.min()):,} steps); "
                "pass total_steps=<more> to train further"
            )
            return EXIT_OK
        step = self._compile()
        if not self.columns:  # a fresh run: the metrics' names, from the compiled outputs
            names = list(step.out_info[1]) if hasattr(step, "out_info") else []
            names = [n for n in names if n != "active"]
            self.columns = order_columns(["seed", "wall_time", *names]) if names else []
        if self.columns:
            self.logger = self._make_logger()
        self.started = time.monotonic()
        progress = Progress(
            self.config.total_steps,
            self.total_steps.tolist(),
            self.options.progress,
            start_steps=self.config.start_steps if self.config.uses_critic else None,
        )
        stop = StopRequest(self.clock, self.intact_checkpoints)
        try:
            with stop, progress.redirect_logging():
                status = self._loop(step, stop, progress)
        finally:
            progress.close()
        return status

    def _loop(self, step, stop: StopRequest, progress: Progress) -> int:
        while not self.done and stop.signum is None:
            learning = self.config.uses_critic and (
                int(self.total_steps.max()) > self.config.start_steps
            )
            self.clock.start(learning)
            self.state, metrics, final, prog = step(self.state, self.budget)
            metrics, final, prog = jax.device_get((metrics, final, prog))  # [len(active), chunk]
            self.clock.stop()
            rows = self._rows(metrics) + self._rows(final)  # final: after the seed's last row
            if self.logger is None:
                self.columns = order_columns(list(rows[0]))
                self.logger = self._make_logger()
            with rundir.doing("append to", self.run_dir / "metrics.csv"):
                self.logger.log(rows)
            self.total_steps[self.active] = prog["total_steps"]
            self.generation = int(prog["generation"].max())  # an active seed ran every call
            bad = next((r for r in rows if int(r.get("nonfinite", 0)) != 0), None)
            if bad is not None:
                self._report_nonfinite(bad)
                return EXIT_NONFINITE
            self.history.extend(rows)
            for row in rows:
                self.returns[row["seed"]] = float(row.get("eval_return", math.nan))
            progress.update(self.total_steps.tolist(), self.generation, self.mean_return)
            if not self.done and self._retire_finished():
                start = time.monotonic()
                with compile_notice("compiling for the remaining seeds", None) as notice:
                    step = self._lower()
                log.info(f"compiled in {time.monotonic() - start:.1f} s{notice.cache}")
            every = self.options.checkpoint_every  # at multiples of it, also after a resume
            if (
                every
                and not self.done
                and self.generation // every > (self.last_checkpoint or 0) // every
            ):
                self.checkpoint()

        if self.last_checkpoint != self.generation or not self.history:
            self.checkpoint()
        else:  # a resumed run that was already complete: make sure its policy is there
            self._save_policy()
        with rundir.doing("write checkpoints into", self.checkpointer.directory):
            self.checkpointer.wait()
        if stop.signum is not None:
            log.warning(
                f"stopped at generation {self.generation} ({int(self.total_steps.min()):,} steps)"
                f"; checkpoint saved. Continue with: python -m experiments.run "
                f"resume={self.run_dir}"
            )
            return 128 + stop.signum
        progress.update(self.total_steps.tolist(), self.generation, self.mean_return, force=True)
        final = np.array([self.returns[s] for s in self.seeds])
        spread = f" ± {final.std():.4g} over {len(final)} seeds" if len(final) > 1 else ""
        log.info(
            f"done: {int(self.total_steps.min()):,} steps, {self.generation} generations in "
            f"{_fmt_duration(self.wall_time)}; mean-actor return {final.mean():.4g}{spread}. "
            f"Evaluate with: python -m experiments.evaluate {self.run_dir}"
        )
        return EXIT_OK

    @property
    def mean_return(self) -> float:
        values = [v for v in self.returns.values() if not math.isnan(v)]
        return float(np.mean(values)) if values else math.nan

    def _rows(self, metrics: dict[str, np.ndarray]) -> list[dict[str, Any]]:
        """One row per generation and active seed, generation-major."""
        wall = round(self.wall_time, 3)
        rows = []
        for j in range(metrics["active"].shape[1]):
            for i, index in enumerate(self.active):
                if metrics["active"][i, j]:
                    seed = self.seeds[index]
                    row = {"seed": seed, "wall_time": wall}
                    row.update({k: v[i, j] for k, v in metrics.items() if k != "active"})
                    rows.append(row)
        return rows

    def _report_nonfinite(self, bad: dict[str, Any]) -> None:
        where = f"generation {int(bad['generation'])}"
        if len(self.seeds) > 1:
            where += f" (seed {bad['seed']})"
        if self.last_checkpoint is not None:
            kept = (
                f"the last good checkpoint is generation {self.last_checkpoint} "
                f"in {self.checkpointer.directory}"
            )
        else:
            kept = "no checkpoint was written before it"
        names = _describe_nonfinite(int(bad["nonfinite"]))
        if "physics_overflow" in names:  # a full buffer of MuJoCo Warp, not a NaN
            names.remove("physics_overflow")
            log.error(
                f"error: MuJoCo Warp ran out of contact or constraint slots at {where} "
                f"(warp_worlds={self.config.warp_worlds}, warp_contacts_per_world="
                f"{self.config.warp_contacts_per_world}): raise warp_contacts_per_world. "
                f"Stopped without saving this state; {kept}"
            )
            if not names:
                return
        quantities = ", ".join(names)
        log.error(
            f"error: non-finite values at {where}: {quantities}. "
            f"Stopped without saving this state; {kept}"
        )

    def _make_logger(self) -> MetricsLogger:
        wandb = None
        if self.options.wandb:
            wandb = {
                "project": self.options.wandb_project,
                "entity": self.options.wandb_entity,
                "name": f"{self.run_dir.parent.name}/{self.run_dir.name}",
                "config": {**self.config.to_dict(), **self.options.to_dict()},
            }
        return MetricsLogger(
            self.run_dir,
            self.seeds,
            self.columns,
            history=self.history,
            tensorboard=self.options.tensorboard,
            wandb=wandb,
        )

    # --- what a run leaves behind --------------------------------------------------------------

    def checkpoint(self) -> None:
        """The whole state, the rows so far and the policy (the host copy happens now)."""
        arrays = {}
        for col in self.columns:
            values = [row[col] for row in self.history]
            arrays[col] = np.asarray(values, np.float64 if col == "wall_time" else None)
        meta = {
            "config": self.config.to_dict(),
            "options": self.options.to_dict(),
            "seeds": self.seeds,
            "columns": self.columns,
            "wall_time": self.wall_time,
            "total_steps": [int(x) for x in self.total_steps],
            "cemrl_jax": cemrl_jax.__version__,
        }
        state = self._full_state()
        with rundir.doing(f"write checkpoint {self.generation} into", self.checkpointer.directory):
            self.checkpointer.save(self.generation, state, arrays, meta)
        self.last_checkpoint = self.generation
        self._save_policy(state)
        if self.logger is not None:
            with rundir.doing("flush the logs in", self.run_dir):
                self.logger.flush()

    def _save_policy(self, state=None) -> None:
        params = self.config.spec.policy(self._full_state() if state is None else state)
        config, env, actor = self.config, self.env, self.trainer.actor
        info = {
            "env": config.env,
            "backend": config.backend,
            "episode_length": config.episode_length,
            "solver_iterations": config.solver_iterations,
            "solver_ls_iterations": config.solver_ls_iterations,
            "obs_size": int(self.obs_size),
            "action_size": int(env.action_size),
            "actor": {
                "hidden": list(actor.hidden),
                "activation": actor.activation,
                "layer_norm": bool(actor.layer_norm),
                "max_action": float(actor.max_action),
            },
            "algo": config.algo,
            "generation": self.generation,
            "total_steps": [int(x) for x in self.total_steps],
            "final": self.done,
            "mean_actor_return": [
                None if math.isnan(r) else r for r in map(self.returns.get, self.seeds)
            ],
        }
        host = jax.device_get(params)
        by_seed = {s: jax.tree.map(lambda x, i=i: x[i], host) for i, s in enumerate(self.seeds)}
        with rundir.doing("save the policy into", self.run_dir / "policy"):
            save_policy(self.run_dir / "policy", by_seed, info)

    def close(self) -> None:
        try:
            self.checkpointer.close()
            if self.logger is not None:
                self.logger.close()
        finally:
            self.lock.release()
