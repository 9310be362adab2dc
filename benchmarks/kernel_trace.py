"""What the card runs for one learner step: every kernel, its launches and its time, from a trace.

`benchmarks.floor` times a block of critic steps and a block of the vmapped learners' actor
steps; this traces one such block (`jax.profiler`, its Perfetto trace) and splits a step's time
between the kernels the card ran, per kernel name:

  launches/step   how many times a step launched it
  us/step         its time on the card a step (the sum of its launches)
  us/launch       the mean of one launch

and, for the step as a whole, the launches, the time the card was busy and the step's wall time
(the block's first to last kernel, over its steps): what is left of the wall time is the card
waiting between launches. It is how `actor_step_impl=pallas` and `critic_step_impl=pallas` are
held against XLA's steps kernel by kernel:

    python -m benchmarks.kernel_trace --envs ant --seeds 1,10
    python -m benchmarks.kernel_trace --envs ant \
        --set actor_step_impl=pallas critic_step_impl=pallas

On a CPU the trace has no device streams, and the tables say so (only a card's trace counts).
"""

from __future__ import annotations

import gzip
import json
import tempfile
from collections import defaultdict
from pathlib import Path

import jax

from benchmarks.common import (
    benchmark_parser,
    block,
    compiled,
    exclusive,
    header,
    parse_overrides,
    table,
    write_json,
)
from benchmarks.floor import learner_programs
from cemrl_jax import Config
from cemrl_jax.envs import env_from_config, observation_size


def device_kernels(trace: dict) -> list[dict]:
    """The kernel events of a Perfetto/Chrome trace: complete events ("ph": "X") on the streams
    of a device process (process_name "/device:GPU:<n>", thread "Stream #..."). XLA's summary
    lines on the same process ("XLA Ops", "XLA Modules", ...) repeat the kernels, and are left out.
    """
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    devices, streams = set(), set()
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            if str(e.get("args", {}).get("name", "")).startswith("/device:"):
                devices.add(e["pid"])
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "thread_name" and e.get("pid") in devices:
            if str(e.get("args", {}).get("name", "")).startswith("Stream"):
                streams.add((e["pid"], e["tid"]))
    return [e for e in events
            if e.get("ph") == "X" and (e.get("pid"), e.get("tid")) in streams and "dur" in e]


def summarize(kernels: list[dict], steps: int) -> tuple[list[dict], dict]:
    """(per kernel name: launches, us a step, us a launch; longest first), and the step's totals:
    launches, busy us and wall us a step (first kernel's start to last kernel's end / steps)."""
    by_name = defaultdict(list)
    for e in kernels:
        by_name[e["name"]].append(float(e["dur"]))
    rows = sorted(
        ({"kernel": name, "launches/step": len(d) / steps, "us/step": sum(d) / steps,
          "us/launch": sum(d) / len(d)} for name, d in by_name.items()),
        key=lambda r: -r["us/step"],
    )
    if not kernels:
        return rows, {"launches/step": 0.0, "busy_us/step": 0.0, "wall_us/step": 0.0}
    start = min(float(e["ts"]) for e in kernels)
    end = max(float(e["ts"]) + float(e["dur"]) for e in kernels)
    return rows, {
        "launches/step": len(kernels) / steps,
        "busy_us/step": sum(float(e["dur"]) for e in kernels) / steps,
        "wall_us/step": (end - start) / steps,
    }


def read_trace(log_dir: Path) -> dict:
    """The Perfetto trace `jax.profiler.trace(log_dir, create_perfetto_trace=True)` wrote."""
    (path,) = sorted(log_dir.glob("plugins/profile/*/perfetto_trace.json.gz"))[-1:]
    with gzip.open(path, "rt") as f:
        return json.load(f)


def trace_block(fn, args, steps: int, keep: Path | None = None) -> tuple[list[dict], dict]:
    """One call of a compiled block of `steps` steps, traced: `summarize` of its kernels. With
    `keep`, the profiler's files stay there (for Perfetto's UI, or to read again). It compiles
    outside `exclusive()` and runs inside it (`benchmarks.suite` runs jobs side by side)."""
    fn = compiled(fn, *args)
    with tempfile.TemporaryDirectory() as scratch:
        log_dir = Path(keep or scratch)
        with exclusive():
            block(fn(*args))  # warm up outside the trace
            with jax.profiler.trace(str(log_dir), create_perfetto_trace=True):
                block(fn(*args))
        return summarize(device_kernels(read_trace(log_dir)), steps)


def shorten(name: str, width: int = 60) -> str:
    return name if len(name) <= width else name[: width - 3] + "..."


KERNEL_COLUMNS = ["kernel", "launches/step", "us/step", "us/launch"]
TOTAL_COLUMNS = ["env", "seeds", "part", "launches/step", "busy_us/step", "wall_us/step"]


def make_parser():
    parser = benchmark_parser(__doc__)
    parser.add_argument("--envs", default="ant")
    parser.add_argument("--backend", default="mjx")
    parser.add_argument("--seeds", default="1", help="comma-separated num_seeds")
    parser.add_argument("--steps", type=int, default=200, help="steps of the traced block")
    parser.add_argument("--top", type=int, default=12, help="kernels listed per block")
    parser.add_argument("--keep-traces", default=None,
                        help="keep each block's profiler files in a folder of this one")
    return parser


def main(argv=None):
    args = make_parser().parse_args(argv)
    config = Config(**parse_overrides(args.set))
    print(header())
    print("overrides:", " ".join(args.set) or "(none)")
    totals, listings = [], {}
    for name in args.envs.split(","):
        env = env_from_config(config.replace(env=name, backend=args.backend))
        for num_seeds in map(int, args.seeds.split(",")):
            programs = learner_programs(config, observation_size(env), env.action_size,
                                        args.steps, num_seeds)
            for part, (fn, fn_args) in programs.items():
                keep = args.keep_traces and Path(args.keep_traces) / f"{name}-{num_seeds}-{part}"
                rows, total = trace_block(fn, fn_args, args.steps, keep or None)
                totals.append({"env": name, "seeds": num_seeds, "part": part, **total})
                listings[f"{name} {num_seeds} {part}"] = rows
                print(f"\n{name}, {num_seeds} seed(s), {part} step: {len(rows)} kernel names")
                if not rows:
                    print("(no device kernels in the trace: only a card's trace counts)")
                    continue
                shown = [{**r, "kernel": shorten(r["kernel"])} for r in rows[: args.top]]
                print(table(shown, KERNEL_COLUMNS))
    print()
    print(table(totals, TOTAL_COLUMNS))
    write_json(args.json, {"totals": totals, "kernels": listings, "set": args.set})
    return totals, listings


if __name__ == "__main__":
    main()
