"""Every algorithm on one task through the runner: final mean-actor return and wall-clock each.

Each algorithm is one `python -m experiments.run env=<env> algo=<algo> num_seeds=<n> ...` process
(the seeds vmapped in one program), so this measures exactly what users run, one after another.
`--max-parallel N` keeps N running at once: their GPU work does not overlap (processes sharing one
GPU take turns: time-slicing, no MPS; on 2026-12-13 six hopper runs at once on an H200 each ran at
about a sixth of its speed alone), but one's compilation, on the host's cores, overlaps another's
training, so 2 saves about a compile per algorithm. `--parallel` starts all at once. After
`--deadline` seconds a run still going gets SIGTERM (the runner saves and stops after the current
generation) and is reported at the steps it reached.

`--resume` continues, instead of starting again, every run that `--runs` already holds with a
checkpoint (one that a deadline stopped): a budget too long for one job's time limit (TD3 on
hopper needs ~13 minutes for 200k steps on one GPU) finishes over two invocations, as long as
`--runs` persists between them. A run saved with other settings (env, algo, seeds, budget,
`--set`) is refused, not continued. Training seconds add up over the invocations (the runner
keeps the wall-clock of earlier ones); compile seconds are summed over them.

    python -m benchmarks.algorithms --env hopper --seeds 3 --total-steps 200000 --runs out/algos

The table: counted steps reached (mean over seeds), final mean-actor return (mean and std over
seeds: each seed's last evaluation), compile seconds, training seconds, and whether it finished.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import yaml

from benchmarks.common import benchmark_parser

ALGOS = ("cem_td3", "cem_ddpg", "cem", "td3", "multi_td3", "erl")


def logged_device(log_text: str) -> str | None:
    """The card a run's log names (the runner's first line: `... steps | <card> | ~0.52 GiB`)."""
    found = re.search(r" steps \| ([^|]+) \| ~", log_text)
    return found.group(1).strip() if found else None


def summarize(run_dir: str) -> dict:
    """Final per-seed numbers from a run directory's metrics.csv and run.log."""
    out = {}
    log = os.path.join(run_dir, "run.log")
    if os.path.exists(log):
        text = open(log).read()
        if compiles := re.findall(r"compiled in ([\d.]+) s", text):  # one per call (resumes)
            out["compile_s"] = sum(map(float, compiles))
        if device := logged_device(text):
            out["device"] = device
    path = os.path.join(run_dir, "metrics.csv")
    if not os.path.exists(path):
        return out
    last = {}  # seed -> its last row
    curves = {}  # seed -> [[eval_env_steps, eval_return], ...] of the rows that evaluated
    for row in csv.DictReader(open(path)):
        last[row["seed"]] = row
        if row.get("evaluated", "1") not in ("0", "False"):
            curves.setdefault(row["seed"], []).append(
                [float(row["eval_env_steps"]), float(row["eval_return"])])
    if not last:
        return out
    out["curves"] = curves  # seeds evaluate at their own steps (TD3's episodes differ in length)
    returns = np.array([float(r["eval_return"]) for r in last.values()])
    out.update(
        seeds=len(last),
        steps=float(np.mean([float(r["env_steps"]) for r in last.values()])),
        generations=int(max(int(r["generation"]) for r in last.values())),
        return_mean=float(returns.mean()),
        return_std=float(returns.std()),
        train_s=float(max(float(r["wall_time"]) for r in last.values())),
    )
    return out


def make_parser() -> argparse.ArgumentParser:
    parser = benchmark_parser(__doc__, "more key=value for every run")
    parser.add_argument("--env", default="hopper")
    parser.add_argument("--algos", default=",".join(ALGOS))
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--total-steps", type=int, default=200_000)
    parser.add_argument("--runs", default="runs/algorithms", help="where the run directories go")
    parser.add_argument("--parallel", action="store_true", help="all at once")
    parser.add_argument("--max-parallel", type=int, default=1, help="runs at once")
    parser.add_argument("--deadline", type=float, default=float("inf"))
    parser.add_argument("--resume", action="store_true",
                        help="continue the runs in --runs that have a checkpoint")
    return parser


def saved_run(run_dir: str, expected: dict) -> bool:
    """True if `run_dir` holds a checkpointed run of `expected` (config keys -> values) to resume.

    ValueError if it holds a checkpointed run of anything else. `expected` holds Hydra values as
    YAML reads them (`null`, `[400,300]`); keys that are neither Config nor runner fields are not
    compared.
    """
    from cemrl_jax.checkpoint import Checkpointer
    from experiments.checkpoints import read_run_config
    from experiments.resume import config_changes

    checkpoints = os.path.join(run_dir, "checkpoints")
    if not os.path.isdir(checkpoints) or not os.listdir(checkpoints):
        return False
    checkpointer = Checkpointer(checkpoints, async_save=False)
    try:
        if checkpointer.latest() is None:
            return False
    finally:
        checkpointer.close()
    saved = read_run_config(run_dir)
    differ = config_changes({**saved["config"], **saved["runner"]}, expected)
    if differ:
        raise ValueError(f"--resume: {run_dir} holds another run: {', '.join(differ)}; "
                         "remove it or choose another --runs")
    return True


def main(argv=None):
    args = make_parser().parse_args(argv)
    env = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
    start = time.monotonic()
    procs, dirs = {}, {}
    algos = args.algos.split(",")
    width = len(algos) if args.parallel else max(1, args.max_parallel)
    overrides = {k: yaml.safe_load(v) for k, _, v in (p.partition("=") for p in args.set)}
    for algo in algos:
        dirs[algo] = os.path.abspath(os.path.join(args.runs, f"{args.env}-{algo}"))
        expected = {"env": args.env, "algo": algo, "num_seeds": args.seeds,
                    "total_steps": args.total_steps, **overrides}
        if args.resume and saved_run(dirs[algo], expected):
            cmd = [sys.executable, "-m", "experiments.run", f"resume={dirs[algo]}"]
        else:
            cmd = [sys.executable, "-m", "experiments.run", f"env={args.env}", f"algo={algo}",
                   f"num_seeds={args.seeds}", f"total_steps={args.total_steps}",
                   "progress=false", "tensorboard=false", "checkpoint_every=0",
                   f"hydra.run.dir={dirs[algo]}", *args.set]
        while sum(p.poll() is None for p, _ in procs.values()) >= width:  # wait for a slot
            if time.monotonic() - start >= args.deadline:
                break
            time.sleep(1.0)
        if time.monotonic() - start >= args.deadline:
            print(f"{algo}: not started before the deadline", flush=True)
            continue
        os.makedirs(dirs[algo], exist_ok=True)
        out = open(os.path.join(dirs[algo], "stdout.txt"), "w")
        procs[algo] = (subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT),
                       time.monotonic())
        print(f"{'resumed' if 'resume=' in cmd[-1] else 'started'} {algo}", flush=True)
    rows = []
    for algo, (proc, began) in procs.items():
        stopped = _wait(proc, start + args.deadline)
        rows.append({"algo": algo, "finished": not stopped and proc.returncode == 0,
                     "exit": proc.returncode, "process_s": time.monotonic() - began,
                     **summarize(dirs[algo])})
        if not stopped and proc.returncode != 0:  # failed by itself: say why, here
            rows[-1]["error"] = _tail(os.path.join(dirs[algo], "stdout.txt"))
            print(f"{algo} failed (exit {proc.returncode}); its output ends:\n"
                  f"{rows[-1]['error']}", flush=True)
        print(rows[-1], flush=True)
    print(f"env={args.env} seeds={args.seeds} total_steps={args.total_steps} "
          f"at_once={width} set={' '.join(args.set)}")
    print("device: " + ", ".join(sorted({str(r.get("device", "?")) for r in rows})))
    _print_table(rows)
    if args.json:
        json.dump({"rows": rows, "args": vars(args)}, open(args.json, "w"), indent=2,
                  default=str)


def _tail(path: str, lines: int = 15) -> str:
    """The last `lines` lines of a text file ('' if it is missing)."""
    if not os.path.exists(path):
        return ""
    with open(path, errors="replace") as f:
        return "".join(f.readlines()[-lines:]).rstrip()


def _wait(proc, deadline: float) -> bool:
    """Waits for `proc` until `deadline`; then SIGTERM (the runner saves), then SIGKILL.

    Returns True if the deadline stopped it, False if it ended by itself."""
    try:
        proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        return False
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        return True


def _print_table(rows) -> None:
    columns = ["algo", "steps", "return_mean", "return_std", "compile_s", "train_s", "finished"]
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for r in rows:
        cells = []
        for c in columns:
            v = r.get(c, "")
            cells.append(f"{v:.1f}" if isinstance(v, float) else str(v))
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
