"""How a run is driven: its options, the jitted driver, and the batch of seeds it drives.

`RunOptions` are the runner's options (what a run computes is `cemrl_jax.Config`). `make_driver`
is the one jitted call per `chunk` generations over a leading seed axis, the state donated; a seed
that has reached the budget is frozen inside it. `make_final_evaluation` is the program of the
final evaluation, called after the driver's call in which a seed reached the budget.
`SeedBatch` holds the seeds' states: a finished seed leaves the vmapped batch while another still
has far to go (`retire_finished`), and its state waits, unchanged, for the checkpoints
(`full_state`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cemrl_jax import core, distributed

log = logging.getLogger("experiments")

DEFAULT_COMPILE_CACHE = "~/.cache/cemrl_jax/xla"
# A retirement costs one compile, and saves the finished seeds' share of every generation still to
# run. In seed-generations (one seed's share of one generation), a compile costs ~36 of CEM on
# hopper on 2 CPU cores (80 s against 2.2 s) and ~100 of CEM-TD3 on ant on an H100 (50 s against
# ~0.5 s); finished seeds leave the batch only where they would otherwise run `retire_saving`
# (RunOptions) more. On one device the compile runs beside the training while they ride along
# `retire_lag` more generations (a fixed count: the same run every time), so on a GPU, where a
# finished seed's share of a generation is small (~0.27 s of 4.66 s for 5 seeds of CEM-TD3 on
# hopper, H200), the run no longer waits ~70 s for a compile that saves ~10 s.


def generations_to_go(steps: int, generation: int, total: int) -> float:
    """A running seed's generations to the budget `total`, at its mean counted steps a generation
    so far (`steps` in `generation` generations; at least one step a generation). Counted steps
    only, so a resumed run estimates as the uninterrupted one did. (The mean rate is below a late
    one, as early episodes end sooner: on CEM's hopper run the estimate was ~1.3x the generations
    that followed.)"""
    return (total - steps) / max(steps / max(generation, 1), 1.0)


def seed_generations_saved(slowest: int, finished: int, generation: int, total: int) -> float:
    """The seed-generations that retiring `finished` seeds saves: the slowest running seed's
    generations to go (`generations_to_go`, `slowest` its steps) times `finished`."""
    return generations_to_go(slowest, generation, total) * finished


def lag_generations(retire_lag: int, chunk: int) -> int:
    """`retire_lag` in generations that a run can stop at: whole calls of `chunk` generations."""
    return chunk * math.ceil(retire_lag / chunk)


def worth_waiting(finished: int, running: list[int], generation: int, total: int,
                  saving: float) -> bool:
    """Whether `finished` seeds had better wait for another running seed to finish and leave
    with it: one compile instead of two. That holds for a running seed (not the slowest) whose
    generations to go cost the finished ones less than a compile (`saving` seed-generations)
    when they ride along, and that would, finishing alone, be retired itself (the slowest still
    `saving` generations behind it). Seeds finish in clusters: on CEM's walker2d run, 8 of 10
    finished within 44 generations (149-193) while the last two still had ~75 and ~200 to go.
    `running`: the running seeds' counted steps."""
    *others, last = sorted(generations_to_go(steps, generation, total) for steps in running)
    return any(finished * g < saving and last - g >= saving for g in others)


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
    retire_seeds: bool = True  # a finished seed leaves the vmapped batch (1 recompile)
    # seed-generations a retirement must save to pay for its compile (seed_generations_saved;
    # 0: finished seeds leave whenever another runs on)
    retire_saving: int = 50
    # generations finished seeds ride along while the smaller batch's program compiles beside the
    # training (one device; 0: they leave at once, the run waiting for the compile)
    retire_lag: int = 20
    # devices the seeds are sharded over (cemrl_jax.distributed): a count that divides num_seeds,
    # or auto (0): every device when num_seeds divides evenly over them, else one
    devices: int | str = "auto"
    # devices every population is split over (cemrl_jax.distributed.POP; the critic, the buffer
    # and the seeds stay whole on each): a count that divides pop_size; 1 = one device
    pop_devices: int = 1
    # processes (hosts) of one run (cemrl_jax.distributed.initialize): 1 = this process alone;
    # N with process_id and coordinator; 0 = detected from the cluster (SLURM and the like).
    # Process 0's run directory holds the run.
    num_processes: int = 1
    process_id: int | None = None  # this process's index in [0, num_processes)
    coordinator: str | None = None  # host:port of process 0, reachable from every process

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
        for name in ("num_seeds", "chunk", "keep_checkpoints", "pop_devices"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        for name in ("seed", "checkpoint_every", "retire_saving", "retire_lag"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 0")
        if self.devices != distributed.AUTO and (isinstance(self.devices, str) or self.devices < 0):
            raise ValueError(f"devices={self.devices!r} must be a count >= 1, or auto (or 0)")
        if self.num_processes < 0:
            raise ValueError(f"num_processes={self.num_processes} must be >= 1 (or 0: detect)")
        several = self.num_processes > 1
        if several and (self.process_id is None or self.coordinator is None):
            raise ValueError(
                f"num_processes={self.num_processes} needs process_id=<0..{self.num_processes - 1}>"
                " and coordinator=<host:port of process 0> (or num_processes=0 on a cluster that"
                " JAX detects)"
            )
        if several and not 0 <= self.process_id < self.num_processes:
            raise ValueError(
                f"process_id={self.process_id} must be in [0, {self.num_processes})"
            )
        if self.num_processes != 1 and self.pop_devices > 1:
            raise ValueError("pop_devices > 1 runs in one process (num_processes=1)")
        if self.pop_devices > 1 and self.devices not in (distributed.AUTO, 0, 1):
            raise ValueError(
                f"devices={self.devices} and pop_devices={self.pop_devices}: shard the seeds or "
                "the population, not both (devices=1 with pop_devices)"
            )

    @property
    def several_processes(self) -> bool:
        """This run spans several processes (`num_processes` > 1, or 0: detected)."""
        return self.num_processes != 1

    def join_processes(self) -> None:
        """`distributed.initialize` for a run of several processes (before JAX starts)."""
        if self.num_processes == 0:
            distributed.initialize()
        elif self.num_processes > 1:
            distributed.initialize(self.coordinator, self.num_processes, self.process_id)

    @property
    def seeds(self) -> list[int]:
        return list(range(self.seed, self.seed + self.num_seeds))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def make_driver(options: RunOptions, trainer, mesh=None):
    """`(state, budget) -> (state, metrics, progress)` over a leading seed axis, `chunk`
    generations per call, the state donated; with a `mesh` (`distributed.seed_mesh`), the seed
    axis of the state and of every output is sharded over its devices.

    budget: [] int32, config.total_steps, an argument rather than a constant so that resuming
    with a larger budget reuses the compiled program. metrics: every leaf `[num_seeds, chunk]`,
    with `active` (a real generation: the seed had not reached the budget before it); progress:
    `total_steps` and `generation` after the call, and `crossed` (the seed reached the budget in
    this call: its final evaluation is due, `make_final_evaluation`), each `[num_seeds]`.
    """
    guard = options.num_seeds > 1 or options.chunk > 1
    step = core.step_of(trainer)

    def one_generation(state, budget):
        if not guard:  # the loop never calls past the budget, so nothing to freeze
            active = core.within_budget(state, budget)
            new_state, metrics = trainer.step(state)
        else:  # a finished seed keeps its state
            new_state, metrics, active = core.step_within_budget(step, state, budget)
        counters = {"generation": new_state.generation, "env_steps": new_state.total_steps}
        final_eval = jnp.bool_(False)
        return new_state, {**counters, **metrics, "final_eval": final_eval, "active": active}

    def drive(state, budget):
        before = state.total_steps
        if options.chunk == 1:
            state, metrics = one_generation(state, budget)
            metrics = jax.tree.map(lambda x: x[None], metrics)
        else:
            state, metrics = jax.lax.scan(
                lambda s, _: one_generation(s, budget), state, length=options.chunk
            )  # every leaf [chunk]
        crossed = (before < budget) & (state.total_steps >= budget)
        progress = {"total_steps": state.total_steps, "generation": state.generation,
                    "crossed": crossed}
        return state, metrics, progress

    drive_all = jax.vmap(drive, in_axes=(0, None))
    if mesh is None:
        return jax.jit(drive_all, donate_argnums=0)
    return distributed.jit_over_seeds(drive_all, mesh, num_replicated=1, donate_argnums=0)


def row_shapes(metrics_info) -> dict[str, jax.ShapeDtypeStruct]:
    """One seed's row of a generation (the driver's `metrics`, leaves `[num_seeds, chunk, ...]`,
    as arrays or shapes) without `final_eval` and `active`: the columns a final evaluation's row
    fills (`cemrl_jax.core.final_evaluation`)."""
    return {k: jax.ShapeDtypeStruct(v.shape[2:], v.dtype) for k, v in metrics_info.items()
            if k not in ("final_eval", "active")}


def make_final_evaluation(trainer, shapes: dict, mesh=None):
    """`((state, crossed)) -> (state, final)`: the final evaluation of every seed that reached
    the budget (`crossed`, `[num_seeds]` bool, the driver's), as in `make_train`; the other
    seeds' states pass unchanged. A program of its own, so that it compiles beside the driver
    and the training rather than before them (its rollout is a second copy of the physics in
    XLA: ~30 s of hopper's start on a CPU). final: the row (`shapes`, `row_shapes`) of each
    seed, every leaf `[num_seeds, 1]`, `active` where it is a real one. The state is donated.
    """
    batched = jax.vmap(lambda s: core.final_evaluation(trainer, s, shapes))

    def evaluate(state_crossed):
        state, crossed = state_crossed
        evaluated, final = batched(state)

        def keep_crossed(new, old):
            return jnp.where(crossed.reshape(crossed.shape + (1,) * (new.ndim - 1)), new, old)

        state = jax.tree.map(keep_crossed, evaluated, state)
        return state, {k: v[:, None] for k, v in {**final, "active": crossed}.items()}

    if mesh is None:
        return jax.jit(evaluate, donate_argnums=0)
    return distributed.jit_over_seeds(evaluate, mesh, donate_argnums=0)


class SeedBatch:
    """The states of `seeds`: those in `active` (indices into seeds) stacked on a leading axis in
    `state`, the retired ones apart (index into seeds -> the state of a finished seed)."""

    def __init__(self, seeds: list[int], num_devices: int = 1):
        self.seeds = seeds
        self.num_devices = num_devices  # the seeds are sharded over this many devices
        self.state = None
        self.active = list(range(len(seeds)))
        self.retired: dict[int, Any] = {}

    def rows(self, metrics: dict[str, np.ndarray], wall_time: float) -> list[dict[str, Any]]:
        """The driver's metrics (leaves [len(active), chunk]) as one row per generation and
        active seed, generation-major, each with `seed` and `wall_time`."""
        rows = []
        for j in range(metrics["active"].shape[1]):
            for i, index in enumerate(self.active):
                if metrics["active"][i, j]:
                    row = {"seed": self.seeds[index], "wall_time": wall_time}
                    row.update({k: v[i, j] for k, v in metrics.items() if k != "active"})
                    rows.append(row)
        return rows

    def retire_finished(
        self, total_steps: np.ndarray, total: int, generation: int, saving: float
    ) -> bool:
        """Takes the seeds that reached `total` steps out of the vmapped batch where that pays
        (`finished_to_retire`); True if it did."""
        finished, saved = self.finished_to_retire(total_steps, total, generation, saving)
        if finished:
            log.info(f"{self.leaving(finished, total_steps, total)}: compiling for "
                     f"{self.names(self.running(finished))} alone (~{saved:.0f} seed-generations "
                     "saved)")
            self.retire(finished)
        return bool(finished)

    def finished_to_retire(
        self, total_steps: np.ndarray, total: int, generation: int, saving: float, lag: int = 0
    ) -> tuple[list[int], float]:
        """The seeds (indices into seeds) that had better leave the vmapped batch now, and the
        seed-generations that saves ([] and 0 where none should).

        Under vmap a finished seed's generation still runs (its result is then discarded), and a
        generation lasts as long as its slowest seed's: TD3's seeds, whose episodes differ in
        length, drift apart by tens of thousands of steps, and the last one would go on paying for
        the others' episodes and updates. Retiring costs one compilation for the smaller batch, so
        it happens only where it saves `saving` seed-generations (`seed_generations_saved`, less
        the `lag` generations that the finished seeds still ride along while it compiles), and
        not while another seed about to finish could leave with them (`worth_waiting`).
        `total_steps`: [len(seeds)] counted steps of every seed, after `generation` generations.
        """
        finished = [i for i in self.active if total_steps[i] >= total]
        running = [i for i in self.active if total_steps[i] < total]
        if not (finished and running):
            return [], 0.0
        slowest = int(min(total_steps[i] for i in running))
        saved = seed_generations_saved(slowest, len(finished), generation, total)
        saved -= lag * len(finished)
        steps = [int(total_steps[i]) for i in running]
        if saved < saving or worth_waiting(len(finished), steps, generation, total, saving):
            return [], 0.0
        return finished, saved

    def running(self, finished: list[int]) -> list[int]:
        """The active seeds (indices into seeds) that stay when `finished` leave."""
        return [i for i in self.active if i not in finished]

    def retire(self, finished: list[int]) -> None:
        """Takes the seeds `finished` (indices into seeds, all active) out of the batch: their
        states apart in `retired`, the others' stacked in `state`."""
        running = self.running(finished)
        for i in finished:
            self.retired[i] = self.one_seed(self.active.index(i))
        rows = np.array([self.active.index(i) for i in running])
        self.state = jax.tree.map(lambda x: x[rows], self.state)
        self.active = running

    def names(self, indices: list[int]) -> str:
        """"seed 3" or "seeds 0, 2": the seeds at `indices` (into seeds)."""
        seeds = ", ".join(str(self.seeds[i]) for i in indices)
        return f"seed{'s' if len(indices) > 1 else ''} {seeds}"

    def leaving(self, finished: list[int], total_steps: np.ndarray, total: int) -> str:
        """"seeds 3, 4 reached 1,000,000 steps (150,615 to go for the others)"."""
        behind = total - int(min(total_steps[i] for i in self.running(finished)))
        return f"{self.names(finished)} reached {total:,} steps ({behind:,} to go for the others)"

    def one_seed(self, row: int):
        """Row `row` of the state, on the first device (seeds sharded over several devices are
        gathered there to be stacked)."""
        one = jax.tree.map(lambda x: x[row], self.state)
        return one if self.num_devices == 1 else jax.device_put(one, jax.devices()[0])

    def mesh(self):
        """The mesh the active seeds are sharded over (None: one device): `num_devices`, or once
        seeds have retired, the most of them that the remaining seeds divide evenly."""
        count = distributed.fallback_devices(self.num_devices, len(self.active))
        if count != self.num_devices:
            left = len(self.active)
            seeds = f"{left} seed{'s' if left > 1 else ''}"
            log.info(f"{seeds} left: sharded over {count} of the devices")
        return None if count == 1 else distributed.seed_mesh(count)

    def full_state(self):
        """The state of every seed, in the order of `seeds` (retired ones included)."""
        if not self.retired:
            return self.state
        by_index = dict(self.retired)
        for row, i in enumerate(self.active):
            by_index[i] = self.one_seed(row)
        return jax.tree.map(lambda *xs: jnp.stack(xs), *(by_index[i] for i in sorted(by_index)))
