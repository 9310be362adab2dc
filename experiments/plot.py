"""`python -m experiments.plot <run dirs...>`: learning curves as in the paper, one PNG per env.

  python -m experiments.plot runs/                       # every run under runs/
  python -m experiments.plot runs/hopper/* --out figs    # some runs, into figs/
  python -m experiments.plot runs/ --by algo,pop_size    # one curve per (algo, pop_size)

Each curve is the return of the mean actor against counted environment steps (`eval_env_steps`:
the steps at which that actor was formed), for all seeds of all runs that share an environment
and a label (the algorithm by default): the mean over seeds with a 68% confidence band (mean ±
one standard error), and the median dotted. Seeds are interpolated onto a common grid that ends
where the shortest of them ends. Works on runs that are still going.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import yaml

RUN_FILES = ("config.yaml", "metrics.csv")


def find_runs(paths: list[Path]) -> list[Path]:
    """Run directories among `paths` and below them."""
    runs = []
    for path in paths:
        if all((path / f).is_file() for f in RUN_FILES):
            runs.append(path)
        elif path.is_dir():
            runs += sorted(
                p.parent for p in path.rglob("metrics.csv") if (p.parent / "config.yaml").is_file()
            )
    return sorted(set(runs))


def read_metrics(path: Path) -> dict[str, np.ndarray]:
    """metrics.csv as columns of floats (a half-written last line is ignored)."""
    text = path.read_text()
    text = text[: text.rfind("\n") + 1]
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        return {}
    header, body = rows[0], [r for r in rows[1:] if len(r) == len(rows[0])]
    columns = {}
    for i, name in enumerate(header):
        try:
            columns[name] = np.array([float(r[i]) if r[i] != "" else np.nan for r in body])
        except ValueError:
            continue
    return columns


def load_curves(runs: list[Path], by: list[str], y: str):
    """{env: {label: [(steps, returns) per seed]}}."""
    curves: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for run in runs:
        config = yaml.safe_load((run / "config.yaml").read_text())["config"]
        metrics = read_metrics(run / "metrics.csv")
        if y not in metrics or "seed" not in metrics:
            continue
        x_name = "eval_env_steps" if "eval_env_steps" in metrics else "env_steps"
        label = ", ".join(str(config.get(k)) if k == "algo" else f"{k}={config.get(k)}" for k in by)
        for seed in np.unique(metrics["seed"]):
            rows = metrics["seed"] == seed
            if "evaluated" in metrics:  # the baselines repeat their latest evaluation between
                rows &= metrics["evaluated"] != 0
            x, values = metrics[x_name][rows], metrics[y][rows]
            order = np.argsort(x, kind="stable")
            if len(x):
                curves[config["env"]][label].append((x[order], values[order]))
    return curves


def aggregate(seed_curves, points: int = 200):
    """Common grid; mean, standard error and median over seeds."""
    start = max(c[0][0] for c in seed_curves)
    end = min(c[0][-1] for c in seed_curves)
    grid = np.linspace(start, end, points) if end > start else np.array([end])
    values = np.stack([np.interp(grid, x, v) for x, v in seed_curves])  # [seeds, points]
    mean = values.mean(axis=0)
    sem = values.std(axis=0, ddof=1) / np.sqrt(len(values)) if len(values) > 1 else None
    return grid, mean, sem, np.median(values, axis=0)


def plot_env(env: str, by_label, out: Path, y: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for i, (label, seed_curves) in enumerate(sorted(by_label.items())):
        color = f"C{i}"
        grid, mean, sem, median = aggregate(seed_curves)
        n = len(seed_curves)
        ax.plot(grid, mean, color=color, lw=1.8, label=f"{label} ({n} seed{'s' if n > 1 else ''})")
        if sem is not None:
            ax.fill_between(grid, mean - sem, mean + sem, color=color, alpha=0.2, lw=0)
            ax.plot(grid, median, color=color, lw=1.2, ls=":")
    ax.set_title(f"{env}: mean over seeds, 68% confidence band, median dotted", fontsize=10)
    ax.set_xlabel("counted environment steps")
    ax.set_ylabel("return of the mean actor" if y == "eval_return" else y)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{env}.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.plot",
        description="Learning curves (mean actor's return vs counted steps), one PNG per env.",
    )
    parser.add_argument("paths", nargs="+", type=Path, help="run directories or their parents")
    parser.add_argument("--out", type=Path, default=Path("plots"), help="output folder (plots)")
    parser.add_argument("--by", default="algo", help="config keys that label a curve (algo)")
    parser.add_argument("--y", default="eval_return", help="metrics.csv column (eval_return)")
    args = parser.parse_args(argv)
    runs = find_runs(args.paths)
    if not runs:
        print(
            f"error: no run directories (with {' and '.join(RUN_FILES)}) in "
            f"{' '.join(map(str, args.paths))}",
            file=sys.stderr,
        )
        sys.exit(2)
    curves = load_curves(runs, [k.strip() for k in args.by.split(",") if k.strip()], args.y)
    if not curves:
        print(f"error: no rows with column {args.y!r} in {len(runs)} run(s)", file=sys.stderr)
        sys.exit(2)
    for env, by_label in sorted(curves.items()):
        path = plot_env(env, by_label, args.out, args.y)
        seeds = sum(len(c) for c in by_label.values())
        print(f"{path}: {len(by_label)} curve(s), {seeds} seed(s)")


if __name__ == "__main__":
    main()
