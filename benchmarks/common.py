"""Timing helpers shared by the benchmarks: warm-up, median of repeats, the card's name, tables."""

from __future__ import annotations

import datetime
import json
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence

import jax


def card_name() -> str:
    device = jax.devices()[0]
    return f"{device.device_kind} ({device.platform}, jax {jax.__version__})"


def block(tree):
    return jax.block_until_ready(tree)


def timed_compile(fn: Callable, *args) -> tuple[Callable, float]:
    """AOT-compiles `fn` (a jitted function) for `args`; returns (compiled, seconds)."""
    start = time.perf_counter()
    compiled = fn.lower(*args).compile()
    return compiled, time.perf_counter() - start


def median_time(fn: Callable, *args, repeats: int = 5, warmup: int = 1) -> float:
    """Median wall-clock seconds of `fn(*args)` (results blocked on)."""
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
