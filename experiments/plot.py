"""`python -m experiments.plot <run dirs...>`: learning curves as in the paper, one PNG per env.

  python -m experiments.plot runs/                       # every run under runs/
  python -m experiments.plot runs/hopper/* --out figs    # some runs, into figs/
  python -m experiments.plot runs/ --by algo,pop_size    # one curve per (algo, pop_size)

Each curve is the return of the mean actor against counted environment steps (`eval_env_steps`:
the steps at which that actor was formed) over the seeds of comparable runs: runs are grouped by
their whole config apart from the seed (algorithm, environment, budget, every hyper-parameter;
the options that never change results, such as `loop_unroll`, `linesearch` or `warp_graph_mode`,
aside), so runs of another budget or setting become curves of their own instead of extra seeds.
A curve shows the mean over seeds with a 68% confidence band (mean ± one standard error) and the
median dotted. An evaluation column (`eval_*`) is drawn from the rows that evaluated (the others
repeat the latest); `--y` another column draws every row against `env_steps`;
`--by` names the keys its label shows (the keys in which curves of the same label differ are
added). Seeds are interpolated onto a common grid that ends where the shortest of them ends; the
command says so whenever that cuts a longer seed. It prints what it grouped. Works on runs that
are still going.

Exit status: 0, 2 for bad arguments (an unknown --by key, --out naming a file) or nothing to
plot, 4 if a file cannot be written.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import difflib
import io
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import yaml

from cemrl_jax.config import Config

RUN_FILES = ("config.yaml", "metrics.csv")
EXIT_USAGE, EXIT_IO = 2, 4
# Config keys that never change what is computed (beyond float rounding): not a reason to split.
# The solver-loop and CUDA-graph choices are how a result is computed, not which one (config.py).
SAME_RESULTS = (
    "loop_unroll", "flat_optimizer", "presample_draws", "max_generations", "warp_fuse_frames",
    "linesearch", "pg_loop", "warp_graph_mode", "kernel_warps", "kernel_stages",
    "kernel_rows",
)
# A key that a run's config.yaml lacks (the run is older than the key) holds its default, which
# is how the code behaved before the key existed: such a run joins the runs that name the default.
DEFAULTS = Config().to_dict()


@dataclasses.dataclass
class SeedCurve:
    run: Path
    seed: int
    steps: np.ndarray
    values: np.ndarray


@dataclasses.dataclass
class Group:
    """Comparable runs: one curve."""

    env: str
    config: dict
    seeds: list[SeedCurve] = dataclasses.field(default_factory=list)
    label: str = ""

    @property
    def runs(self) -> list[Path]:
        return sorted({s.run for s in self.seeds})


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


def _freeze(value):
    return tuple(value) if isinstance(value, list) else value


def load_groups(runs: list[Path], y: str) -> list[Group]:
    """The seeds of `runs`, grouped by their config apart from the seed."""
    groups: dict[tuple, Group] = {}
    for run in runs:
        config = {**DEFAULTS, **yaml.safe_load((run / "config.yaml").read_text())["config"]}
        metrics = read_metrics(run / "metrics.csv")
        if y not in metrics or "seed" not in metrics:
            continue
        key = tuple(sorted((k, _freeze(v)) for k, v in config.items() if k not in SAME_RESULTS))
        group = groups.setdefault(key, Group(config["env"], config))
        # An evaluation column against the steps at which the evaluated policy was formed, in
        # the rows that measured it (the others repeat the latest); any other column per row.
        of_eval = y.startswith("eval_") and "eval_env_steps" in metrics
        x_name = "eval_env_steps" if of_eval else "env_steps"
        for seed in np.unique(metrics["seed"]):
            rows = metrics["seed"] == seed
            if of_eval and "evaluated" in metrics:
                rows &= metrics["evaluated"] != 0
            x, values = metrics[x_name][rows], metrics[y][rows]
            order = np.argsort(x, kind="stable")
            if len(x):
                group.seeds.append(SeedCurve(run, int(seed), x[order], values[order]))
    return [g for g in groups.values() if g.seeds]


def label_groups(groups: list[Group], by: list[str]) -> None:
    """Each group's label: its `by` values, plus the keys that tell apart groups of one env
    that would otherwise share a label."""

    def base(g: Group) -> str:
        return ", ".join(
            str(g.config.get(k)) if k == "algo" else f"{k}={_fmt(g.config.get(k))}" for k in by
        )

    clashes: dict[tuple[str, str], list[Group]] = defaultdict(list)
    for g in groups:
        clashes[(g.env, base(g))].append(g)
    for (_, label), members in clashes.items():
        differ = []
        if len(members) > 1:
            keys = sorted(set().union(*(m.config for m in members)) - set(SAME_RESULTS))
            differ = [k for k in keys if len({_freeze(m.config.get(k)) for m in members}) > 1]
        for m in members:
            extra = ", ".join(f"{k}={_fmt(m.config.get(k))}" for k in differ)
            m.label = ", ".join(p for p in (label, extra) if p)


def _fmt(value) -> str:
    if isinstance(value, list | tuple):
        return "[" + ",".join(map(str, value)) + "]"
    return str(value)


def load_curves(runs: list[Path], by: list[str], y: str):
    """{env: {label: [(steps, returns) per seed]}}: one label per group of comparable runs."""
    groups = load_groups(runs, y)
    label_groups(groups, by)
    curves: dict[str, dict[str, list]] = defaultdict(dict)
    for g in groups:
        curves[g.env][g.label] = [(s.steps, s.values) for s in g.seeds]
    return curves


def describe(group: Group) -> list[str]:
    """What a curve is made of, and where its common grid cuts a seed."""
    n = len(group.seeds)
    runs = group.runs
    lines = [
        f"  {group.label}: {n} seed{'s' if n > 1 else ''} from {len(runs)} "
        f"run{'s' if len(runs) > 1 else ''} ({', '.join(str(r) for r in runs)})"
    ]
    seen: dict[int, list[Path]] = defaultdict(list)
    for s in group.seeds:
        seen[s.seed].append(s.run)
    for seed, where in sorted(seen.items()):
        if len(where) > 1:
            lines.append(
                f"    note: seed {seed} appears in {len(where)} runs of the same config "
                f"({', '.join(map(str, where))}): they count as {len(where)} seeds"
            )
    ends = [s.steps[-1] for s in group.seeds]
    if n > 1 and min(ends) < max(ends):
        short = group.seeds[int(np.argmin(ends))]
        cut = sum(e > min(ends) for e in ends)
        lines.append(
            f"    cut at {min(ends):,.0f} steps, where seed {short.seed} of {short.run} ends: "
            f"{cut} longer seed(s) reach up to {max(ends):,.0f} steps"
        )
    return lines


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


def fail(message: str, status: int = EXIT_USAGE) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(status)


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
    from cemrl_jax.config import Config

    keys = [f.name for f in dataclasses.fields(Config)]
    by = [k.strip() for k in args.by.split(",") if k.strip()]
    for key in by:
        if key not in keys:
            close = difflib.get_close_matches(key, keys, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            fail(f"--by {key}: not a config key{hint}; the keys are cemrl_jax.Config's fields")
    if not by:
        fail("--by names no key")
    if args.out.exists() and not args.out.is_dir():
        fail(f"cannot write plots into {args.out}: it is a file, not a folder")
    runs = find_runs(args.paths)
    if not runs:
        fail(
            f"no run directories (with {' and '.join(RUN_FILES)}) in "
            f"{' '.join(map(str, args.paths))}"
        )
    groups = load_groups(runs, args.y)
    if not groups:
        fail(f"no rows with column {args.y!r} in {len(runs)} run(s)")
    label_groups(groups, by)
    by_env: dict[str, list[Group]] = defaultdict(list)
    for g in groups:
        by_env[g.env].append(g)
    for env, members in sorted(by_env.items()):
        by_label = {g.label: [(s.steps, s.values) for s in g.seeds] for g in members}
        try:
            path = plot_env(env, by_label, args.out, args.y)
        except OSError as e:
            fail(f"cannot write the plot of {env} into {args.out}: {e.strerror or e}", EXIT_IO)
        seeds = sum(len(g.seeds) for g in members)
        print(f"{path}: {len(members)} curve(s), {seeds} seed(s)")
        for g in sorted(members, key=lambda g: g.label):
            print("\n".join(describe(g)))


if __name__ == "__main__":
    main()
