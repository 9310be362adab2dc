"""What `resume=` restores, and what it refuses.

`restore_newest_intact` walks the checkpoints from the newest down and restores the first one that
reads back: a damaged one (a truncated array file, an emptied `_METADATA`, a cut `meta/metadata`)
is skipped with a message naming its file, and moved to `<run dir>/damaged_checkpoints/` once an
older one has restored (so the generations it held are trained and saved again). A checkpoint that
reads but does not fit the config stops the resume, naming the changed keys and the leaves that
differ: only then is the config blamed.

`check_fixed_keys` refuses a change, on resume, of a key that the saved state cannot absorb even
where the state's shapes do not show it (the population's size and make-up, the task);
`restore_run` puts both together for a run: its seeds and fixed keys checked, its changes named.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cemrl_jax.checkpoint import CheckpointDamaged, Checkpointer, CheckpointMismatch, Restored

log = logging.getLogger("experiments")

# Keys a resumed run keeps: the state's shapes catch buffer_size, the networks and num_seeds; these
# change the run without changing a shape (CEM's state is its mean and variance, whatever pop_size).
FIXED_ON_RESUME = (
    "algo",
    "env",
    "backend",
    "physics",
    "pop_size",
    "num_learners",
    "num_elites",
    "antithetic",
    "elitism",
    "importance_mixing",
    "action_noise",
)
DAMAGED_DIR = "damaged_checkpoints"


def _norm(value):
    return list(value) if isinstance(value, tuple | list) else value


def config_changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """`"key old -> new"` for every key of `new` that `old` holds with another value."""
    return [
        f"{k} {_norm(old[k])!r} -> {_norm(v)!r}"
        for k, v in new.items()
        if k in old and _norm(old[k]) != _norm(v)
    ]


def check_fixed_keys(saved: dict[str, Any], new: dict[str, Any]) -> None:
    """ValueError naming every FIXED_ON_RESUME key whose value differs from the saved run's."""
    changed = config_changes(saved, {k: new[k] for k in FIXED_ON_RESUME if k in new})
    if changed:
        raise ValueError(
            f"resume= continues the saved run, which cannot change {', '.join(changed)} "
            "(the population and the task are part of what was trained); start a new run instead"
        )


def restore_run(
    run_dir: Path, checkpointer: Checkpointer, abstract, config: dict[str, Any], seeds: list[int]
) -> tuple[Restored, list[str]]:
    """The newest checkpoint of `run_dir` that this run (`config`, as a dict, and `seeds`) can
    continue, and the config's changes from the saved one ("key old -> new")."""
    if checkpointer.latest() is None:
        raise ValueError(f"resume={run_dir}: no complete checkpoint in {checkpointer.directory}")

    def check_meta(saved):
        check_fixed_keys(saved["config"], config)
        if saved["seeds"] != seeds:
            raise ValueError(f"cannot resume: the run trains seeds {saved['seeds']}, not {seeds}")

    def changes_from(saved):
        return config_changes(saved["config"], config)

    restored = restore_newest_intact(checkpointer, abstract, check_meta, changes_from)
    return restored, changes_from(restored.meta)


def restore_newest_intact(
    checkpointer: Checkpointer,
    abstract,
    check_meta: Callable[[dict[str, Any]], None],
    changes: Callable[[dict[str, Any]], list[str]],
) -> Restored:
    """The newest checkpoint that restores into `abstract`.

    check_meta(user metadata) raises ValueError for a checkpoint this run cannot continue (other
    seeds, a fixed key changed); changes(user metadata) lists "key old -> new", named if the
    state does not fit.
    """
    steps = checkpointer.all()
    skipped: list[CheckpointDamaged] = []
    for generation in reversed(steps):
        try:
            meta = checkpointer.read_meta(generation)
            check_meta(meta["user"])
            restored = checkpointer.restore(abstract, generation)
        except CheckpointDamaged as e:
            older = "an older one" if generation != steps[0] else "none older"
            log.warning(
                f"warning: skipping checkpoint {generation}: {e.path}: {e.reason} (trying {older})"
            )
            skipped.append(e)
            continue
        except CheckpointMismatch as e:
            changed = changes(meta["user"])
            hint = f" (changed: {', '.join(changed)})" if changed else ""
            raise ValueError(f"cannot resume with this config{hint}: {e}") from None
        _move_aside(checkpointer, skipped)
        return restored
    reasons = "; ".join(f"{e.generation}: {e.path}: {e.reason}" for e in skipped)
    raise ValueError(f"resume: no checkpoint in {checkpointer.directory} can be read ({reasons})")


def _move_aside(checkpointer: Checkpointer, skipped: list[CheckpointDamaged]) -> None:
    if not skipped:
        return
    target_root = Path(checkpointer.directory).parent / DAMAGED_DIR
    target_root.mkdir(exist_ok=True)
    for e in skipped:
        source = Path(checkpointer.directory) / str(e.generation)
        target, n = target_root / str(e.generation), 1
        while target.exists():
            target, n = target_root / f"{e.generation}.{n}", n + 1
        shutil.move(str(source), str(target))
        log.warning(f"moved the damaged checkpoint {e.generation} to {target}")
    checkpointer.all()  # orbax forgets the moved steps
