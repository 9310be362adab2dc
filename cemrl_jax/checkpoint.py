"""Checkpoints of a whole training state (orbax); the trained policy is `cemrl_jax.policy`'s.

A checkpoint is one orbax step directory `<directory>/<generation>/` with two items:
  arrays  every array leaf of the state, in `jax.tree` order, plus any extra arrays (the runner
          stores the metrics so far there);
  meta    JSON: each leaf's path, shape and dtype, and the caller's metadata (config, seeds, ...).
Leaves are stored by position, so any pytree works (flax dataclasses, `None` fields such as the
critic of `algo=cem`, typed PRNG keys, which are stored as their key data). Restoring checks the
saved paths, shapes and dtypes against the state the current config would build *before* reading
any array, and names every leaf that differs.

Orbax writes a checkpoint into `<generation>.orbax-checkpoint-tmp-*` and renames it when complete
(an atomic rename on a local disk), so a process killed mid-write leaves a temporary directory that
is never listed as a checkpoint, and is removed the next time a `Checkpointer` opens the directory.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

FORMAT_VERSION = 1
PyTree = Any


class CheckpointMismatch(ValueError):
    """The checkpoint is readable but its leaves differ from the state the config builds."""


class CheckpointDamaged(ValueError):
    """A file of the checkpoint cannot be read (truncated, emptied, missing); `path` names it."""

    def __init__(self, generation: int, path: Path, reason: str):
        self.generation, self.path, self.reason = generation, path, reason
        super().__init__(f"checkpoint {generation} is damaged: {path}: {reason}")


def _ignore_closed_loop_callbacks() -> None:
    """A failed read leaves tensorstore callbacks aimed at orbax's closed event loop; Python
    reports each one as an 'unraisable' RuntimeError. Drop those (the failure itself is raised)."""
    import sys

    previous = sys.unraisablehook
    if getattr(previous, "_cemrl_filter", False):
        return

    def hook(unraisable):
        if isinstance(unraisable.exc_value, RuntimeError) and "Event loop is closed" in str(
            unraisable.exc_value
        ):
            return
        previous(unraisable)

    hook._cemrl_filter = True
    sys.unraisablehook = hook


@dataclass(frozen=True)
class Restored:
    state: PyTree  # like the target, placed with each target leaf's sharding where it has one
    arrays: dict[str, np.ndarray]  # the extra arrays passed to `save`
    meta: dict[str, Any]  # the metadata passed to `save`
    generation: int


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _host_copy(x) -> np.ndarray:
    """A host copy that shares no memory with a device buffer (which may later be donated)."""
    if _is_key(x):
        x = jax.random.key_data(x)
    return np.array(x, copy=True)


def _leaf_specs(state: PyTree) -> list[dict[str, Any]]:
    """Path, shape, dtype (and PRNG implementation) of each leaf, for `meta`."""
    specs = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]:
        spec = {"path": jax.tree_util.keystr(path).lstrip("."), "shape": list(leaf.shape)}
        if _is_key(leaf):
            spec["dtype"] = str(leaf.dtype)  # e.g. key<fry>; stored as its uint32 key data
        else:
            spec["dtype"] = np.dtype(leaf.dtype).name
        specs.append(spec)
    return specs


def _shape_errors(saved: list[dict], expected: list[dict]) -> list[str]:
    saved_by_path = {s["path"]: s for s in saved}
    expected_by_path = {s["path"]: s for s in expected}
    errors = []
    for path, spec in expected_by_path.items():
        old = saved_by_path.get(path)
        if old is None:
            errors.append(f"{path} is not in the checkpoint")
        elif old["shape"] != spec["shape"] or old["dtype"] != spec["dtype"]:
            errors.append(
                f"{path}: checkpoint has {old['dtype']}{old['shape']}, "
                f"this config needs {spec['dtype']}{spec['shape']}"
            )
    errors += [
        f"{p} is in the checkpoint but not in this config"
        for p in saved_by_path
        if p not in expected_by_path
    ]
    return errors


class Checkpointer:
    """Saves and restores a training state under `directory`, keeping the last `max_to_keep`.

    `save` copies the state to host memory before returning (so the caller may donate the device
    buffers at once) and, with `async_save`, writes in a background thread; call `wait` or
    `close` before the process exits.
    """

    def __init__(self, directory: str | os.PathLike, max_to_keep: int = 3, async_save: bool = True):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = Path(directory).absolute()
        # In a run of several processes, this process writes alone (host copies of the whole
        # state, `distributed.to_host`), without waiting for the others at orbax's barriers.
        me = jax.process_index()
        alone = ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me})
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep,
            enable_async_checkpointing=async_save,
            cleanup_tmp_directories=True,  # remove what a killed process left half-written
            create=True,
            **({"multiprocessing_options": alone} if jax.process_count() > 1 else {}),
        )
        self._manager = ocp.CheckpointManager(
            self.directory, options=options, item_names=("arrays", "meta")
        )
        # Orbax removes the leftovers in the background (and waits before its first save); wait
        # now, so that the directory holds complete checkpoints only once this returns.
        await_cleanup = getattr(self._manager, "_maybe_await_cleanup_tmp_directory", None)
        if await_cleanup is not None:
            await_cleanup()

    def all(self) -> list[int]:
        """Generations of the complete checkpoints, oldest first."""
        self._manager.reload()
        return sorted(self._manager.all_steps())

    def latest(self) -> int | None:
        steps = self.all()
        return steps[-1] if steps else None

    def save(
        self,
        generation: int,
        state: PyTree,
        arrays: dict[str, np.ndarray] | None = None,
        meta: dict[str, Any] | None = None,
    ) -> None:
        ocp = self._ocp
        leaves = [_host_copy(x) for x in jax.tree.leaves(state)]
        payload = {"state": {f"{i:05d}": x for i, x in enumerate(leaves)}}
        if arrays:
            payload["extra"] = {k: np.array(v, copy=True) for k, v in arrays.items()}
        full_meta = {
            "format": FORMAT_VERSION,
            "generation": int(generation),
            "leaves": _leaf_specs(state),
            "user": meta or {},
        }
        self._manager.save(
            int(generation),
            args=ocp.args.Composite(
                arrays=ocp.args.StandardSave(payload), meta=ocp.args.JsonSave(full_meta)
            ),
            force=True,
        )

    def read_meta(self, generation: int | None = None) -> dict[str, Any]:
        """The metadata of a checkpoint (the latest by default), without reading its arrays.

        Raises CheckpointDamaged, naming the file, if it cannot be read."""
        generation = self._resolve(generation)
        ocp = self._ocp
        path = self.directory / str(generation) / "meta" / "metadata"
        try:
            restored = self._manager.restore(
                generation, args=ocp.args.Composite(meta=ocp.args.JsonRestore())
            )
            meta = restored.meta
            if not isinstance(meta, dict) or not {"leaves", "user"} <= set(meta):
                raise ValueError("not the metadata of a checkpoint")
        except Exception as e:  # noqa: BLE001 - orbax raises many kinds; all mean unreadable
            reason = str(e) or type(e).__name__
            if not path.is_file():
                reason = "missing"
            raise CheckpointDamaged(generation, path, reason) from e
        return meta

    def restore(self, target: PyTree, generation: int | None = None) -> Restored:
        """Restores into the structure of `target` (arrays or `jax.ShapeDtypeStruct`s).

        A target leaf with a `sharding` (a sharded array, or `distributed.sharded_shapes`) gets
        its array placed so, whatever the devices that saved it (checkpoints hold host copies);
        the other leaves go to the default device.

        Raises CheckpointMismatch (a ValueError), naming the leaves, if the checkpoint's leaves
        differ in path, shape or dtype from `target`'s, e.g. because the config changes the size
        of the replay buffer; CheckpointDamaged, naming the file, if one cannot be read.
        """
        generation = self._resolve(generation)
        meta = self.read_meta(generation)
        saved, expected = meta["leaves"], _leaf_specs(target)
        errors = _shape_errors(saved, expected)
        if errors:
            shown = "; ".join(errors[:6]) + ("; ..." if len(errors) > 6 else "")
            raise CheckpointMismatch(
                f"checkpoint {self.directory / str(generation)} does not fit this config: {shown}"
            )
        ocp = self._ocp
        _ignore_closed_loop_callbacks()  # before the read: a failing one's callbacks come at once
        try:
            restored = self._manager.restore(
                generation, args=ocp.args.Composite(arrays=ocp.args.StandardRestore())
            )
            stored = restored.arrays["state"]
            if sorted(stored) != [f"{i:05d}" for i in range(len(saved))]:
                raise ValueError("the stored leaves are not those its metadata lists")
        except Exception as e:  # noqa: BLE001 - orbax/tensorstore raise many kinds
            raise self._damaged(generation, saved, e) from e
        payload = restored.arrays
        target_leaves, treedef = jax.tree.flatten(target)
        leaves = []
        for i, leaf in enumerate(target_leaves):
            value = np.asarray(stored[f"{i:05d}"])
            sharding = getattr(leaf, "sharding", None)  # where the target says, else the default
            if not isinstance(sharding, jax.sharding.Sharding):
                sharding = None
            if _is_key(leaf):
                impl = leaf.dtype._impl  # the PRNG implementation of the target's key dtype
                key = jax.random.wrap_key_data(value, impl=impl)
                leaves.append(key if sharding is None else jax.device_put(key, sharding))
            else:
                leaves.append(jax.device_put(value, sharding))
        extra = {k: np.asarray(v) for k, v in payload.get("extra", {}).items()}
        state = jax.tree.unflatten(treedef, leaves)
        return Restored(state=state, arrays=extra, meta=meta["user"], generation=generation)

    def _damaged(self, generation: int, leaves: list[dict], error: Exception) -> CheckpointDamaged:
        """Which file of the arrays item failed, as precisely as the error tells."""
        arrays = self.directory / str(generation) / "arrays"
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        index_file = arrays / "_METADATA"
        try:
            json.loads(index_file.read_text())
        except (OSError, ValueError) as e:
            why = "missing" if not index_file.exists() else f"not valid JSON ({e})"
            return CheckpointDamaged(generation, index_file, why)
        match = re.search(r"state\.(\d{5})", reason)
        if match and int(match.group(1)) < len(leaves):
            index = int(match.group(1))
            reason = f"leaf {index} ({leaves[index]['path']}) cannot be read: {reason}"
        return CheckpointDamaged(generation, arrays, reason)

    def _resolve(self, generation: int | None) -> int:
        if generation is None:
            generation = self.latest()
            if generation is None:
                raise ValueError(f"no complete checkpoint in {self.directory}")
        return generation

    def wait(self) -> None:
        """Blocks until a background save has finished."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.close()
