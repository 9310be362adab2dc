"""What a run leaves in its directory, and reads back from it.

  config.yaml   the resolved Config and runner options (`write_run_config`, `read_run_config`:
                read by resume, plot, evaluate and the benchmarks);
  checkpoints/  the whole state of every seed with the metrics rows so far and the run's metadata
                (`save_checkpoint`; `rows_of` turns a restored checkpoint's arrays back into rows;
                `last_complete_checkpoint` is a directory listing, safe at any moment);
  policy/       the deployed actor of every seed, the one `config.spec.policy(state)` names
                (`save_run_policy`, in `cemrl_jax.policy`'s format).

Every write names its operation and path if it fails (`rundir.doing`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import jax
import numpy as np
import yaml

import cemrl_jax
from cemrl_jax.checkpoint import Checkpointer
from cemrl_jax.config import Config
from cemrl_jax.policy import save_policy
from experiments import rundir

CONFIG_FILE = "config.yaml"
CHECKPOINTS_DIR = "checkpoints"
POLICY_DIR = "policy"


def config_to_yaml_dict(config: Config) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in config.to_dict().items()}


def write_run_config(run_dir: Path, config: Config, options) -> None:
    """`<run dir>/config.yaml`: the resolved Config and the runner options (`RunOptions`)."""
    text = yaml.safe_dump(
        {"config": config_to_yaml_dict(config), "runner": options.to_dict()}, sort_keys=False
    )
    tmp = run_dir / f".{CONFIG_FILE}.tmp"
    with rundir.doing("write", run_dir / CONFIG_FILE):
        tmp.write_text(text)
        os.replace(tmp, run_dir / CONFIG_FILE)


def read_run_config(run_dir: str | os.PathLike) -> dict[str, Any]:
    """`{"config": {...}, "runner": {...}}` of a run directory; ValueError if there is none."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        raise ValueError(f"{run_dir} is not a run directory ({CONFIG_FILE} is missing)")
    return yaml.safe_load(path.read_text())


# --- checkpoints ---------------------------------------------------------------------------------


def open_checkpointer(run_dir: Path, options) -> Checkpointer:
    directory = run_dir / CHECKPOINTS_DIR
    with rundir.doing("open the checkpoints folder", directory):
        return Checkpointer(directory, options.keep_checkpoints, options.async_checkpoint)


def last_complete_checkpoint(directory: str | os.PathLike) -> int | None:
    """The newest generation whose checkpoint orbax has finished (renamed from its temporary
    name): a plain directory listing, safe to call at any moment."""
    try:
        names = os.listdir(directory)
    except OSError:
        return None
    done = [int(n) for n in names if n.isdigit() and os.path.isdir(os.path.join(directory, n))]
    return max(done) if done else None


def describe_complete(directory: str | os.PathLike) -> str:
    """Which checkpoint is complete on disk, in words (a signal handler may call this)."""
    complete = last_complete_checkpoint(directory)
    if complete is None:
        return "no checkpoint was completed"
    return f"the last complete checkpoint is generation {complete} in {directory}"


def save_checkpoint(
    checkpointer: Checkpointer,
    generation: int,
    state,
    history: list[dict[str, Any]],
    columns: list[str],
    meta: dict[str, Any],
) -> None:
    """The whole state, with the metrics rows so far (one array per column) and `meta` (the
    run's config, options, seeds, wall time and steps: what a resume reads back), stamped with
    this package's version."""
    arrays = {}
    for col in columns:
        values = [row[col] for row in history]
        arrays[col] = np.asarray(values, np.float64 if col == "wall_time" else None)
    meta = {**meta, "columns": columns, "cemrl_jax": cemrl_jax.__version__}
    with rundir.doing(f"write checkpoint {generation} into", checkpointer.directory):
        checkpointer.save(generation, state, arrays, meta)


def rows_of(arrays: dict[str, np.ndarray], columns: list[str]) -> list[dict[str, Any]]:
    """The metrics rows that `save_checkpoint` stored as `arrays`."""
    num_rows = len(arrays[columns[0]]) if columns else 0
    return [{c: arrays[c][i] for c in columns} for i in range(num_rows)]


# --- the policy ----------------------------------------------------------------------------------


def save_run_policy(
    run_dir: Path, config: Config, trainer, state, seeds: list[int], record: dict[str, Any]
) -> None:
    """`<run dir>/policy/`: the actor `config.spec.policy` names in `state` (every leaf with a
    leading seed axis, in the order of `seeds`), with the physics it was trained on and `record`
    (generation, steps, returns) in its policy.json."""
    host = jax.device_get(config.spec.policy(state))
    by_seed = {s: jax.tree.map(lambda x, i=i: x[i], host) for i, s in enumerate(seeds)}
    info = {
        "env": config.env,
        "backend": config.backend,
        "episode_length": config.episode_length,
        "solver_iterations": config.solver_iterations,
        "solver_ls_iterations": config.solver_ls_iterations,
        "algo": config.algo,
        **record,
    }
    with rundir.doing("save the policy into", run_dir / POLICY_DIR):
        save_policy(run_dir / POLICY_DIR, trainer.actor, by_seed, trainer.obs_size, info)
