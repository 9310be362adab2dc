"""Where a run's metrics go: `metrics.csv`, TensorBoard (tensorboardX) and, optionally, W&B.

One row per generation and seed, and a last one per seed for the evaluation of the final policy
(`final_eval` 1; see `cemrl_jax.core.final_evaluation`). The CSV is appended and flushed after
every generation (so `tail -f` and `experiments.plot` work on a live run); on resume it is
rewritten from the rows the checkpoint holds, so rows written after the last checkpoint by a
killed process disappear, and TensorBoard hides them (`purge_step`). TensorBoard gets one
sub-directory per seed (`tb/seed<k>`), so seeds overlay as runs; the mean actor's return is logged
at the counted steps at which that actor was formed (`eval_env_steps`), everything else at the
counted steps after the generation (a row's NaN columns, such as the final row's unmeasured ones,
are left out).
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

Row = dict[str, Any]

# The first columns of metrics.csv, in this order; the others follow in the trainer's order.
LEADING_COLUMNS = ("seed", "generation", "env_steps", "eval_env_steps", "wall_time", "eval_return")
CSV_NAME = "metrics.csv"


def order_columns(names: Sequence[str]) -> list[str]:
    lead = [c for c in LEADING_COLUMNS if c in names]
    return lead + [c for c in names if c not in lead]


def format_value(value: Any) -> str:
    """Shortest text that reads back to the same number (float32 stays float32)."""
    if isinstance(value, bool | np.bool_):
        return str(int(value))
    if isinstance(value, np.floating):
        return str(value)  # numpy prints the shortest round-trip repr of its own precision
    if isinstance(value, float):
        return repr(value)
    return str(value)


class MetricsLogger:
    """Writes rows to metrics.csv, TensorBoard and W&B.

    Args:
      run_dir: the run's directory.
      seeds: the seed of each row group (one TensorBoard directory per seed).
      columns: CSV columns, in order.
      history: rows already logged by the run being resumed (rewrites metrics.csv to exactly
        these and hides later TensorBoard events); None for a fresh run.
      tensorboard: write TensorBoard event files under `run_dir/tb`.
      wandb: keyword arguments of `wandb.init` (project, entity, name, config, ...), or None.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        seeds: Sequence[int],
        columns: Sequence[str],
        history: Sequence[Row] | None = None,
        tensorboard: bool = True,
        wandb: dict[str, Any] | None = None,
    ):
        self.run_dir = Path(run_dir)
        self.columns = list(columns)
        self.csv_path = self.run_dir / CSV_NAME
        history = list(history or [])
        self._rewrite_csv(history)
        self._csv = open(self.csv_path, "a", newline="")  # closed in close()
        self._writer = csv.writer(self._csv)
        self._tb = {}
        if tensorboard:
            from tensorboardX import SummaryWriter

            last_steps = {}
            for row in history:
                last_steps[int(row["seed"])] = int(row["env_steps"])
            for seed in seeds:
                purge = last_steps[seed] + 1 if seed in last_steps else None
                self._tb[seed] = SummaryWriter(
                    str(self.run_dir / "tb" / f"seed{seed}"), purge_step=purge, flush_secs=30
                )
        self._wandb = _start_wandb(self.run_dir, wandb) if wandb is not None else None
        self._multi_seed = len(seeds) > 1

    def _rewrite_csv(self, rows: Sequence[Row]) -> None:
        tmp = self.csv_path.with_name(f".{CSV_NAME}.tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(self.columns)
            for row in rows:
                writer.writerow([format_value(row.get(c, "")) for c in self.columns])
        os.replace(tmp, self.csv_path)

    def log(self, rows: Sequence[Row]) -> None:
        """Rows of one or more generations (each with at least seed and env_steps)."""
        for row in rows:
            self._writer.writerow([format_value(row.get(c, "")) for c in self.columns])
        self._csv.flush()
        for row in rows:
            writer = self._tb.get(int(row["seed"]))
            if writer is None:
                continue
            step = int(row["env_steps"])
            for name, value in row.items():
                if name in ("seed", "generation", "env_steps", "eval_env_steps"):
                    continue
                if not math.isfinite(float(value)):
                    continue  # TensorBoard cannot draw it (metrics.csv keeps it)
                if name.startswith("eval_") and not float(row.get("evaluated", 1)):
                    continue  # a baseline's repeated latest evaluation: drawn once already
                at = int(row.get("eval_env_steps", step)) if name.startswith("eval_") else step
                writer.add_scalar(name, float(value), at)
        if self._wandb is not None:  # one W&B step per generation, seeds as key prefixes
            by_generation: dict[tuple[int, bool], dict[str, float]] = {}
            for row in rows:  # the final evaluation's row (same generation) is a step of its own
                prefix = f"seed{int(row['seed'])}/" if self._multi_seed else ""
                at = (int(row["generation"]), bool(row.get("final_eval", False)))
                values = by_generation.setdefault(at, {})
                values.update({prefix + k: float(v) for k, v in row.items() if k != "seed"})
            for values in by_generation.values():
                self._wandb.log(values)

    def flush(self) -> None:
        self._csv.flush()
        for writer in self._tb.values():
            writer.flush()

    def close(self) -> None:
        self._csv.close()
        for writer in self._tb.values():
            writer.close()
        if self._wandb is not None:
            self._wandb.finish()


def _start_wandb(run_dir: Path, kwargs: dict[str, Any]):
    """`wandb.init`, imported only now; a resumed run continues the same W&B run."""
    try:
        import wandb
    except ImportError as e:
        raise ValueError(
            "wandb=true needs the wandb package: pip install wandb (or pip install -e '.[wandb]')"
        ) from e
    id_file = run_dir / "wandb_id.txt"
    if id_file.exists():
        run_id = id_file.read_text().strip()
    else:
        run_id = wandb.util.generate_id()
        id_file.write_text(run_id + "\n")
    return wandb.init(id=run_id, resume="allow", dir=str(run_dir), **kwargs)
