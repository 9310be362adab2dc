"""XLA flags and loop unrolling against the floor pieces, each variant in its own process.

XLA flags must be set before JAX starts, so every variant runs `benchmarks.floor` in a fresh
subprocess. The variants keep results unchanged (command buffers replay the same kernels; the
unrolled loop computes the same steps), so the fastest becomes the default.

    python -m benchmarks.flags --envs ant --json out/flags.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

from benchmarks.common import table

COMMAND_BUFFER_ALL = (
    "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE"
    " --xla_gpu_graph_min_graph_size=1"
)
VARIANTS = {  # name: (XLA flags, loop_unroll, parts measured)
    "default": ("", 1, "env,learner"),
    "unroll8": ("", 8, "learner"),
    "cmdbuf_while": (COMMAND_BUFFER_ALL, 1, "env,learner"),
    "cmdbuf_while+unroll8": (COMMAND_BUFFER_ALL, 8, "learner"),
}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", default="ant")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    rows, card = [], "unknown"
    for name in args.variants.split(","):
        flags, unroll, parts = VARIANTS[name]
        with tempfile.NamedTemporaryFile(suffix=".json") as out:
            env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()}
            cmd = [sys.executable, "-m", "benchmarks.floor", "--envs", args.envs,
                   "--loop-unroll", str(unroll), "--parts", parts, "--json", out.name]
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if proc.returncode != 0:
                rows.append({"variant": name, "error": proc.stderr.strip().splitlines()[-1:]})
                print(rows[-1], flush=True)
                continue
            result = json.load(open(out.name))
        for row in result["rows"]:
            rows.append({"variant": name, **row})
            print(rows[-1], flush=True)
        card = result["card"]
    print(f"card: {card}")
    print(table(rows, ["variant", "env", "env_step_ms", "critic_step_us", "actor_step_us",
                       "empty_iter_us", "gen_floor_s", "run_floor_s (1M)", "error"]))
    if args.json:
        json.dump({"card": card, "rows": rows}, open(args.json, "w"), indent=2)


if __name__ == "__main__":
    main()
