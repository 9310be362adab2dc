"""`python -m experiments.run env=ant`: train CEM-RL from the command line (Hydra 1.3).

  python -m experiments.run env=ant                       # CEM-TD3 with the paper's settings
  python -m experiments.run env=hopper num_seeds=10       # 10 seeds vmapped in one program
  python -m experiments.run -m env=hopper seed=0,1,2      # a sweep: one run after another
  python -m experiments.run env=toy total_steps=20000     # any cemrl_jax.Config field: key=value
  python -m experiments.run resume=<run dir>              # continue where a run stopped

Hydra stays in this module: it composes `conf/config.yaml` (a group per environment and per
algorithm, the runner options) over every `cemrl_jax.Config` field, and this module turns the
result into a plain `Config` and `RunOptions` for `experiments.runner`. A misspelt key, a wrong
type or an unknown environment is reported in one line, before anything compiles (exit status 2).
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import io
import os
import signal
import sys
from pathlib import Path
from typing import Any

CONF_DIR = Path(__file__).parent / "conf"
GROUPS = ("env", "algo")
DETERMINISTIC_FLAG = "--xla_gpu_deterministic_ops=true"

with contextlib.redirect_stdout(io.StringIO()):  # mujoco prints "Failed to import warp" here
    import cemrl_jax  # noqa: F401
from cemrl_jax import algos  # noqa: E402
from cemrl_jax.config import Config  # noqa: E402
from experiments import rundir  # noqa: E402
from experiments.checkpoints import read_run_config  # noqa: E402
from experiments.checks import check_useful  # noqa: E402
from experiments.compiling import compiling, exit_now  # noqa: E402
from experiments.driver import RunOptions  # noqa: E402
from experiments.progress import quiet_libraries  # noqa: E402
from experiments.runner import EXIT_USAGE, Runner  # noqa: E402

CONFIG_KEYS = tuple(f.name for f in dataclasses.fields(Config))
RUNNER_KEYS = tuple(f.name for f in dataclasses.fields(RunOptions))
KNOWN_KEYS = (*CONFIG_KEYS, *RUNNER_KEYS, "resume")
# Where this process sits in a run of several: given anew by each start, never resumed.
PROCESS_KEYS = ("num_processes", "process_id", "coordinator")


class UsageError(Exception):
    """A mistake on the command line: reported in one line, exit status 2."""


def fail(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(EXIT_USAGE)


def group_options(group: str) -> list[str]:
    """The presets of `group`; for `algo`, every registered algorithm too (a preset is optional)."""
    presets = {p.stem for p in (CONF_DIR / group).glob("*.yaml")}
    if group == "algo":
        presets |= set(algos.names())
    return sorted(presets)


def _did_you_mean(word: str, choices) -> str:
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


# --- checks of the command line, before Hydra ----------------------------------------------------


def _parse_overrides(argv: list[str]):
    """Hydra's own parse of the overrides on the command line, or None if Hydra should judge."""
    from hydra._internal.utils import get_args_parser
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        args, _ = get_args_parser().parse_known_args(argv)
        if args.help or args.hydra_help or args.shell_completion:
            return None
        return OverridesParser.create().parse_overrides(args.overrides)
    except (SystemExit, Exception):  # Hydra reports its own syntax errors
        return None


def check_overrides(argv: list[str]) -> None:
    """Raises UsageError for an unknown key or an environment/algorithm without a preset."""
    overrides = _parse_overrides(argv) or []
    for override in overrides:
        key = override.key_or_group
        if key == "hydra" or key.startswith("hydra.") or key.startswith("hydra/"):
            continue
        if override.is_delete():
            continue
        if key in GROUPS:
            if override.is_sweep_override():
                values = list(override.sweep_string_iterator())
            else:
                values = [override.get_value_element_as_str()]
            available = group_options(key)
            for value in values:
                if value in available:
                    continue
                raise UsageError(
                    f"{key}={value!r} is unknown{_did_you_mean(value, available)}; "
                    f"choose one of: {', '.join(available)}"
                )
        elif key not in KNOWN_KEYS:
            raise UsageError(
                f"unknown key {key!r}{_did_you_mean(key, KNOWN_KEYS)}; the keys are the fields "
                "of cemrl_jax.Config and the runner options (python -m experiments.run --help)"
            )


def _plain_value(overrides, key: str) -> str | None:
    override = overrides.get(key)
    if override is None or override.is_sweep_override() or override.is_delete():
        return None
    value = override.value()
    return None if value is None else str(value)


def run_dir_of(argv: list[str]) -> Path | None:
    """The run directory a single run will use, where the command line names it (resume= or
    hydra.run.dir=); UsageError if it names two different ones."""
    overrides = {o.key_or_group: o for o in (_parse_overrides(argv) or [])}
    resume = _plain_value(overrides, "resume")
    explicit = _plain_value(overrides, "hydra.run.dir")
    if resume is not None and explicit is not None:
        if os.path.realpath(resume) != os.path.realpath(explicit):
            raise UsageError(
                f"resume={resume} continues that run in its own directory; hydra.run.dir={explicit}"
                " would be ignored. To continue a copy elsewhere, copy the directory and resume "
                "the copy"
            )
    return Path(resume or explicit) if (resume or explicit) else None


def run_dir_is_resume(argv: list[str]) -> bool:
    overrides = {o.key_or_group: o for o in (_parse_overrides(argv) or [])}
    return _plain_value(overrides, "resume") is not None


def is_multirun(argv: list[str]) -> bool:
    return any(a in ("-m", "--multirun") for a in argv)


def deterministic_requested(argv: list[str]) -> bool:
    """`deterministic=true` on the command line, or in the config of the run being resumed."""
    overrides = {o.key_or_group: o for o in (_parse_overrides(argv) or [])}
    if "deterministic" in overrides and not overrides["deterministic"].is_sweep_override():
        return overrides["deterministic"].value() is True
    if "resume" in overrides and not overrides["resume"].is_sweep_override():
        with contextlib.suppress(Exception):
            saved = read_run_config(str(overrides["resume"].value()))
            return bool(saved.get("runner", {}).get("deterministic", False))
    return False


def set_deterministic() -> None:
    """Adds --xla_gpu_deterministic_ops=true to XLA_FLAGS; XLA reads them when JAX starts its
    backend, so this must run before the first computation."""
    from jax._src import xla_bridge

    flags = os.environ.get("XLA_FLAGS", "")
    if DETERMINISTIC_FLAG in flags:
        return
    if xla_bridge.backends_are_initialized():
        print(
            "warning: deterministic=true came after JAX started; it has no effect in this process",
            file=sys.stderr,
        )
        return
    os.environ["XLA_FLAGS"] = f"{flags} {DETERMINISTIC_FLAG}".strip()


# --- from Hydra's config to Config and RunOptions ------------------------------------------------


def _coerce_ints(values: dict[str, Any], cls) -> dict[str, Any]:
    """`total_steps=1e6` reads as a float; take it as the integer it names."""
    types = {f.name: str(f.type).removesuffix(" | None") for f in dataclasses.fields(cls)}
    out = dict(values)
    for key, value in values.items():
        if types.get(key) == "int" and isinstance(value, float) and value.is_integer():
            out[key] = int(value)
    return out


def build(values: dict[str, Any], explicit: list[str]) -> tuple[Config, RunOptions, str | None]:
    """Config, RunOptions and the run to resume (or None) from the composed Hydra config.

    With `resume=<run dir>`, the saved config is the base and only the keys given explicitly on
    this command line (`explicit`) change it.
    """
    values = dict(values)
    resume = values.pop("resume", None)
    config_values = {k: v for k, v in values.items() if k not in RUNNER_KEYS}
    runner_values = {k: values[k] for k in RUNNER_KEYS if k in values}
    if resume is not None:
        resume = str(resume)
        saved = read_run_config(resume)
        changed = [k for k in explicit if k != "resume"]
        fixed = [k for k in changed if k in (*GROUPS, "seed", "num_seeds")]
        if fixed:
            raise ValueError(
                f"resume= continues the saved run; {', '.join(fixed)} cannot change "
                "(start a new run instead)"
            )
        config_values = {**saved["config"], **{k: values[k] for k in changed if k in CONFIG_KEYS}}
        saved_runner = {k: v for k, v in saved["runner"].items() if k not in PROCESS_KEYS}
        runner_values = {**saved_runner, **{k: values[k] for k in changed if k in RUNNER_KEYS}}
    config = Config.from_dict(_coerce_ints(config_values, Config))
    options = RunOptions(**_coerce_ints(runner_values, RunOptions))
    return config, options, resume


def validate_job(values: dict[str, Any], explicit: list[str]) -> None:
    """What a job checks before it compiles, without building its environment's trainer."""
    config, _, _ = build(values, explicit)
    check_useful(config)


def train(cfg) -> None:
    """Hydra's task: one run in Hydra's output directory (the run directory itself on resume)."""
    status = _train(cfg)
    if status != 0:
        sys.exit(status)


def _train(cfg) -> int:
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    hydra_cfg = HydraConfig.get()
    values = OmegaConf.to_container(cfg, resolve=True)
    explicit = [o.key_or_group for o in (_parse_overrides(list(hydra_cfg.overrides.task)) or [])]
    quiet_libraries()
    try:
        config, options, resume = build(values, explicit)
        if options.deterministic:
            set_deterministic()
        options.join_processes()  # before anything touches a device
        run_dir = Path(resume) if resume is not None else Path(hydra_cfg.runtime.output_dir)
        runner = Runner(config, options, run_dir, resume=resume is not None)
    except ValueError as e:
        fail(str(e))
    except rundir.FileSystemError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(rundir.EXIT_IO)
    return runner.run_and_close()


def _register_hydra() -> None:
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    # A field some algorithm sets is None here ("not set"): Config then takes the chosen
    # algorithm's default, or its own, unless a preset or the command line gives a value.
    set_by_algorithms = {key for name in algos.names() for key in algos.get(name).defaults}
    defaults = {}
    for field in dataclasses.fields(Config):
        value = None if field.name in set_by_algorithms else field.default
        defaults[field.name] = list(value) if isinstance(value, tuple) else value
    store = ConfigStore.instance()
    store.store(name="cemrl_config", node=defaults)
    presets = {p.stem for p in (CONF_DIR / "algo").glob("*.yaml")}
    for name in algos.names():  # an algorithm registered without a preset file gets `algo: name`
        if name not in presets:
            store.store(group="algo", name=name, node={"algo": name}, package="_global_")

    def seeds(seed, num_seeds):
        return f"seed{seed}" if num_seeds == 1 else f"seed{seed}-{seed + num_seeds - 1}"

    OmegaConf.register_new_resolver("cemrl_seeds", seeds, replace=True)
    OmegaConf.register_new_resolver(
        "cemrl_run_dir", lambda resume, default: resume if resume else default, replace=True
    )
    OmegaConf.register_new_resolver(
        "cemrl_output_subdir", lambda resume: None if resume else ".hydra", replace=True
    )


def main(argv: list[str] | None = None) -> None:
    status = 0
    try:
        _main(argv)
    except KeyboardInterrupt:  # Ctrl-C while setting up or compiling, or a second Ctrl-C
        print("interrupted; the checkpoints written so far are intact", file=sys.stderr)
        status = 128 + signal.SIGINT
    except SystemExit as e:
        status = e.code
    if compiling():  # not waiting for a background compile that nothing needs any more
        exit_now(status)
    if status:
        sys.exit(status)


def _main(argv: list[str] | None) -> None:
    import hydra

    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("--help", "-h") for a in argv):
        from experiments.cli_help import help_text

        print(help_text())
        return
    try:
        check_overrides(argv)
        run_dir = None if is_multirun(argv) else run_dir_of(argv)
    except UsageError as e:
        fail(str(e))
    quiet_libraries()
    _register_hydra()
    if is_multirun(argv):  # every job's config, before the first job starts
        from experiments.sweep import check_sweep

        try:
            check_sweep(argv, CONF_DIR, validate_job, UsageError)
        except UsageError as e:
            fail(str(e))
    elif run_dir is not None and (run_dir.is_dir() or not run_dir_is_resume(argv)):
        try:  # held until the process ends, before Hydra writes into the directory
            rundir.acquire(run_dir)
        except ValueError as e:
            fail(str(e))
        except rundir.FileSystemError as e:
            print(f"error: {e}", file=sys.stderr)
            sys.exit(rundir.EXIT_IO)
    if deterministic_requested(argv):
        set_deterministic()
    sys.argv = [sys.argv[0], *argv]
    hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")(train)()


if __name__ == "__main__":
    main()
