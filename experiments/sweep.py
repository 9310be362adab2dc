"""A Hydra sweep (`-m`) checked whole before its first job starts.

Hydra composes a job's config only when the job starts, so a bad value in the last job of a sweep
would surface after the others have trained (hours, with real budgets). `check_sweep` expands the
sweep as Hydra's basic sweeper does (the product of the comma-separated values), composes every
job's config with Hydra's compose API and builds its `Config` and `RunOptions`, so each job's
values are validated (types, ranges, combinations) up front.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path


class SweepError(Exception):
    pass


def sweep_jobs(argv: list[str]) -> list[list[str]]:
    """The override list of every job of the sweep, in Hydra's order."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra._internal.utils import get_args_parser
    from hydra.core.override_parser.overrides_parser import OverridesParser

    args, _ = get_args_parser().parse_known_args(argv)
    overrides = OverridesParser.create().parse_overrides(args.overrides)
    overrides = [o for o in overrides if not o.get_key_element().startswith("hydra")]
    return [job for batch in BasicSweeper.split_arguments(overrides, None) for job in batch]


def check_sweep(argv: list[str], conf_dir: Path, build: Callable, error=ValueError) -> int:
    """Raises `error` naming the first job whose config is invalid; returns the number of jobs."""
    from hydra import compose, initialize_config_dir
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf

    jobs = sweep_jobs(argv)
    parser = OverridesParser.create()
    with initialize_config_dir(config_dir=str(conf_dir), version_base="1.3"):
        for number, job in enumerate(jobs):
            try:
                cfg = compose(config_name="config", overrides=job)
                values = OmegaConf.to_container(cfg, resolve=True)
                explicit = [o.key_or_group for o in parser.parse_overrides(job)]
                build(values, explicit)
            except Exception as e:  # noqa: BLE001 - Hydra's and Config's errors alike
                raise error(
                    f"job {number} of the sweep ({' '.join(job)}): {e}; no job was started"
                ) from None
    return len(jobs)
