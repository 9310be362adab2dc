"""XLA flags, loop unrolling and a flat optimizer against the floor pieces, a process each.

XLA flags must be set before JAX starts, so every variant runs `benchmarks.floor` in a fresh
subprocess. The variants keep results unchanged (command buffers replay the same kernels; the
unrolled loop computes the same steps; `flat_optimizer` runs the same elementwise Adam), so the
fastest becomes the default. `--parallel` starts every variant at once: they compile side by side
and time one at a time (`BENCH_LOCK`, see benchmarks.common.exclusive).

    python -m benchmarks.flags --envs ant --json out/flags.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

from benchmarks.common import benchmark_parser, table

COMMAND_BUFFER_ALL = (
    "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE"
    " --xla_gpu_graph_min_graph_size=1"
)
VARIANTS = {  # name: (XLA flags, loop_unroll, Config overrides, parts measured)
    "default": ("", 1, [], "env,learner"),
    "unroll8": ("", 8, [], "learner"),
    "flat_opt": ("", 1, ["flat_optimizer=True"], "learner"),
    "cmdbuf_while": (COMMAND_BUFFER_ALL, 1, [], "env,learner"),
    "cmdbuf_while+unroll8": (COMMAND_BUFFER_ALL, 8, [], "learner"),
    "cmdbuf_while+unroll8+flat_opt": (COMMAND_BUFFER_ALL, 8, ["flat_optimizer=True"], "learner"),
}


def make_parser() -> argparse.ArgumentParser:
    parser = benchmark_parser(__doc__, "Config overrides for every variant")
    parser.add_argument("--envs", default="ant")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--parallel", action="store_true", help="start all variants at once")
    return parser


def main(argv=None):
    args = make_parser().parse_args(argv)
    names = args.variants.split(",")
    lock = os.environ.get("BENCH_LOCK") or os.path.join(tempfile.gettempdir(), "bench.lock")
    procs = {}
    for name in names:
        flags, unroll, overrides, parts = VARIANTS[name]
        out = tempfile.NamedTemporaryFile(suffix=".json", delete=False).name
        env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()}
        if args.parallel:
            env.update(BENCH_LOCK=lock, XLA_PYTHON_CLIENT_PREALLOCATE="false")
        cmd = [sys.executable, "-m", "benchmarks.floor", "--envs", args.envs,
               "--loop-unroll", str(unroll), "--parts", parts, "--json", out]
        if overrides or args.set:
            cmd += ["--set", *args.set, *overrides]
        log = tempfile.TemporaryFile("w+")  # a file, not a pipe: parallel children never block
        proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
        procs[name] = (proc, out, log)
        if not args.parallel:
            proc.wait()
    rows, card = [], "unknown"
    for name in names:
        proc, out, log = procs[name]
        proc.wait()
        if proc.returncode != 0:
            log.seek(0)
            rows.append({"variant": name, "error": log.read().strip().splitlines()[-1:]})
            print(rows[-1], flush=True)
            continue
        result = json.load(open(out))
        for row in result["rows"]:
            rows.append({**row, "variant": name})
            print(rows[-1], flush=True)
        card = result["card"]
    print(f"card: {card}")
    print(table(rows, ["variant", "env", "env_step_ms", "critic_step_us", "actor_step_us",
                       "empty_iter_us", "gen_floor_s", "run_floor_s (1M)", "error"]))
    if args.json:
        json.dump({"card": card, "rows": rows}, open(args.json, "w"), indent=2)


if __name__ == "__main__":
    main()
