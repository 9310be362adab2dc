"""Run several benchmarks side by side on one card: parallel compiles, serial timings.

Every job is a `python -m benchmarks.<script> ...` process started at once. They share a lock file
(`BENCH_LOCK`, see `benchmarks.common.exclusive`): compilation, which needs only the host's cores,
overlaps, while every execution on the GPU that is timed (or that could disturb a timing) holds
the lock, so no two measurements share the card. GPU memory is allocated on demand
(`XLA_PYTHON_CLIENT_PREALLOCATE=false`) so the processes fit together. Each job's output goes to
`<out>/<name>.txt` and its JSON to `<out>/<name>.json`; after `--deadline` seconds the jobs still
running are stopped (what they printed so far is kept).

Keep `--max-parallel` small (default 3). The lock keeps timings off each other's GPU time, but not
off each other's host cores: on 2026-12-13 (H100, 16 cores) thirteen processes at once made the
default critic step read 198 us against 88 us alone, and starved the MJX compiles of the solver
and throughput jobs so that they produced nothing in 8 minutes. Four at once (H200) read 92 us.

    python -m benchmarks.suite --out results/today              # the standard set below
    python -m benchmarks.suite --out out --only flags,solver_hopper
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time

JOBS = {  # name: benchmark module and its arguments (the JSON path is added)
    "flags": ["benchmarks.flags", "--envs", "ant", "--parallel"],
    "solver_hopper": ["benchmarks.mjx_solver", "--envs", "hopper"],
    "solver_halfcheetah": ["benchmarks.mjx_solver", "--envs", "halfcheetah"],
    "throughput_ant": ["benchmarks.throughput", "--envs", "ant", "--seeds", "1",
                       "--pops", "10,100,1000"],
    "throughput_hopper": ["benchmarks.throughput", "--envs", "hopper", "--seeds", "1,10",
                          "--generations", "1", "--repeats", "1", "--no-baseline"],
    "throughput_halfcheetah": ["benchmarks.throughput", "--envs", "halfcheetah", "--seeds",
                               "1,10", "--generations", "1", "--repeats", "1", "--no-baseline"],
    "determinism": ["benchmarks.determinism", "--env", "ant", "--set", "episode_length=200",
                    "total_steps=8000"],
}
STANDARD = tuple(JOBS)  # what runs without --only
JOBS.update({  # long ones, each best run alone (--only NAME)
    "first_look_1M": ["benchmarks.first_look", "--env", "ant", "--total-steps", "1000000",
                      "--seeds", "1"],
    "solver_walker2d": ["benchmarks.mjx_solver", "--envs", "walker2d"],
    # 10 seeds against a floor measured 10 seeds wide, with the per-phase breakdown at 10 seeds
    "throughput_ant_seeds10": ["benchmarks.throughput", "--envs", "ant", "--seeds", "10",
                               "--phase-seeds", "10", "--no-baseline"],
    "throughput_hopper_ls10": ["benchmarks.throughput", "--envs", "hopper", "--seeds", "1,10",
                               "--generations", "1", "--repeats", "1", "--no-baseline",
                               "--set", "solver_ls_iterations=10"],
    "throughput_halfcheetah_ls10": ["benchmarks.throughput", "--envs", "halfcheetah", "--seeds",
                                    "1,10", "--generations", "1", "--repeats", "1",
                                    "--no-baseline", "--set", "solver_ls_iterations=10"],
})
# MuJoCo Warp on the card: the default against physics=warp in each graph mode and with the
# learner options, one process, 1 and 10 seeds (rows per variant; floors and phases are MJX's).
JOBS["throughput_ant_warp"] = [
    "benchmarks.throughput", "--envs", "ant", "--seeds", "1,10", "--generations", "1",
    "--repeats", "1", "--no-baseline", "--variants",
    "default;physics=warp;physics=warp warp_graph_mode=warp_staged;"
    "physics=warp presample_draws=true flat_optimizer=true"]
# Warp's physics step alone against MJX's, each graph mode, at one and ten seeds' play batch.
JOBS["physics_step_ant"] = ["benchmarks.physics", "--envs", "ant", "--no-fidelity",
                            "--graph-modes", "auto,none"]
# The learner steps, XLA's against the hand-written kernels: the floor of both in one process,
# and each one's kernels from a profiler trace, at one and ten seeds.
_XLA = ["actor_step_impl=xla", "critic_step_impl=xla"]
_PALLAS = ["actor_step_impl=pallas", "critic_step_impl=pallas"]
JOBS["floor_learner_kernels"] = ["benchmarks.floor", "--envs", "ant", "--parts", "learner",
                                 "--seeds", "1,10", "--variants",
                                 " ".join(_XLA) + ";" + " ".join(_PALLAS)]
JOBS["trace_learner_xla"] = ["benchmarks.kernel_trace", "--envs", "ant", "--seeds", "1,10",
                             "--steps", "100", "--top", "14", "--set", *_XLA]
JOBS["trace_learner_pallas"] = [*JOBS["trace_learner_xla"][:-2], *_PALLAS]
# ... and in generations at one seed, where their floor is lower: XLA's steps against the
# default (`auto`: the kernels on an NVIDIA Hopper card), two generations each in the shape of a
# 1M-step run's middle and each one's phases (the two train apart, so their generations play
# episodes of other lengths: the gradient phase, a fixed amount of work, is the comparison).
JOBS["throughput_ant_kernels"] = [
    "benchmarks.throughput", "--envs", "ant", "--seeds", "1", "--generations", "2",
    "--repeats", "3", "--no-baseline", "--no-floors", "--variant-phases", "--variants",
    " ".join(_XLA) + ";default"]
# The hopper table (every algorithm, hopper, 200k counted steps, 3 seeds) in invocations of under
# 10 minutes each: one job per algorithm, alone on the card (processes sharing one GPU
# take turns: on 2026-12-14 CEM-TD3 did 62.6k steps in 121 s alone, 98.9k in 410 s beside CEM), so
# each row's wall-clock is its own. Each job stops its run at 500 s and reports the steps reached.
# `--resume` with runs under ./runs (git-ignored, relative to the repository root): running a job
# again on the same machine continues its run. The compilation cache lies there too, so a resumed
# run loads its programs instead of compiling again (the first invocation's compile_s is a real
# compile; the JSON sums compile_s over invocations).
def _hopper_table(runs: str, *settings: str) -> list[str]:
    return ["benchmarks.algorithms", "--env", "hopper", "--seeds", "3", "--total-steps", "200000",
            "--max-parallel", "1", "--deadline", "500", "--runs", runs, "--resume", "--set",
            "solver_ls_iterations=10", *settings,
            f"compile_cache={os.path.abspath(os.path.join(runs, 'xla'))}", "--algos"]


JOBS.update({f"algos_hopper_{algo}": [*_hopper_table("runs/algos"), algo]  # TD3: two calls
             for algo in ("cem_td3", "td3", "cem_ddpg", "erl", "multi_td3", "cem")})
# The learning check of `physics=warp`: CEM and CEM-TD3 rows of the hopper table stepped through
# MuJoCo Warp (the same seeds; their MJX rows are the jobs above), in runs of their own.
JOBS.update({f"algos_hopper_{algo}_warp": [*_hopper_table("runs/algos_warp", "physics=warp"), algo]
             for algo in ("cem_td3", "cem")})
# The learning check of `matmul_precision=float32` (exact float32 matmuls, the reference's
# PyTorch) against the default's TF32: CEM-TD3's row of the hopper table, in runs of its own.
JOBS["algos_hopper_cem_td3_fp32"] = [
    *_hopper_table("runs/algos_fp32", "matmul_precision=float32"), "cem_td3"]


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="directory for the jobs' outputs")
    parser.add_argument("--only", default=",".join(STANDARD),
                        help=f"comma-separated job names, of: {', '.join(JOBS)}")
    parser.add_argument("--deadline", type=float, default=540.0, help="seconds before stopping")
    parser.add_argument("--max-parallel", type=int, default=3, help="jobs running at once")
    parser.add_argument("--extra", nargs="*", default=[],
                        help="extra jobs as name='module arg ...'")
    return parser


def main(argv=None):
    args = make_parser().parse_args(argv)
    jobs = {name: JOBS[name] for name in args.only.split(",") if name}
    for spec in args.extra:
        name, _, command = spec.partition("=")
        jobs[name] = command.split()
    os.makedirs(args.out, exist_ok=True)
    env = {**os.environ, "BENCH_LOCK": os.path.join(args.out, ".bench.lock"),
           "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
    procs, queue = {}, list(jobs.items())
    start = time.monotonic()

    def launch(name, command):
        log = open(os.path.join(args.out, f"{name}.txt"), "w")
        cmd = [sys.executable, "-m", *command, "--json", os.path.join(args.out, f"{name}.json")]
        procs[name] = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT,
                                       start_new_session=True)
        print(f"started {name}: {' '.join(cmd[2:])}", flush=True)

    pending = {}
    while (queue or pending) and time.monotonic() - start < args.deadline:
        while queue and len(pending) < args.max_parallel:
            name, command = queue.pop(0)
            launch(name, command)
            pending[name] = procs[name]
        for name, proc in list(pending.items()):
            if proc.poll() is not None:
                print(f"{name}: exit {proc.returncode} after {time.monotonic() - start:.0f} s",
                      flush=True)
                del pending[name]
        time.sleep(1.0)
    for name, proc in pending.items():
        os.killpg(proc.pid, signal.SIGTERM)
        print(f"{name}: stopped at the deadline ({args.deadline:.0f} s)", flush=True)
    for name, _ in queue:
        print(f"{name}: not started before the deadline", flush=True)
    for proc in pending.values():
        proc.wait()
    ok = not pending and not queue and all(p.returncode == 0 for p in procs.values())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
