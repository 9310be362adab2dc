"""The training loop behind `python -m experiments.run`, usable without Hydra.

A thin Python loop drives one jitted call per generation (or per `chunk` generations, a
`lax.scan`) with the state donated, and in between it logs (metrics.csv, TensorBoard, W&B), shows
progress, checkpoints the whole state (orbax), stops on a non-finite generation, and turns Ctrl-C
or SIGTERM into a checkpoint and a clean exit. Seeds are vmapped over a leading axis of the state;
a seed that has reached `config.total_steps` is frozen (its state is kept as it is) while the
others finish, so every seed ends at its own crossing generation, as in `make_train`.

The pieces are elsewhere in `experiments`: `driver` (the options, the jitted call, the seeds'
batch), `progress` (what the run shows), `checkpoints` (what it leaves in its directory),
`resume`, `interrupt`, `rundir`, `compiling` and `checks`; `Runner` puts them in order.

`run(config, options, run_dir, resume=...)` returns the process exit status (see EXIT_*).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import importlib.util
import logging
import math
import os
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cemrl_jax import distributed
from cemrl_jax.config import Config
from cemrl_jax.envs import with_warp_worlds
from cemrl_jax.logger import MetricsLogger, order_columns
from cemrl_jax.memory import check_fits
from cemrl_jax.train import make_trainer, resolve
from experiments import rundir
from experiments.checkpoints import (
    describe_complete,
    open_checkpointer,
    rows_of,
    save_checkpoint,
    save_run_policy,
    write_run_config,
)
from experiments.checks import check_useful
from experiments.compiling import beside, compile_beside, compile_notice
from experiments.driver import (
    RunOptions,
    SeedBatch,
    lag_generations,
    make_driver,
    make_final_evaluation,
    row_shapes,
)
from experiments.interrupt import GenerationClock, StopRequest, fmt_duration
from experiments.progress import Progress, announce, nonfinite_report, setup_logging
from experiments.resume import restore_run

log = logging.getLogger("experiments")

EXIT_OK = 0
EXIT_USAGE = 2  # a bad option or config: nothing ran
EXIT_NONFINITE = 3  # a generation produced NaN/inf: stopped, the bad state was not saved
# Interrupted by a signal: 128 + its number (130 for Ctrl-C, 143 for SIGTERM), after a checkpoint.


class Retiring(NamedTuple):
    """Finished seeds that leave the batch after generation `at`, planned `retire_lag`
    generations after they could, while the program of the seeds that stay compiles beside."""

    finished: list[int]  # indices into the run's seeds
    at: int
    programs: concurrent.futures.Future  # (training step, final evaluation or None), compiled


def run(
    config: Config, options: RunOptions, run_dir: str | os.PathLike, resume: bool = False
) -> int:
    """Trains `config` under `options`, writing everything into `run_dir`; returns the exit status.

    Raises ValueError before anything compiles for a run that cannot start: a config that does not
    fit the device, a run directory that already holds a run, or (resume) a checkpoint that does
    not fit the config.
    """
    setup_logging()
    options.join_processes()
    runner = Runner(config, options, Path(run_dir), resume)
    return runner.run_and_close()


class Runner:
    """One run: the checks and the restore happen in `__init__`, compiling and training in `run`."""

    def __init__(self, config: Config, options: RunOptions, run_dir: Path, resume: bool):
        # In a run of several processes, each has its own run directory (its config and log);
        # process 0's holds the run: metrics, checkpoints, policy.
        self.primary = jax.process_index() == 0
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
        # The seeds' devices (ValueError before compiling if the count breaks the rule).
        self.pop_mesh = None  # the population's mesh (pop_devices > 1), else None
        if options.pop_devices > 1:
            distributed.check_population_devices(options.pop_devices, config)
            self.pop_mesh = distributed.population_mesh(options.pop_devices)
            self.num_devices, note = 1, None
        else:
            self.num_devices, note = distributed.choose_devices(options.devices, options.num_seeds)
        if note:
            log.info(note)
        per_device = options.num_seeds // self.num_devices
        # Builds the environment and checks one seed fits; MuJoCo Warp's shared buffers are sized
        # for every seed's worlds, the `auto` learner steps chosen for the seeds of one device
        # (config.yaml keeps warp_worlds=0 and auto: decided again on resuming).
        run_config = resolve(
            with_warp_worlds(config, options.num_seeds),
            per_device if self.pop_mesh is None else None,
        )
        chosen = [f"{name}=pallas" for name in run_config.kernel_steps
                  if getattr(config, name) == "auto"]
        if chosen:
            log.info(f"auto learner steps: {', '.join(chosen)} (one seed on an NVIDIA Hopper "
                     "card: the kernels are faster there; =xla for XLA's)")
        self.trainer = make_trainer(run_config)
        self.env = self.trainer.env
        self.obs_size = self.trainer.obs_size
        self.need = check_fits(config, self.obs_size, self.env.action_size, per_device)
        announce(config, self.trainer, self.seeds, self.need, run_dir, options.deterministic)
        self.keys = jax.vmap(jax.random.key)(jnp.asarray(self.seeds, dtype=jnp.uint32))
        self.init = jax.jit(jax.vmap(self.trainer.init))
        self.checkpointer = open_checkpointer(run_dir, options) if self.primary else None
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
        # the seeds' states, those still training stacked (and sharded over num_devices)
        self.batch = SeedBatch(self.seeds, self.num_devices)
        self.final = None  # the final evaluation's program, compiling (`_lower`)
        self.retiring: Retiring | None = None  # a retirement compiling beside the training
        self.restored_retirements: dict[str, Any] = {}  # a checkpoint's "retired"/"retiring"
        if options.several_processes and options.retire_seeds:
            log.info("several processes: finished seeds stay in the batch (retire_seeds off)")
        try:
            if resume:
                self._restore()
            elif self.primary and self.checkpointer.latest() is not None:
                raise ValueError(
                    f"{run_dir} already holds a run; continue it with resume={run_dir}, "
                    "or choose another directory"
                )
        except BaseException:
            if self.checkpointer is not None:
                self.checkpointer.close()
            raise

    # --- setup ---------------------------------------------------------------------------------

    def _restore(self) -> None:
        if self.options.several_processes:
            return self._restore_from_process_0()
        abstract = jax.eval_shape(self.init, self.keys)
        if self.num_devices > 1:  # restored straight onto this run's devices, whatever saved it
            abstract = distributed.sharded_shapes(abstract, distributed.seed_mesh(self.num_devices))
        restored, changes = restore_run(
            self.run_dir, self.checkpointer, abstract, self.config.to_dict(), self.seeds
        )
        self.batch.state = restored.state
        self._take_restored(restored, changes)

    def _take_restored(self, restored, changes: list[str]) -> None:
        """The rows, counters and clock of a restored checkpoint."""
        saved = restored.meta
        self.columns = list(saved["columns"])
        self.history = rows_of(restored.arrays, self.columns)
        for row in self.history:
            self.returns[int(row["seed"])] = float(row.get("eval_return", math.nan))
        self.generation = self.last_checkpoint = restored.generation
        self.total_steps = np.asarray(saved["total_steps"], np.int64)
        self.wall_before = float(saved["wall_time"])
        self.restored_retirements = {k: saved[k] for k in ("retired", "retiring") if k in saved}
        log.info(
            f"resuming {self.run_dir} at generation {restored.generation} "
            f"({int(self.total_steps.min()):,} steps)"
            + (f"; changed: {', '.join(changes)}" if changes else "")
        )

    def _restore_from_process_0(self) -> None:
        """Process 0 reads the checkpoint (its run directory); every process gets the state and
        the counters from it (a broadcast), so no other host needs the files."""
        from jax.experimental import multihost_utils

        abstract = jax.eval_shape(self.init, self.keys)
        if self.primary:
            restored, changes = restore_run(
                self.run_dir, self.checkpointer, abstract, self.config.to_dict(), self.seeds
            )
            self._take_restored(restored, changes)
            state = restored.state
        else:  # the structure to receive into
            state = self.init(self.keys)
        leaves, treedef = jax.tree.flatten(state)
        is_key = [jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) for x in leaves]
        data = [
            np.asarray(jax.random.key_data(x) if k else x)
            for x, k in zip(leaves, is_key, strict=True)
        ]
        shared = multihost_utils.broadcast_one_to_all(
            {"leaves": data, "total_steps": self.total_steps, "generation": self.generation}
        )
        leaves = [
            jax.random.wrap_key_data(x, impl=jax.random.key_impl(a)) if k else jnp.asarray(x)
            for x, k, a in zip(shared["leaves"], is_key, leaves, strict=True)
        ]
        self.batch.state = jax.tree.unflatten(treedef, leaves)
        self.total_steps = np.asarray(shared["total_steps"], np.int64)
        self.generation = self.last_checkpoint = int(shared["generation"])

    def _compile(self):
        start = time.monotonic()
        with compile_notice("compiling the training step", self.options.compile_cache) as notice:
            if self.batch.state is None:
                self.batch.state = self.init(self.keys)
            init_time = time.monotonic() - start
            self._retire_restored()  # a resumed run whose fast seeds are done compiles for the rest
            step = self._lower()
        self._replan_restored()
        step_time = time.monotonic() - start - init_time
        chunk = self.options.chunk
        parts = ([f"init {init_time:.1f} s"] if not self.resume else []) + [
            f"{chunk} generation{'s' if chunk > 1 else ''} {step_time:.1f} s"
        ]
        log.info(f"compiled in {init_time + step_time:.1f} s ({', '.join(parts)}){notice.cache}")
        return step

    def _lower(self):
        """The driver for the active seeds, compiled; their final evaluation's program starts
        compiling beside it (`self.final`), from the shapes and shardings of its outputs."""
        mesh = self.batch.mesh()
        driver = make_driver(self.options, self.trainer, mesh)
        self.budget = jnp.asarray(self.config.total_steps, jnp.int32)
        if mesh is not None:
            self.batch.state = distributed.shard_seeds(self.batch.state, mesh)
            self.budget = distributed.place(self.budget, distributed.replicated(mesh))
        if self.pop_mesh is not None:
            # a copy of the state on every device; the program splits each population over them
            copies = distributed.replicated(self.pop_mesh)
            self.batch.state, self.budget = jax.device_put((self.batch.state, self.budget), copies)
        with self._population_mesh():
            step = driver.lower(self.batch.state, self.budget).compile()
        lower = self._final_lowering(step, mesh)
        self.final = None if lower is None else compile_beside("the final evaluation", lower)
        return step

    def _final_lowering(self, step, mesh):
        """A function lowering the final evaluation of `step`'s outputs (None: the trainer
        has none)."""
        if self.trainer.final_eval is None:
            return None
        state, metrics, progress = step.out_info
        evaluation = make_final_evaluation(self.trainer, row_shapes(metrics), mesh)

        def lower():
            with self._population_mesh():
                return evaluation.lower((state, progress["crossed"]))

        return lower

    def _population_mesh(self):
        """The population's mesh as the context of a lowering (pop_devices > 1), else none."""
        return contextlib.nullcontext() if self.pop_mesh is None else jax.set_mesh(self.pop_mesh)

    def _final_evaluation(self, progress) -> dict[str, Any]:
        """The final evaluation of the seeds that reached the budget in the last call
        (`progress["crossed"]`, the driver's, on the devices): their rows, on the host."""
        if not self.final.done():
            log.info("waiting for the final evaluation's program to compile ...")
        self.batch.state, final = self.final.result()((self.batch.state, progress["crossed"]))
        return distributed.to_host(final)

    @property
    def _retiring_seeds(self) -> bool:
        return self.options.retire_seeds and not self.options.several_processes

    @property
    def _compiles_beside(self) -> bool:
        """Whether a smaller batch's program can compile beside the training (`retire_lag`):
        on one device (seeds or populations sharded over several retire at once)."""
        return self.num_devices == 1 and self.pop_mesh is None

    def _retire_restored(self) -> None:
        """A resumed run's seeds that had left the batch before its checkpoint (which holds every
        seed) leave it again; a checkpoint without that record (older) decides by the rule."""
        retired = self.restored_retirements.get("retired")
        if not self._retiring_seeds:
            return
        if retired is None:
            self.batch.retire_finished(self.total_steps, self.config.total_steps,
                                       self.generation, self.options.retire_saving)
            return
        finished = self._still_finished(retired)
        staying = self.batch.running(finished)
        if finished and staying:
            log.info(f"{self.batch.names(finished)} had left the batch: compiling for "
                     f"{self.batch.names(staying)} alone")
            self.batch.retire(finished)

    def _replan_restored(self) -> None:
        """A resumed run's retirement planned before its checkpoint: planned again, to happen
        after the same generation (on one device; on several the rule decides, at once)."""
        retiring = self.restored_retirements.get("retiring")
        finished = self._still_finished(retiring["seeds"]) if retiring else []
        if not (finished and self._retiring_seeds):
            return
        if self._compiles_beside:
            self._plan_retirement(finished, int(retiring["at"]))
        else:
            log.info(f"{self.batch.names(finished)} were to leave the batch after generation "
                     f"{retiring['at']}; on several devices they leave by the rule (at once)")

    def _still_finished(self, seeds: list[int]) -> list[int]:
        """The indices of those of a checkpoint's `seeds` that have this run's budget (a resumed
        run may have a larger one)."""
        indices = [self.seeds.index(s) for s in seeds]
        return [i for i in indices if self.total_steps[i] >= self.config.total_steps]

    def _retirements(self, step):
        """The program to go on with after a generation: `step`, or the one compiled for the
        seeds that stay once finished ones leave the batch (SeedBatch.finished_to_retire). With
        `retire_lag` (one device) that program compiles beside the training and they leave
        `retire_lag` generations later; otherwise at once, the run waiting for the compile."""
        if self.retiring is not None:
            return self._take_retiring() if self.generation >= self.retiring.at else step
        if not self._retiring_seeds:
            return step
        options, total = self.options, self.config.total_steps
        lag = lag_generations(options.retire_lag, options.chunk) if self._compiles_beside else 0
        if lag:
            finished, saved = self.batch.finished_to_retire(
                self.total_steps, total, self.generation, options.retire_saving, lag
            )
            if finished:
                at = self.generation + lag
                log.info(f"{self.batch.leaving(finished, self.total_steps, total)}: compiling for "
                         f"{self.batch.names(self.batch.running(finished))} alone beside the "
                         f"training; they leave the batch after generation {at} (~{saved:.0f} "
                         "seed-generations saved)")
                self._plan_retirement(finished, at)
            return step
        if not self.batch.retire_finished(
            self.total_steps, total, self.generation, options.retire_saving
        ):
            return step
        start = time.monotonic()
        with compile_notice("compiling for the remaining seeds", None) as notice:
            step = self._lower()
        log.info(f"compiled in {time.monotonic() - start:.1f} s{notice.cache}")
        return step

    def _plan_retirement(self, finished: list[int], at: int) -> None:
        """Starts compiling, beside the training, the programs of the seeds that stay when
        `finished` (indices into seeds) leave after generation `at` (one device)."""
        rows = np.array([self.batch.active.index(i) for i in self.batch.running(finished)])
        smaller = jax.eval_shape(lambda s: jax.tree.map(lambda x: x[rows], s), self.batch.state)
        driver, budget = make_driver(self.options, self.trainer), self.budget

        def compile_programs():
            step = driver.lower(smaller, budget).compile()
            lower = self._final_lowering(step, None)
            return step, None if lower is None else lower().compile()

        staying = self.batch.names(self.batch.running(finished))
        programs = beside(f"the program for {staying}", compile_programs)
        self.retiring = Retiring(finished, at, programs)

    def _take_retiring(self):
        """The planned retirement, now: the finished seeds leave; the smaller batch's programs."""
        finished, _, programs = self.retiring
        self.retiring = None
        if not programs.done():
            log.info("waiting for the program of the remaining seeds to compile ...")
        step, final = programs.result()
        self.batch.retire(finished)
        self.final = None
        if final is not None:
            self.final = concurrent.futures.Future()
            self.final.set_result(final)
        log.info(f"{self.batch.names(finished)} left the batch after generation {self.generation}")
        return step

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
        if self.checkpointer is None:
            return "process 0 holds the checkpoints"
        return describe_complete(self.checkpointer.directory)

    def run(self) -> int:
        # every process, so that each can resume from its own directory (resume=<it>)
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
        if self.columns and self.primary:
            self.logger = self._make_logger()
        self.started = time.monotonic()
        progress = Progress(
            self.config.total_steps,
            self.total_steps.tolist(),
            self.options.progress and self.primary,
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
        batch = self.batch
        while not self.done and stop.signum is None:
            learning = self.config.uses_critic and (
                int(self.total_steps.max()) > self.config.start_steps
            )
            self.clock.start(learning)
            batch.state, metrics, on_devices = step(batch.state, self.budget)
            # [len(active), chunk] host copies (every process: a gather of the shards)
            metrics, prog = distributed.to_host((metrics, on_devices))
            due = self.final is not None and prog["crossed"].any()
            final = self._final_evaluation(on_devices) if due else None
            self.clock.stop()
            wall = round(self.wall_time, 3)
            rows = batch.rows(metrics, wall)
            if final is not None:  # a seed's final row: after its last generation's
                rows += batch.rows(final, wall)
            if self.logger is None and self.primary:
                self.columns = order_columns(list(rows[0]))
                self.logger = self._make_logger()
            if self.primary:
                with rundir.doing("append to", self.run_dir / "metrics.csv"):
                    self.logger.log(rows)
            self.total_steps[batch.active] = prog["total_steps"]
            self.generation = int(prog["generation"].max())  # an active seed ran every call
            bad = next((r for r in rows if int(r.get("nonfinite", 0)) != 0), None)
            if bad is not None:
                kept = (self.last_checkpoint, self.checkpointer.directory)  # not this state
                for line in nonfinite_report(bad, self.config, len(self.seeds) > 1, *kept):
                    log.error(line)
                return EXIT_NONFINITE
            self.history.extend(rows)
            for row in rows:
                self.returns[row["seed"]] = float(row.get("eval_return", math.nan))
            progress.update(self.total_steps.tolist(), self.generation, self.mean_return)
            if not self.done:
                step = self._retirements(step)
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
        if self.primary:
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
            f"{fmt_duration(self.wall_time)}; mean-actor return {final.mean():.4g}{spread}. "
            + (
                f"Evaluate with: python -m experiments.evaluate {self.run_dir}"
                if self.primary
                else "Process 0's run directory holds the run."
            )
        )
        return EXIT_OK

    @property
    def mean_return(self) -> float:
        values = [v for v in self.returns.values() if not math.isnan(v)]
        return float(np.mean(values)) if values else math.nan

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
        meta = {
            "config": self.config.to_dict(),
            "options": self.options.to_dict(),
            "seeds": self.seeds,
            "wall_time": self.wall_time,
            "total_steps": [int(x) for x in self.total_steps],
            # seeds out of the batch, and those planned to leave (a resumed run does the same)
            "retired": [self.seeds[i] for i in sorted(self.batch.retired)],
        }
        if self.retiring is not None:
            meta["retiring"] = {"seeds": [self.seeds[i] for i in self.retiring.finished],
                                "at": self.retiring.at}
        state = distributed.to_host(self.batch.full_state())  # every process takes part
        if self.primary:
            save_checkpoint(
                self.checkpointer, self.generation, state, self.history, self.columns, meta
            )
        self.last_checkpoint = self.generation
        self._save_policy(state)
        if self.logger is not None:
            with rundir.doing("flush the logs in", self.run_dir):
                self.logger.flush()

    def _save_policy(self, state=None) -> None:
        record = {
            "generation": self.generation,
            "total_steps": [int(x) for x in self.total_steps],
            "final": self.done,
            "mean_actor_return": [
                None if math.isnan(r) else r for r in map(self.returns.get, self.seeds)
            ],
        }
        state = distributed.to_host(self.batch.full_state()) if state is None else state
        if self.primary:
            save_run_policy(self.run_dir, self.config, self.trainer, state, self.seeds, record)

    def close(self) -> None:
        try:
            if self.checkpointer is not None:
                self.checkpointer.close()
            if self.logger is not None:
                self.logger.close()
        finally:
            self.lock.release()
