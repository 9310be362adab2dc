"""Timing helpers shared by the benchmarks: warm-up, median of repeats, the card's name, tables."""

from __future__ import annotations

import argparse
import contextlib
import datetime
import fcntl
import json
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence

import jax


def benchmark_parser(doc: str, overrides: str | None = "Config overrides key=value"):
    """The arguments every benchmark shares: `--json PATH`, and `--set k=v ...` unless
    `overrides` is None (its text is the help); the script adds its own."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--json", default=None, help="also write the results here")
    if overrides is not None:
        parser.add_argument("--set", nargs="*", default=[], help=overrides)
    return parser


def card_name() -> str:
    device = jax.devices()[0]
    return f"{device.device_kind} ({device.platform}, jax {jax.__version__})"


def block(tree):
    return jax.block_until_ready(tree)


def random_steps(env, batch: int, steps: int, seed: int = 0):
    """(jitted run, initial states): `run(states)` gives the states after `steps` vmapped
    `env.step`s of `batch` worlds under uniform random actions in [-1, 1]."""
    key = jax.random.key(seed)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(key, batch))  # not op by op
    actions = jax.random.uniform(key, (steps, batch, env.action_size), minval=-1, maxval=1)

    @jax.jit
    def run(states):
        return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a), None), states, actions)[0]

    return run, states


def timed_compile(fn: Callable, *args) -> tuple[Callable, float]:
    """AOT-compiles `fn` (a jitted function) for `args`; returns (compiled, seconds)."""
    start = time.perf_counter()
    compiled = fn.lower(*args).compile()
    return compiled, time.perf_counter() - start


_LOCK_DEPTH = [0]  # nesting depth of exclusive() in this process


@contextlib.contextmanager
def exclusive():
    """Holds the GPU alone while timing, when `BENCH_LOCK` names a lock file.

    Benchmarks launched side by side (`benchmarks.suite`) then compile in parallel, on the host's
    cores, but time one at a time, so no measurement shares the card. Without `BENCH_LOCK`: no-op.
    """
    path = os.environ.get("BENCH_LOCK")
    with contextlib.ExitStack() as stack:
        if path and not _LOCK_DEPTH[0]:  # not held by this process yet
            lock = stack.enter_context(open(path, "a"))  # closing it releases the lock
            fcntl.flock(lock, fcntl.LOCK_EX)
        _LOCK_DEPTH[0] += 1
        try:
            yield
        finally:
            _LOCK_DEPTH[0] -= 1


def compiled(fn: Callable, *args) -> Callable:
    """`fn` compiled ahead of time for `args` when it is jitted (compiling needs no lock)."""
    return fn.lower(*args).compile() if hasattr(fn, "lower") else fn


def locked_call(fn: Callable, *args):
    """`fn(*args)`, compiled outside `exclusive()` and run inside it (untimed GPU work)."""
    fn = compiled(fn, *args)
    with exclusive():
        return block(fn(*args))


def median_time(fn: Callable, *args, repeats: int = 5, warmup: int = 1) -> float:
    """Median wall-clock seconds of `fn(*args)` (results blocked on).

    Compiles ahead of time outside `exclusive()`; the warm-up and timed calls run inside it.
    """
    fn = compiled(fn, *args)
    with exclusive():
        for _ in range(warmup):
            block(fn(*args))
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            block(fn(*args))
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def table(rows: Sequence[dict], columns: Sequence[str]) -> str:
    """A Markdown table of `rows` (dicts) over `columns`."""

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        lines.append("| " + " | ".join(fmt(row.get(c, "")) for c in columns) + " |")
    return "\n".join(lines)


def header() -> str:
    flags = os.environ.get("XLA_FLAGS", "")
    return (
        f"card: {card_name()} | host: {platform.node()} | "
        f"date: {datetime.date.today().isoformat()} | XLA_FLAGS: {flags or '(none)'}"
    )


def write_json(path: str | None, payload: dict) -> None:
    if not path:
        return
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump({"card": card_name(), "xla_flags": os.environ.get("XLA_FLAGS", ""), **payload},
                  f, indent=2)


def parse_variants(text: str) -> list[tuple[str, dict]]:
    """`"default;presample_draws=true flat_optimizer=true"` -> [(label, overrides), ...]; a key
    that is not a Config field stops here, before anything compiles."""
    import dataclasses

    from cemrl_jax import Config

    known = {f.name for f in dataclasses.fields(Config)}
    variants = []
    for label in (v.strip() for v in text.split(";")):
        if label:
            changes = {} if label == "default" else parse_overrides(label.split())
            unknown = sorted(set(changes) - known)
            if unknown:
                raise SystemExit(f"--variants {label!r}: unknown Config keys {unknown}")
            variants.append((label, changes))
    if not variants:
        raise SystemExit("--variants names no variant")
    return variants


def parse_overrides(pairs) -> dict:
    """`["episode_length=100", "actor_hidden=[64,64]", "flat_optimizer=true"]` -> typed Config
    overrides (true/false as on the command line of `experiments.run`)."""
    import ast

    out = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        if value.lower() in ("true", "false"):
            out[key] = value.lower() == "true"
            continue
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out
