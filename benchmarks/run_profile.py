"""Where a finished run's training time went: rollouts, gradient steps and a fixed cost per call.

Reads a run's `metrics.csv` (what `python -m experiments.run` writes) and fits, by least squares
over its jitted calls, the seconds of each call to

    seconds = a * play_steps + b * actor_steps + c

play_steps: physics steps the play loop ran (the longest episode of its batch); actor_steps: the
gradient steps the call trained (one critic step and one step of the vmapped learners each). With
several seeds vmapped, a call's loops run as long as its longest seed's, so each counts its max
over seeds; with `chunk` > 1, a call sums its generations (and the final evaluation, in the call
where it ran). The first call of each launch (compile and warm-up; a resumed run's launches are
in its run.log) and calls slower than 4x the median (a recompile after a seed retired) are left
out of the fit, not out of the totals. CEM has no gradient steps: its fit is a * play_steps + c.

    python -m benchmarks.run_profile runs/ant/cem_td3/2026-12-22_00-29-11-seed0

Unlike `benchmarks.throughput`, whose generations are all full-length, this is the shape of a
real run: on ant, episodes end when the robot falls, a generation counts fewer steps and a run
has more generations, each playing as long as its longest episode.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from benchmarks.algorithms import logged_device
from benchmarks.common import table, write_json

OUTLIER = 4.0  # calls slower than this many times the median are left out of the fit


def calls(rows: list[dict]) -> list[dict]:
    """One entry per jitted call (rows sharing a `wall_time`), in order: its end time, its first
    generation, and the play and actor steps of its longest seed, summed over its generations
    (the k-th generation of the call is the k-th row of each seed), plus the longest final
    evaluation of the call (one batched loop, whichever seeds reached the budget in it)."""
    by_call: dict[float, list[dict]] = defaultdict(list)
    for row in rows:
        by_call[float(row["wall_time"])].append(row)
    out = []
    for wall in sorted(by_call):
        regular: dict[str, list[dict]] = defaultdict(list)  # seed -> its rows of the call
        finals = []
        for row in by_call[wall]:
            (finals if row.get("final_eval", "0") in ("1", "True") else regular[row["seed"]]
             ).append(row)
        per_seed = list(regular.values())
        length = max((len(r) for r in per_seed), default=0)
        play = actor = 0
        for k in range(length):
            kth = [r[k] for r in per_seed if k < len(r)]
            play += max(int(r["play_steps"]) for r in kth)
            actor += max(int(r.get("actor_steps") or 0) for r in kth)
        play += max((int(r["play_steps"]) for r in finals), default=0)
        first = min(int(r["generation"]) for r in by_call[wall])
        out.append({"wall_time": wall, "play_steps": play, "actor_steps": actor,
                    "generations": length, "first_generation": first})
    return out


def profile(rows: list[dict], starts: tuple[int, ...] = ()) -> dict:
    """The fit and the totals of a run's metrics rows (dicts of the CSV's strings). `starts`: the
    generations a launch resumed after (each launch's first call warms up, as the run's first
    does); calls slower than OUTLIER x the median (a recompile after a seed retired) are left
    out of the fit too."""
    if rows and "play_steps" not in rows[0]:
        raise SystemExit("the log has no play_steps column: this algorithm's generations do "
                         "not play one batch (CEM, CEM-TD3 and CEM-DDPG do)")
    entries = calls(rows)
    ends = np.array([e["wall_time"] for e in entries])
    seconds = np.diff(ends, prepend=0.0)
    play = np.array([e["play_steps"] for e in entries], float)
    actor = np.array([e["actor_steps"] for e in entries], float)
    resumed = {g + 1 for g in starts}
    fit = np.array([i > 0 and e["first_generation"] not in resumed
                    for i, e in enumerate(entries)])
    if fit.any():
        fit &= seconds <= OUTLIER * np.median(seconds[fit])
    columns = [play, actor, np.ones_like(play)] if actor.any() else [play, np.ones_like(play)]
    if fit.sum() < len(columns) + 1:
        raise SystemExit(f"{fit.sum()} calls to fit in the log: too few to fit "
                         f"{len(columns)} costs")
    design = np.stack(columns, axis=1)[fit]
    coef, *_ = np.linalg.lstsq(design, seconds[fit], rcond=None)
    a, b, c = coef if actor.any() else (coef[0], 0.0, coef[1])
    residual = seconds[fit] - design @ coef
    r2 = 1.0 - residual.var() / seconds[fit].var() if seconds[fit].var() > 0 else 1.0
    total = float(ends[-1])
    rollouts, gradients, fixed = a * play.sum(), b * actor.sum(), c * len(entries)
    return {
        "calls": len(entries),
        "fitted_calls": int(fit.sum()),
        "generations": sum(e["generations"] for e in entries),
        "train_s": total,
        "play_steps": int(play.sum()),
        "actor_steps": int(actor.sum()),
        "ms_per_play_step": 1e3 * a,
        "ms_per_actor_step": 1e3 * b,
        "s_per_call": c,
        "r2": float(r2),
        "rollouts_s": float(rollouts),
        "gradients_s": float(gradients),
        "fixed_s": float(fixed),
        "rollouts_share": float(rollouts / total),
        "gradients_share": float(gradients / total),
    }


RESUMED = re.compile(r"resuming .* at generation (\d+)")


def read_run(path: Path) -> tuple[list[dict], str, tuple[int, ...]]:
    """A run directory's (or metrics.csv's) rows, the card its log names, and the generations
    its resumed launches started after."""
    csv_path = path / "metrics.csv" if path.is_dir() else path
    with open(csv_path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("wall_time")]
    log = csv_path.parent / "run.log"
    text = log.read_text(errors="replace") if log.exists() else ""
    starts = tuple(int(g) for g in RESUMED.findall(text))
    return rows, logged_device(text) or _collected_device(csv_path.parent) or "unknown", starts


def _collected_device(folder: Path) -> str | None:
    """The card of a run copied into a results folder by `benchmarks.reproduce` (its
    `<folder>.json` beside it), for copies made before the run's log travelled with them."""
    result = folder.parent / f"{folder.name}.json"
    try:
        return json.loads(result.read_text()).get("device")
    except (OSError, ValueError, AttributeError):
        return None


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories (or their metrics.csv)")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args(argv)
    results = []
    for run in args.runs:
        rows, card, starts = read_run(Path(run))
        results.append({"run": run, "card": card, **profile(rows, starts)})
    print(table(results, ["run", "card", "generations", "fitted_calls", "train_s", "play_steps",
                          "actor_steps",
                          "ms_per_play_step", "ms_per_actor_step", "s_per_call", "r2",
                          "rollouts_share", "gradients_share"]))
    write_json(args.json, {"runs": results})
    return results


if __name__ == "__main__":
    main()
