"""Is a run bit-for-bit reproducible on this device, and what does `deterministic=true` cost?

Runs the same seed twice in one process and compares every leaf of the final state and the
metrics, first with XLA's default ops and then (in a fresh process, since XLA flags are read at
start-up) with `--xla_gpu_deterministic_ops=true`; each variant also times its run.

    python -m benchmarks.determinism --env ant --set episode_length=200 total_steps=8000
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import jax
import numpy as np

from benchmarks.common import benchmark_parser, card_name, exclusive, parse_overrides, table
from cemrl_jax import Config, make_train

FLAG = "--xla_gpu_deterministic_ops=true"


def one_variant(config: Config) -> dict:
    train = jax.jit(make_train(config))
    key = jax.random.PRNGKey(0)  # raw uint32 key: the state converts to NumPy as is
    start = time.perf_counter()
    compiled = train.lower(key).compile()
    compile_s = time.perf_counter() - start
    results, times = [], []
    with exclusive():
        for _ in range(2):
            start = time.perf_counter()
            out = jax.block_until_ready(compiled(key))
            times.append(time.perf_counter() - start)
            results.append(jax.tree.map(np.asarray, out))
    a, b = (jax.tree.leaves(r) for r in results)
    mismatched = sum(not np.array_equal(x, y, equal_nan=True) for x, y in zip(a, b, strict=True))
    return {"compile_s": compile_s, "run_s": min(times), "leaves": len(a),
            "mismatched_leaves": mismatched, "bitwise_equal": mismatched == 0}


def make_parser() -> argparse.ArgumentParser:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--env", default="ant")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    return parser


def main(argv=None):
    args = make_parser().parse_args(argv)
    config = Config(env=args.env, **parse_overrides(args.set))
    if args.child:
        print(json.dumps(one_variant(config)))
        return
    rows = []
    for label, flags in (("default", ""), ("deterministic", FLAG)):
        env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()}
        cmd = [sys.executable, "-m", "benchmarks.determinism", "--child", "--env", args.env,
               "--set", *args.set]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            rows.append({"variant": label, "error": proc.stderr.strip().splitlines()[-1:]})
        else:
            rows.append({"variant": label, **json.loads(proc.stdout.strip().splitlines()[-1])})
        print(rows[-1], flush=True)
    base = next((r["run_s"] for r in rows if r["variant"] == "default" and "run_s" in r), None)
    for r in rows:
        if base and "run_s" in r:
            r["x_default"] = r["run_s"] / base
    print(f"card: {card_name()} | env: {args.env} | overrides: {' '.join(args.set)}")
    print(table(rows, ["variant", "compile_s", "run_s", "x_default", "bitwise_equal",
                       "mismatched_leaves", "leaves", "error"]))
    if args.json:
        with tempfile.NamedTemporaryFile("w", delete=False) as f:
            json.dump({"card": card_name(), "rows": rows}, f, indent=2)
        os.replace(f.name, args.json)


if __name__ == "__main__":
    main()
