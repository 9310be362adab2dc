"""Where a finished run's training time went: rollouts, gradient steps and a fixed cost per call.

Reads a run's `metrics.csv` (what `python -m experiments.run` writes) and fits, by least squares
over its jitted calls, the seconds of each call to

    seconds = a * play_steps + b * actor_steps + c

play_steps: physics steps the play loop ran (the longest episode of its batch); actor_steps: the
gradient steps the call trained (one critic step and one step of the vmapped learners each). With
several seeds vmapped, a call's loops run as long as its longest seed's, so each counts its max
over seeds; with `chunk` > 1, a call sums its generations (and the final evaluation, in the call
where it ran). The first call (device warm-up) is left out of the fit but not out of the totals.

    python -m benchmarks.run_profile runs/ant/cem_td3/2026-12-22_00-29-11-seed0

Unlike `benchmarks.throughput`, whose generations are all full-length, this is the shape of a
real run: on ant, episodes end when the robot falls, a generation counts fewer steps and a run
has more generations, each playing as long as its longest episode.
"""

from __future__ import annotations

import argparse
import csv
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from benchmarks.common import table, write_json

CARD = re.compile(r"\| (NVIDIA [^|]+?|cpu|TPU[^|]*?) \|")  # the runner's first log line names it


def calls(rows: list[dict]) -> list[dict]:
    """One entry per jitted call (rows sharing a `wall_time`), in order: its end time, and the
    play and actor steps of its longest seed, summed over its generations."""
    by_call: dict[float, dict[tuple, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for row in rows:  # a final evaluation (final_eval 1) is a loop of its own in its call
        part = (int(row["generation"]), row.get("final_eval", "0") in ("1", "True"))
        by_call[float(row["wall_time"])][part].append(row)
    out = []
    for wall in sorted(by_call):
        parts = by_call[wall]
        play = sum(max(int(r["play_steps"]) for r in g) for g in parts.values())
        actor = sum(max(int(r["actor_steps"]) for r in g) for g in parts.values())
        generations = sum(not final for _, final in parts)
        out.append({"wall_time": wall, "play_steps": play, "actor_steps": actor,
                    "generations": generations})
    return out


def profile(rows: list[dict]) -> dict:
    """The fit and the totals of a run's metrics rows (dicts of the CSV's strings)."""
    entries = calls(rows)
    if len(entries) < 4:
        raise SystemExit(f"{len(entries)} calls in the log: too few to fit three costs")
    ends = np.array([e["wall_time"] for e in entries])
    seconds = np.diff(ends, prepend=0.0)
    play = np.array([e["play_steps"] for e in entries], float)
    actor = np.array([e["actor_steps"] for e in entries], float)
    design = np.stack([play, actor, np.ones_like(play)], axis=1)[1:]  # the first call left out
    (a, b, c), *_ = np.linalg.lstsq(design, seconds[1:], rcond=None)
    predicted = design @ np.array([a, b, c])
    residual = seconds[1:] - predicted
    r2 = 1.0 - residual.var() / seconds[1:].var() if seconds[1:].var() > 0 else 1.0
    total = float(ends[-1])
    rollouts, gradients, fixed = a * play.sum(), b * actor.sum(), c * len(entries)
    return {
        "calls": len(entries),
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


def read_run(path: Path) -> tuple[list[dict], str]:
    """The metrics rows of a run directory (or of a metrics.csv) and the card its log names."""
    csv_path = path / "metrics.csv" if path.is_dir() else path
    with open(csv_path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("wall_time")]
    log = csv_path.parent / "run.log"
    card = "unknown"
    if log.exists():
        found = CARD.search(log.read_text(errors="replace").split("\n", 1)[0])
        card = found.group(1) if found else card
    return rows, card


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories (or their metrics.csv)")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args(argv)
    results = []
    for run in args.runs:
        rows, card = read_run(Path(run))
        results.append({"run": run, "card": card, **profile(rows)})
    print(table(results, ["run", "card", "generations", "train_s", "play_steps", "actor_steps",
                          "ms_per_play_step", "ms_per_actor_step", "s_per_call", "r2",
                          "rollouts_share", "gradients_share"]))
    write_json(args.json, {"runs": results})
    return results


if __name__ == "__main__":
    main()
