"""The paper's Tables 1-2 and learning curves: run a plan, resume it, collect it, write the report.

A plan is a list of (environment, algorithm) runs with one seed count and budget (the paper: ten
seeds vmapped in one program, 1M counted steps). Each run is one `python -m experiments.run
env=<env> algo=<algo> num_seeds=<n> total_steps=<steps>` in `--runs/<env>-<algo>`, one after another
(processes sharing a GPU take turns). A run that is done (every seed has its final-evaluation row)
is skipped; one that a `--deadline` stopped (SIGTERM: the runner writes a checkpoint) is resumed by
the next call, so a 1M-step run finishes over several calls on the same machine; the stopped run's
line says what it has left at the pace of its last 20 generations (`pace`: the slowest seed's
generations to go, times a generation's seconds). After every run, `--results/<env>-<algo>.json`
holds its final scores per seed, mean, std and median, each seed's curve, the card, the commit,
compile and training seconds, and `--results/<env>-<algo>/` a copy of the run's `config.yaml` and
`metrics.csv`, from which the report draws its figures (run directories need not travel), and of its
`run.log`. Each environment's runs get its `ENV_SETTINGS` (swimmer: `backend=generalized`; hopper,
halfcheetah, walker2d: `solver_ls_iterations=10`); a `--set` of the same key wins.

    python -m benchmarks.reproduce --stage 1 --deadline 540         # CEM-TD3 and CEM, 5 envs
    python -m benchmarks.reproduce --stage 2                          # TD3
    python -m benchmarks.reproduce --stage 3                          # CEM-DDPG, multi-TD3, ERL
    python -m benchmarks.reproduce --stage 4                          # the ablations
    python -m benchmarks.reproduce --report                           # REPRODUCTION.md + figures
    python -m benchmarks.reproduce --algos cem_td3 --envs ant --seeds 5 --first-seed 5  # a part

A cell whose ten seeds do not fit one job's time limit runs in parts of disjoint seeds
(`--first-seed`: its run and results are named `<env>-<run>-s<first seed>`); the report merges
the parts of a cell, which must share their settings and budget.

The ablations of the paper's appendices are runs named `<algo>+<variant>`: `+im` importance
mixing, `+an` action noise, `+relu` a ReLU actor (`VARIANTS`); stage 4 is CEM-TD3 with each, CEM
with importance mixing, and CEM with a ReLU actor on swimmer (the paper's Appendix F).

`--report` writes `REPRODUCTION.md` from the results folder (no run needed): Table 1 (CEM, TD3,
multi-actor TD3, CEM-TD3), Table 2 (ERL, CEM-DDPG, CEM-TD3) and the ablation tables (the
paper's Tables 3-4 and CEM's ablations) with the paper's figures beside ours; the ordering
checks the paper's claims rest on (CEM-TD3 >= TD3, CEM-TD3 >> CEM, CEM-TD3's spread against
TD3's) and each ablation's change, per environment; one figure per environment
(`experiments.plot`), and one per ablation group where its runs exist. Brax scores are not on
the Gym scale: compare orderings and gaps, not values.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from benchmarks.algorithms import _tail, _wait, saved_run, summarize
from experiments.plot import RUN_FILES  # what the figures read of a run directory

ENVS = ("halfcheetah", "hopper", "walker2d", "swimmer", "ant")
# The paper's order of work: what the speed work lets us afford first.
ALGOS = ("cem", "td3", "multi_td3", "cem_td3", "erl", "cem_ddpg")
# The paper's ablations (Appendix B: importance mixing, C: action noise, F: a ReLU actor): a run
# named "<algo>+<variant>" is that algorithm with the variant's settings.
VARIANTS = {
    "im": ("importance_mixing=true",),
    "an": ("action_noise=true",),
    "relu": ("actor_activation=relu",),
}
STAGES = {
    1: ("cem_td3", "cem"),
    2: ("td3",),
    3: ("cem_ddpg", "multi_td3", "erl"),
    4: ("cem_td3+im", "cem_td3+an", "cem_td3+relu", "cem+im", "cem+relu"),
}
# Runs the paper shows on some environments only (Appendix F: CEM's ReLU actor on swimmer).
RUN_ENVS = {"cem+relu": ("swimmer",)}
TABLES = {
    "Table 1": ("cem", "td3", "multi_td3", "cem_td3"),
    "Table 2": ("erl", "cem_ddpg", "cem_td3"),
    "Table 3: importance mixing (Appendix B)": ("cem_td3", "cem_td3+im"),
    "Table 4: action noise and a ReLU actor (Appendices C, F)": (
        "cem_td3", "cem_td3+an", "cem_td3+relu"),
    "CEM's ablations (Appendices B, F; the paper shows them as curves only)": (
        "cem", "cem+im", "cem+relu"),
}
NAMES = {"cem": "CEM", "td3": "TD3", "multi_td3": "multi-actor TD3", "cem_td3": "CEM-TD3",
         "erl": "ERL", "cem_ddpg": "CEM-DDPG", "cem_td3+im": "CEM-TD3 + IM",
         "cem_td3+an": "CEM-TD3 + AN", "cem_td3+relu": "CEM-TD3, ReLU actor",
         "cem+im": "CEM + IM", "cem+relu": "CEM, ReLU actor"}
# Figures: a folder under the results' figures/ -> the runs drawn together, one PNG per
# environment ("": the algorithms of Tables 1-2; the others where an ablation of theirs ran).
FIGURE_GROUPS = {
    "": ALGOS,
    "importance_mixing": ("cem_td3", "cem_td3+im", "cem", "cem+im"),
    "action_noise_relu": ("cem_td3", "cem_td3+an", "cem_td3+relu", "cem", "cem+relu"),
}
# What the paper concludes of each ablation (its Appendices B, C and F).
PAPER_VERDICTS = {
    "cem_td3+im": "importance mixing has a limited impact on CEM-TD3",
    "cem_td3+an": "no conclusive evidence that action noise improves CEM-TD3",
    "cem_td3+relu": "tanh often gives significantly stronger performance than ReLU",
    "cem+im": (
        "importance mixing brings CEM some minor instability and no clear gain, and lowers its "
        "performance on halfcheetah, swimmer and walker2d"
    ),
    "cem+relu": "a ReLU actor costs CEM 60% on swimmer",
}
# Changes the paper gives in its text only (Appendix F, of CEM on swimmer).
PAPER_CHANGES = {"cem+relu": {"swimmer": -0.60}}
# Where a Brax task is known to differ from the Gym task the paper ran, in a way that moves its
# scores: the claims section says so beside that environment's orderings.
TASK_DIFFERENCES = {
    "ant": "Brax's ant lets only its feet touch the floor (Gym's: every geom), so a sagging "
           "ant's torso sinks through it and ends the episode; of CEM's first population 4 of 36 "
           "samples stay up for 1000 steps on Brax, 24 of 36 on Gym's Ant-v2 observations "
           "(`python -m benchmarks.ant_contacts`; benchmarks/RESULTS.md, 2026-12-22 (e))",
}
# Pourchot & Sigaud (ICLR 2019), Tables 1 and 2: (mean, "Var." as printed, median), 10 seeds,
# 1M steps, Gym MuJoCo v2.
PAPER = {
    "cem": {"halfcheetah": (2940, "12%", 3045), "hopper": (1055, "1.3%", 1040),
            "walker2d": (928, "5.4%", 934), "swimmer": (351, "2.7%", 361),
            "ant": (487, "6.7%", 506)},
    "td3": {"halfcheetah": (9630, "2.1%", 9606), "hopper": (3355, "5.1%", 3626),
            "walker2d": (3808, "8.9%", 3882), "swimmer": (63, "14%", 47),
            "ant": (4027, "10%", 4587)},
    "multi_td3": {"halfcheetah": (9662, "2.8%", 9710), "hopper": (2056, "20%", 2376),
                  "walker2d": (3934, "4.1%", 3954), "swimmer": (76, "14%", 60),
                  "ant": (3567, "22%", 3911)},
    "cem_td3": {"halfcheetah": (10725, "3.7%", 11539), "hopper": (3613, "2.9%", 3722),
                "walker2d": (4711, "3.3%", 4637), "swimmer": (75, "15%", 62),
                "ant": (4251, "5.9%", 4310)},
    "erl": {"halfcheetah": (8684, "1.5%", 8675), "hopper": (2288, "10.5%", 2267),
            "walker2d": (2188, "15%", 2338), "swimmer": (350, "2.41%", 360),
            "ant": (3716, "18.1%", 4240)},
    "cem_ddpg": {"halfcheetah": (11035, "2.7%", 11276), "hopper": (3444, "1.6%", 3499),
                 "walker2d": (2865, "7.6%", 2958), "swimmer": (268, "12%", 279),
                 "ant": (2170, "52%", 3574)},
    # Appendix tables 3 and 4. They print CEM-TD3's halfcheetah median as 11147, Tables 1-2 as
    # 11539; the CEM-TD3 columns here show the latter.
    "cem_td3+im": {"halfcheetah": (10601, "4.9%", 11539), "hopper": (3589, "1.2%", 3616),
                   "walker2d": (4420, "2.3%", 4468), "swimmer": (117, "11%", 135),
                   "ant": (4235, "7.8%", 4013)},
    "cem_td3+an": {"halfcheetah": (11006, "2.7%", 11086), "hopper": (3541, "5.7%", 3761),
                   "walker2d": (4542, "5.7%", 4392), "swimmer": (74, "15%", 62),
                   "ant": (3711, "7.9%", 3604)},
    "cem_td3+relu": {"halfcheetah": (10267, "3.7%", 10133), "hopper": (3604, "2.6%", 3716),
                     "walker2d": (4311, "7.5%", 4534), "swimmer": (118, "21%", 114),
                     "ant": (2264, "16%", 2499)},
}
FAR_BETTER = 1.5  # "CEM-TD3 >> CEM": at least this ratio of mean final scores
# Settings every run of an environment gets (a `--set` of the same key wins). Swimmer exists on
# Brax's generalized backend only. Hopper, halfcheetah and walker2d load MJX's solver with their
# XML's 50 line-search iterations; 10 is 2.2-2.9x faster and as close to a converged solver on
# every state checked (benchmarks/RESULTS.md, `benchmarks.mjx_solver`).
ENV_SETTINGS = {
    "swimmer": ("backend=generalized",),
    "hopper": ("solver_ls_iterations=10",),
    "halfcheetah": ("solver_ls_iterations=10",),
    "walker2d": ("solver_ls_iterations=10",),
}
# What a physics setting changes, and the evidence that the runs using it are the paper's task;
# the report prints the entry of every setting that one of its runs used (the key of `key=value`).
SETTING_EVIDENCE = {
    "backend": "`backend=generalized`: Brax implements swimmer on its generalized backend only.",
    "solver_ls_iterations": "`solver_ls_iterations=10`: MJX's Newton solver stops its line "
                            "search after 10 iterations instead of the XML's 50; hopper's step "
                            "2.8x faster (H100) with results identical to a converged solver's on "
                            "every state checked, halfcheetah's 2.9x (H100) and walker2d's 2.2x "
                            "(CPU) exactly as close to a converged solver as the XML's limits "
                            "(`python -m benchmarks.mjx_solver`; benchmarks/RESULTS.md, "
                            "2026-12-13 (b), 2026-12-14 (a) and (b)).",
    "physics": "`physics=warp`: MuJoCo Warp steps the task instead of MJX's JAX code, with Brax's "
               "reset, reward and observations. Over 1000 steps at `solver_ls_iterations=10` its "
               "state equals MJX's to float32 rounding on hopper (qpos mean difference 1.1e-8, "
               "max 4.8e-7) and differs by 3.4e-5 mean, 0.014 max on walker2d, as at the XML's "
               "limits; CEM trained on hopper with it (200k steps, 3 seeds, CPU) makes the same "
               "run as with MJX's physics, final returns 1032.5 ± 20.9 both (`python -m "
               "benchmarks.physics`; benchmarks/RESULTS.md, 2026-12-16, 2026-12-21, 2026-12-24).",
}


# --- running ------------------------------------------------------------------------------------


def final_scores(run_dir: Path) -> dict[str, float]:
    """Seed -> its final score: the final-evaluation row's return, else the seed's last row's."""
    path = run_dir / "metrics.csv"
    if not path.exists():
        return {}
    last, final = {}, {}
    for row in csv.DictReader(open(path)):
        last[row["seed"]] = float(row["eval_return"])
        if row.get("final_eval") in ("1", "True"):
            final[row["seed"]] = float(row["eval_return"])
    return {seed: final.get(seed, value) for seed, value in last.items()}


def is_done(run_dir: Path, seeds: int) -> bool:
    """Every seed has its final-evaluation row: the run reached its budget."""
    path = run_dir / "metrics.csv"
    if not path.exists():
        return False
    finals = {r["seed"] for r in csv.DictReader(open(path)) if r.get("final_eval") in ("1", "True")}
    return len(finals) >= seeds


def split_run(name: str) -> tuple[str, str | None]:
    """"cem_td3+im" -> ("cem_td3", "im"); "cem" -> ("cem", None). Unknown parts: SystemExit."""
    algo, _, variant = name.partition("+")
    if algo not in ALGOS:
        raise SystemExit(f"reproduce: unknown algorithm {algo!r} in {name!r}; the algorithms "
                         f"are {', '.join(ALGOS)}")
    if variant and variant not in VARIANTS:
        raise SystemExit(f"reproduce: unknown variant {variant!r} in {name!r}; the variants "
                         f"are {', '.join(VARIANTS)}")
    return algo, variant or None


def settings(args, env: str, name: str = "") -> list[str]:
    """The `key=value` a run of `env` gets beyond env/algo/seeds/budget: the environment's
    `ENV_SETTINGS` and the run's variant (`VARIANTS`) whose key `--set` does not give, then
    `--set` itself."""
    variant = split_run(name)[1] if name else None
    given = {p.partition("=")[0] for p in args.set}
    own = ENV_SETTINGS.get(env, ()) + VARIANTS.get(variant, ())
    return [p for p in own if p.partition("=")[0] not in given] + list(args.set)


def command(args, env: str, name: str, run_dir: Path) -> list[str]:
    """The runner's command line for one run: fresh, or `resume=` if it holds a checkpoint."""
    algo = split_run(name)[0]
    extra = settings(args, env, name)
    expected = {"env": env, "algo": algo, "seed": args.first_seed, "num_seeds": args.seeds,
                "total_steps": args.total_steps,
                **{k: yaml.safe_load(v) for k, _, v in (p.partition("=") for p in extra)}}
    if saved_run(str(run_dir), expected):
        return [sys.executable, "-m", "experiments.run", f"resume={run_dir}"]
    return [sys.executable, "-m", "experiments.run", f"env={env}", f"algo={algo}",
            f"seed={args.first_seed}", f"num_seeds={args.seeds}",
            f"total_steps={args.total_steps}", "progress=false",
            "tensorboard=false", f"checkpoint_every={args.checkpoint_every}",
            f"hydra.run.dir={run_dir}", *extra]


def _relative(path: Path) -> str:
    """`path` relative to the working directory where it lies below it (results travel)."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


LAUNCHES = "launches.txt"  # in a run directory: one line per launch, "<date> <commit> <how>"


def head_commit() -> str | None:
    """`$CEMRL_COMMIT` if set (a copy of the tree sent to another machine may carry no git
    history, or a stale one), else the checkout's short commit, else None."""
    if os.environ.get("CEMRL_COMMIT"):
        return os.environ["CEMRL_COMMIT"][:7]
    git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return git.stdout.strip() or None


def record_launch(run_dir: Path, how: str) -> None:
    """Append this launch (`how`: started | resumed) to the run's launch record, with the date and
    the commit that trains it."""
    with open(run_dir / LAUNCHES, "a") as f:
        f.write(f"{datetime.date.today().isoformat()} {head_commit() or '-'} {how}\n")


def trained_by(run_dir: Path, previous: Path) -> tuple[str | None, str | None]:
    """(commits, date) of the code that trained a run: its launches' distinct commits in order
    ("a1b2c3d, e4f5a6b" for a run resumed under a newer commit) and the first launch's date.
    Without a launch record, an earlier collection's values (`previous`, the results JSON) stand;
    without either, today's checkout and date."""
    record = run_dir / LAUNCHES
    lines = record.read_text().splitlines() if record.is_file() else []
    launches = [f for f in map(str.split, lines) if len(f) == 3]  # date, commit, how
    if launches:
        commits = dict.fromkeys(commit for _, commit, _ in launches if commit != "-")
        return ", ".join(commits) or None, launches[0][0]
    if previous.is_file():
        old = json.loads(previous.read_text())
        return old.get("commit"), old.get("date")
    return head_commit(), datetime.date.today().isoformat()


def part_name(args, env: str, name: str) -> str:
    """A run's directory and results name: `<env>-<name>`, `-s<first seed>` after it for a part
    of a cell that starts at another seed than 0 (`--first-seed`)."""
    return f"{env}-{name}" + (f"-s{args.first_seed}" if args.first_seed else "")


def collect(args, env: str, name: str, run_dir: Path) -> dict:
    """`--results/<part name>.json`: what the report reads of one run."""
    algo, variant = split_run(name)
    scores = final_scores(run_dir)
    values = np.array(list(scores.values()), float)
    summary = summarize(str(run_dir))
    out = Path(args.results)
    part = part_name(args, env, name)
    commit, date = trained_by(run_dir, out / f"{part}.json")
    # The curves travel with the results: a copy of the run's config and metrics (small), from
    # which the report draws its figures on any machine, and its log (the card, the launches),
    # from which `benchmarks.run_profile` splits its time into rollouts and gradient steps.
    copy = out / part
    copy.mkdir(parents=True, exist_ok=True)
    for file in (*RUN_FILES, "run.log"):
        if (run_dir / file).is_file():
            shutil.copyfile(run_dir / file, copy / file)
    result = {
        "env": env, "algo": algo, "run": name, "variant": variant, "seeds": len(scores),
        "total_steps": args.total_steps, "set": settings(args, env, name),
        "done": is_done(run_dir, args.seeds),
        "final_scores": scores,
        "mean": float(values.mean()) if len(values) else None,
        "std": float(values.std()) if len(values) else None,
        "median": float(np.median(values)) if len(values) else None,
        "curves": summary.get("curves", {}), "device": summary.get("device"),
        "compile_s": summary.get("compile_s"), "train_s": summary.get("train_s"),
        "steps": summary.get("steps"), "commit": commit, "date": date,
        "run_dir": _relative(run_dir), "first_seed": args.first_seed, "parts": [part],
    }
    (out / f"{part}.json").write_text(json.dumps(result, indent=1))
    return result


def pace(run_dir: Path, total_steps: int, window: int = 20) -> str | None:
    """What a stopped run has left, at the pace of its last `window` generations: the counted
    steps of its seeds and, for those short of `total_steps`, the generations and seconds to go,
    set by the seed that needs the most generations (a vmapped run lasts as long as its slowest
    seed). A seed gains its own steps a generation (the sum of its episodes' lengths); a
    generation takes the median of the window's times. None: no generation logged yet."""
    metrics = run_dir / "metrics.csv"
    if not metrics.is_file():
        return None
    by_seed: dict[str, list[tuple[int, float, float]]] = {}
    with open(metrics) as f:
        for r in csv.DictReader(f):
            if r.get("final_eval") not in ("1", "True"):
                by_seed.setdefault(r["seed"], []).append(
                    (int(r["generation"]), float(r["env_steps"]), float(r["wall_time"])))
    if not by_seed:
        return None
    # One row a generation, in order (a run resumed from an earlier checkpoint logs some again).
    by_seed = {seed: sorted({g: (g, s, w) for g, s, w in rows}.values())
               for seed, rows in by_seed.items()}
    last = {seed: rows[-1][1] for seed, rows in by_seed.items()}
    low, high = min(last.values()), max(last.values())
    text = (f"counted steps per seed {low:,.0f} to {high:,.0f} "
            f"({low / total_steps:.0%} to {high / total_steps:.0%} of {total_steps:,})")
    to_go = {}  # seed -> (generations to go, steps a generation)
    for seed, rows in by_seed.items():
        (g0, s0, _), (g1, s1, _) = rows[-(window + 1):][0], rows[-1]
        if s1 < total_steps and g1 > g0:
            rate = (s1 - s0) / (g1 - g0)
            to_go[seed] = (np.ceil((total_steps - s1) / rate) if rate > 0 else np.inf, rate)
    if not to_go:
        return text
    seed = max(to_go, key=lambda k: to_go[k][0])
    generations, rate = to_go[seed]
    rows = by_seed[seed][-(window + 1):]  # the seeds of a vmapped run share their wall times
    per_generation = float(np.median(
        [(b[2] - a[2]) / (b[0] - a[0]) for a, b in zip(rows[:-1], rows[1:], strict=True)]))
    return (f"{text}; to go at the last {window} generations' pace: ~{generations:,.0f} "
            f"generations (seed {seed}: {rate:,.0f} steps a generation) x {per_generation:.1f} s "
            f"= ~{generations * per_generation:,.0f} s (less once finished seeds retire)")


def plan(args) -> list[tuple[str, str]]:
    """The (run name, environment) pairs to run, in order: each run name (`--algos`, else the
    `--stage`s') on each of `--envs` that the paper runs it on. Every name is checked first."""
    names = args.algos.split(",") if args.algos else [a for s in args.stage for a in STAGES[s]]
    for name in names:
        split_run(name)
    for key in ("seed", "num_seeds", "total_steps"):
        if any(p.partition("=")[0] == key for p in args.set):
            flag = {"seed": "--first-seed", "num_seeds": "--seeds"}.get(key, "--total-steps")
            raise SystemExit(f"reproduce: --set {key}=... : give it as {flag} (it names the run)")
    return [(name, env) for name in names for env in args.envs.split(",")
            if env in RUN_ENVS.get(name, (env,))]


def run_plan(args) -> list[dict]:
    start = time.monotonic()
    results = []
    for name, env in plan(args):
        run_dir = Path(args.runs).resolve() / part_name(args, env, name)
        if is_done(run_dir, args.seeds):
            print(f"{env} {name}: done", flush=True)
            results.append(collect(args, env, name, run_dir))
            continue
        if time.monotonic() - start >= args.deadline:
            print(f"{env} {name}: not started before the deadline", flush=True)
            continue
        cmd = command(args, env, name, run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        how = "resumed" if "resume=" in cmd[-1] else "started"
        record_launch(run_dir, how)
        print(f"{env} {name}: {how}", flush=True)
        env_vars = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
        with open(run_dir / "stdout.txt", "a") as out:
            proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env_vars)
            stopped = _wait(proc, start + args.deadline)
        signalled = proc.returncode in (128 + signal.SIGTERM, 128 + signal.SIGINT)
        if not stopped and signalled:  # stopped from outside: it saved, the next call resumes
            print(f"{env} {name}: stopped by a signal (exit {proc.returncode})", flush=True)
        elif not stopped and proc.returncode != 0:
            print(f"{env} {name} failed (exit {proc.returncode}):\n"
                  f"{_tail(str(run_dir / 'stdout.txt'))}", flush=True)
        result = collect(args, env, name, run_dir)
        print(f"{env} {name}: {'done' if result['done'] else 'stopped'}, "
              f"{result['seeds']} seeds, mean {result['mean']}", flush=True)
        left = None if result["done"] else pace(run_dir, args.total_steps)
        if left:
            print(f"{env} {name}: {left}", flush=True)
        results.append(result)
    return results


# --- the report ---------------------------------------------------------------------------------


def load_results(folder: Path) -> dict[tuple[str, str], dict]:
    """(env, run name) -> the run's results (a run name is its algorithm, "+variant" if any);
    the parts of one cell (`--first-seed`: runs of other seeds, the same settings) as one."""
    cells: dict[tuple[str, str], list[dict]] = {}
    for path in sorted(folder.glob("*-*.json")):
        r = json.loads(path.read_text())
        r.setdefault("parts", [path.stem])
        cells.setdefault((r["env"], r.get("run") or r["algo"]), []).append(r)
    for parts in cells.values():
        parts.sort(key=lambda r: r.get("first_seed", 0))
    return {key: merge_parts(parts) if len(parts) > 1 else parts[0]
            for key, parts in cells.items()}


def merge_parts(parts: list[dict]) -> dict:
    """One cell's results from runs of disjoint seeds with the same settings and budget."""
    first, names = parts[0], [p["parts"][0] for p in parts]
    for p in parts[1:]:
        for key in ("set", "total_steps"):
            if p[key] != first[key]:
                raise SystemExit(f"reproduce: {names[0]} and {p['parts'][0]} are parts of one cell "
                                 f"with another {key}: {first[key]} against {p[key]}")
    scores, curves = {}, {}
    for p in parts:
        shared = sorted(set(scores) & set(p["final_scores"]), key=int)
        if shared:
            raise SystemExit(f"reproduce: seeds {', '.join(shared)} are in more than one of "
                             f"{', '.join(names)}")
        scores.update(p["final_scores"])
        curves.update(p["curves"])
    values = np.array(list(scores.values()), float)

    def joined(key):  # each part's value once, in order ("a, b" values split into their items)
        items = (item for p in parts if p.get(key) for item in str(p[key]).split(", "))
        return ", ".join(dict.fromkeys(items)) or None

    def total(key):
        found = [p[key] for p in parts if p.get(key) is not None]
        return float(sum(found)) if found else None

    counted = [p for p in parts if p.get("steps") is not None and p.get("seeds")]
    return {
        **first, "seeds": len(scores), "done": all(p["done"] for p in parts),
        "final_scores": dict(sorted(scores.items(), key=lambda kv: int(kv[0]))),
        "mean": float(values.mean()) if len(values) else None,
        "std": float(values.std()) if len(values) else None,
        "median": float(np.median(values)) if len(values) else None, "curves": curves,
        "device": joined("device"), "commit": joined("commit"),
        "date": min((p["date"] for p in parts if p.get("date")), default=None),
        "compile_s": total("compile_s"), "train_s": total("train_s"),
        "steps": (sum(p["steps"] * p["seeds"] for p in counted) / sum(p["seeds"] for p in counted)
                  if counted else None),  # the mean over the seeds that logged a row
        "run_dir": ", ".join(run_dirs(p)[0] for p in parts),
        "run_dirs": [run_dirs(p)[0] for p in parts], "parts": names,
    }


def run_dirs(result: dict) -> list[str]:
    """The run directories of a result, one per part (a merged cell's, or a run's own)."""
    return result.get("run_dirs") or [result.get("run_dir", "")]


def _ours(r: dict | None) -> str:
    if r is None or r.get("mean") is None:
        return "pending"
    spread = r["std"] / abs(r["mean"]) if r["mean"] else float("nan")
    done = "" if r["done"] else (", stopped" if r.get("steps") is None
                                 else f", stopped at {r['steps']:,.0f} steps")
    return (f"{r['mean']:.0f} ± {r['std']:.0f} ({spread:.1%}), median {r['median']:.0f} "
            f"[{r['seeds']} seeds, {card(r.get('device'))}{done}]")


def card(device: str | None) -> str:
    """A short name of the device a run ran on: "H100 80GB HBM3", "CPU", "?"."""
    if not device:
        return "?"
    if ", " in device:  # the cards of a cell's parts
        return ", ".join(dict.fromkeys(card(d) for d in device.split(", ")))
    return "CPU" if device.lower().startswith("cpu") else device.removeprefix("NVIDIA ")


def _seconds(value) -> str:
    return "—" if value is None else f"{float(value):.0f}"


def runs_table(results: dict) -> list[str]:
    """One row per run: where and how it ran (settings beyond env/algo/seeds/budget)."""
    rows = ["| environment | algorithm | seeds | card | settings | compile s | train s | "
            "counted steps | commit | date |", "|" + " --- |" * 10]
    for (env, algo), r in sorted(results.items()):
        steps = "—" if r.get("steps") is None else f"{r['steps']:,.0f}"
        parts = len(r.get("parts") or ())
        seeds = f"{r['seeds']} ({parts} runs)" if parts > 1 else str(r["seeds"])
        rows.append(f"| {env} | {NAMES.get(algo, algo)} | {seeds} | {card(r.get('device'))} "
                    f"| {' '.join(r.get('set') or []) or '—'} | {_seconds(r.get('compile_s'))} | "
                    f"{_seconds(r.get('train_s'))} | {steps} | {r.get('commit') or '—'} | "
                    f"{r.get('date') or '—'} |")
    return rows


def settings_evidence(results: dict) -> list[str]:
    """The `SETTING_EVIDENCE` entry of every setting some run used, in that dict's order."""
    keys = {item.split("=", 1)[0] for r in results.values() for item in r.get("set") or ()}
    return [text for key, text in SETTING_EVIDENCE.items() if key in keys]


def _paper(name: str, env: str) -> str:
    if env in PAPER_CHANGES.get(name, {}):
        base = NAMES[split_run(name)[0]]
        return f"{PAPER_CHANGES[name][env]:+.0%} against {base} (its text; curves only)"
    if name not in PAPER:
        return "curves only"
    mean, var, median = PAPER[name][env]
    return f"{mean} ({var}), median {median}"


def _cells(results: dict, name: str, env: str) -> str:
    """One run's two cells of a table row: ours, then the paper's."""
    if env not in RUN_ENVS.get(name, (env,)):
        return "not in the plan | not in the paper"
    return f"{_ours(results.get((env, name)))} | {_paper(name, env)}"


def _change(new: float, base: float) -> str:
    return f"{(new - base) / abs(base):+.1%}" if base else "n/a"


def _our_change(ours: dict, base: dict, base_name: str) -> tuple[str, str]:
    """Our mean against the base run's: relative, unless the base's mean is within one standard
    deviation of 0 over its seeds (a percentage of it would be noise), then the difference;
    with the note that says so."""
    new, old = ours["mean"], base["mean"]
    if abs(old) <= (base.get("std") or 0.0):
        return f"{new - old:+.0f}", f", a difference: {base_name}'s mean is within one std of 0"
    return _change(new, old), ""


def ablations(results: dict, env: str) -> list[str]:
    """Each ablation of `env` against its base algorithm: the relative change of the mean
    final score, ours beside the paper's (where the paper prints one)."""
    lines = []
    for name in STAGES[4]:
        if env not in RUN_ENVS.get(name, (env,)):
            continue
        base = split_run(name)[0]
        if name in PAPER:
            p_new, p_base = PAPER[name][env][0], PAPER[base][env][0]
            paper = f"paper: {_change(p_new, p_base)} ({p_new} vs {p_base})"
        elif env in PAPER_CHANGES.get(name, {}):
            paper = f"paper: {PAPER_CHANGES[name][env]:+.0%} (its text)"
        else:
            paper = "paper: curves only"
        ours, theirs = results.get((env, name)), results.get((env, base))
        if ours and theirs and ours.get("mean") is not None and theirs.get("mean") is not None:
            change, note = _our_change(ours, theirs, NAMES[base])
            value = f"{change} ({ours['mean']:.0f} vs {theirs['mean']:.0f}{note}; {paper})"
        else:
            value = f"pending ({paper})"
        lines.append(f"{NAMES[name]} vs {NAMES[base]}: {value}")
    return lines


def _paper_mean_spread(algo: str, env: str) -> tuple[float, float]:
    """The paper's mean final score and its "Var." column as a fraction (std / mean)."""
    mean, var, _ = PAPER[algo][env]
    return float(mean), float(var.rstrip("%")) / 100


def orderings(results: dict, env: str) -> list[str]:
    """The paper's claims on `env`: ours said to hold, fail, or wait for its runs, each beside
    what the paper's own Table 1 says of it on that environment."""
    def mean(algo):
        r = results.get((env, algo))
        return None if r is None or r.get("mean") is None else r

    def verdict(holds: bool) -> str:
        return "holds" if holds else "does not hold"

    (p_cem_td3, p_cem_td3_spread), (p_td3, p_td3_spread), (p_cem, _) = (
        _paper_mean_spread(a, env) for a in ("cem_td3", "td3", "cem"))
    paper_ge = f"paper: {verdict(p_cem_td3 >= p_td3)} ({p_cem_td3:.0f} vs {p_td3:.0f})"
    paper_spread = (f"paper: {'<=' if p_cem_td3_spread <= p_td3_spread else '>'} "
                    f"({p_cem_td3_spread:.1%} vs {p_td3_spread:.1%})")
    paper_far = (f"paper: {verdict(p_cem_td3 >= FAR_BETTER * p_cem)} "
                 f"({p_cem_td3:.0f} vs {p_cem:.0f})")
    cem_td3, td3, cem = mean("cem_td3"), mean("td3"), mean("cem")
    lines = []
    if cem_td3 and td3:
        holds = cem_td3["mean"] >= td3["mean"]
        lines.append(f"CEM-TD3 >= TD3: {verdict(holds)} "
                     f"({cem_td3['mean']:.0f} vs {td3['mean']:.0f}; {paper_ge})")
        ours = cem_td3["std"] / max(abs(cem_td3["mean"]), 1e-9)
        theirs = td3["std"] / max(abs(td3["mean"]), 1e-9)
        lines.append(f"CEM-TD3's spread {'<=' if ours <= theirs else '>'} TD3's "
                     f"({ours:.1%} vs {theirs:.1%}; {paper_spread})")
    else:
        lines.append(f"CEM-TD3 >= TD3: pending ({paper_ge})")
    if cem_td3 and cem:
        ratio = cem_td3["mean"] / cem["mean"] if cem["mean"] > 0 else float("inf")
        lines.append(f"CEM-TD3 >> CEM (x{FAR_BETTER}): {verdict(ratio >= FAR_BETTER)} "
                     f"({cem_td3['mean']:.0f} vs {cem['mean']:.0f}; {paper_far})")
    else:
        lines.append(f"CEM-TD3 >> CEM: pending ({paper_far})")
    return lines


def report(results: dict, figures: list[str], ablation_figures: dict | None = None) -> str:
    """REPRODUCTION.md's text. `figures`: the main figures' paths; `ablation_figures`: a
    FIGURE_GROUPS folder -> its figures' paths."""
    # Each card once, also those of a cell merged from parts on several devices ("a, b").
    cards = sorted({card(d) for r in results.values() if r.get("device")
                    for d in r["device"].split(", ")})
    out = [
        "# Reproduction: the paper's Tables 1-2 on Brax",
        "",
        "Generated by `python -m benchmarks.reproduce --report` from the results folder. Ours: "
        "mean ± std over seeds of the final score (the final mean actor's evaluation, "
        "`final_eval` rows), std / |mean| in parentheses, the median, the seeds and whether the "
        "run reached its budget. Paper: Pourchot & Sigaud (ICLR 2019), Gym MuJoCo v2, its "
        "\"Var.\" column as printed. Brax scores are on another scale: what must match is the "
        "ordering and the gaps.",
        "",
        f"Cards: {', '.join(cards) if cards else 'none yet'}.",
    ]
    for title, algos in TABLES.items():
        out += ["", f"## {title}", "",
                "| environment | " + " | ".join(f"{NAMES[a]} (ours) | {NAMES[a]} (paper)"
                                                for a in algos) + " |",
                "| --- |" + " --- | --- |" * len(algos)]
        for env in ENVS:
            cells = [_cells(results, a, env) for a in algos]
            out.append(f"| {env} | " + " | ".join(cells) + " |")
    out += ["", "## The paper's claims, per environment", ""]
    for env in ENVS:
        known = [f"Brax against Gym: {TASK_DIFFERENCES[env]}"] if env in TASK_DIFFERENCES else []
        out.append(f"- **{env}**: " + "; ".join([*orderings(results, env), *known]))
    out += ["", "## The ablations, per environment", "",
            "The change of the mean final score against the same algorithm without the "
            "ablation. The paper concludes: "
            + "; ".join(f"{NAMES[n]}: {v}" for n, v in PAPER_VERDICTS.items())
            + ". Its appendix tables print CEM-TD3's halfcheetah median as 11147, Tables 1-2 "
            "as 11539 (shown here).", ""]
    for env in ENVS:
        out.append(f"- **{env}**: " + "; ".join(ablations(results, env)))
    if results:
        out += ["", "## Runs", "",
                "Counted steps: the mean over seeds of the last row (a seed's last generation "
                "crosses the budget). Settings: `key=value` given to the runner beyond the "
                "environment, algorithm, seeds and budget.", "", *runs_table(results)]
        used = settings_evidence(results)
        if used:
            out += ["", "What each physics setting changes, and its evidence:", "",
                    *(f"- {line}" for line in used)]
    if figures:
        out += ["", "## Learning curves", ""]
        out += [f"![{Path(f).stem}]({f})" for f in figures]
    for group, paths in (ablation_figures or {}).items():
        if paths:
            out += ["", f"## Ablation curves: {group.replace('_', ' ')}", ""]
            out += [f"![{Path(f).stem}, {group}]({f})" for f in paths]
    return "\n".join(out) + "\n"


def curve_dirs(folder: Path, results: dict) -> list[str]:
    """Per run, the results folder's copy of its config and metrics (else its run directory)."""
    dirs = []
    for _, r in sorted(results.items()):
        for part, run_dir in zip(r["parts"], run_dirs(r), strict=False):
            copy = folder / part
            if all((copy / file).is_file() for file in RUN_FILES):
                dirs.append(str(copy))
            elif run_dir and Path(run_dir).exists():
                dirs.append(run_dir)
    return dirs


def figure_runs(results: dict, group: str) -> dict:
    """The runs one FIGURE_GROUPS folder draws: its runs, and for an ablation folder only on the
    environments where one of its ablations ran."""
    chosen = {key: r for key, r in results.items() if key[1] in FIGURE_GROUPS[group]}
    if group:
        envs = {env for env, name in chosen if "+" in name}
        chosen = {key: r for key, r in chosen.items() if key[0] in envs}
    return chosen


def write_report(args) -> Path:
    folder = Path(args.results)
    results = load_results(folder)
    drawn: dict[str, list[str]] = {}  # a FIGURE_GROUPS folder -> its figures, relative paths
    here = Path(args.report).resolve().parent
    for group in FIGURE_GROUPS:
        run_dirs = curve_dirs(folder, figure_runs(results, group))
        if not run_dirs:
            continue
        fig_dir = folder / "figures" / group
        if not args.no_figures:
            from experiments import plot

            plot.main([*run_dirs, "--out", str(fig_dir), "--by", "algo"])
        drawn[group] = [os.path.relpath(p, here) for p in sorted(fig_dir.glob("*.png"))]
    path = Path(args.report)
    main_figures = drawn.pop("", [])
    path.write_text(report(results, main_figures, drawn))
    print(f"wrote {path} ({len(results)} runs)")
    return path


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.reproduce", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stage", type=int, nargs="+", default=[1], choices=sorted(STAGES))
    parser.add_argument("--algos", default="",
                        help="instead of --stage: these runs (an algorithm, or algo+im, +an, "
                             "+relu)")
    parser.add_argument("--envs", default=",".join(ENVS))
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=0,
                        help="the seeds are first-seed .. first-seed + seeds - 1: a part of a "
                             "cell, run where the whole does not fit one job's time limit; the "
                             "report merges a cell's parts (disjoint seeds, the same settings)")
    parser.add_argument("--total-steps", type=int, default=1_000_000)
    parser.add_argument("--set", nargs="*", default=[], help="more key=value for every run")
    parser.add_argument("--checkpoint-every", type=int, default=10)
    parser.add_argument("--deadline", type=float, default=float("inf"),
                        help="seconds: then the run going is stopped (resumed next call)")
    parser.add_argument("--runs", default="runs/reproduce")
    parser.add_argument("--results", default="benchmarks/results/reproduce")
    parser.add_argument("--report", nargs="?", const="REPRODUCTION.md", default=None,
                        help="write the report (default REPRODUCTION.md) instead of running")
    parser.add_argument("--no-figures", action="store_true",
                        help="with --report: link the figures already drawn, draw none")
    return parser


def main(argv=None):
    args = make_parser().parse_args(argv)
    if args.report is not None:
        write_report(args)
    else:
        run_plan(args)


if __name__ == "__main__":
    main()
