"""The reproduction driver: a plan runs once, is skipped when done, is collected per run; the
report puts the paper's figures beside ours and judges the paper's claims from the numbers."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
from conftest import CLI_TINY_ARGS

from benchmarks import reproduce


def test_a_plan_runs_collects_and_then_skips_what_is_done(tmp_path, capsys):
    skip = ("env=", "num_seeds=", "total_steps=", "checkpoint_every=")
    tiny = [a for a in CLI_TINY_ARGS if not a.startswith(skip)]
    args = ["--envs", "toy_terminating", "--algos", "cem", "--seeds", "2", "--total-steps",
            "400", "--runs", str(tmp_path / "runs"), "--results", str(tmp_path / "results"),
            "--set", *tiny, "compile_cache=null"]
    reproduce.main(args)
    assert "toy_terminating cem: started" in capsys.readouterr().out
    result = json.loads((tmp_path / "results" / "toy_terminating-cem.json").read_text())
    assert result["done"] and result["seeds"] == 2 and result["total_steps"] == 400
    # The final scores are the final-evaluation rows of metrics.csv (an independent read).
    rows = list(csv.DictReader(open(tmp_path / "runs" / "toy_terminating-cem" / "metrics.csv")))
    finals = {r["seed"]: float(r["eval_return"]) for r in rows if r["final_eval"] in ("1", "True")}
    assert result["final_scores"] == finals and len(finals) == 2
    values = np.array(list(finals.values()))
    assert result["mean"] == float(values.mean()) and result["median"] == float(np.median(values))
    assert all(float(r["env_steps"]) >= 400 for r in rows if r["final_eval"] in ("1", "True"))

    launches = (tmp_path / "runs" / "toy_terminating-cem" / reproduce.LAUNCHES).read_text()
    assert launches.split()[1:] == [reproduce.head_commit() or "-", "started"]
    assert result["commit"] == reproduce.head_commit() and result["date"] == launches.split()[0]

    reproduce.main(args)  # again: nothing to run
    out = capsys.readouterr().out
    assert "toy_terminating cem: done" in out and "started" not in out

    # An ablation is its own run: the runner got the variant's setting, the results name it.
    reproduce.main([a if a != "cem" else "cem+im" for a in args])
    saved = (tmp_path / "runs" / "toy_terminating-cem+im" / "config.yaml").read_text()
    assert "importance_mixing: true" in saved
    ablation = json.loads((tmp_path / "results" / "toy_terminating-cem+im.json").read_text())
    assert ablation["algo"] == "cem" and ablation["variant"] == "im" and ablation["done"]

    # A part of the cell, seed 2 in a run of its own (where ten seeds do not fit one job).
    part_args = [*args[:5], "1", *args[6:], "--first-seed", "2"]
    reproduce.main(part_args)
    part = json.loads((tmp_path / "results" / "toy_terminating-cem-s2.json").read_text())
    assert list(part["final_scores"]) == ["2"] and part["done"] and part["first_seed"] == 2
    part_rows = list(csv.DictReader(open(tmp_path / "runs" / "toy_terminating-cem-s2" /
                                         "metrics.csv")))
    assert {r["seed"] for r in part_rows} == {"2"}
    merged = reproduce.load_results(tmp_path / "results")[("toy_terminating", "cem")]
    three = {**finals, "2": part["final_scores"]["2"]}
    assert merged["final_scores"] == three and merged["seeds"] == 3 and merged["done"]
    assert merged["mean"] == pytest.approx(np.mean(list(three.values())))
    assert merged["parts"] == ["toy_terminating-cem", "toy_terminating-cem-s2"]

    # The results folder carries the curves: with the run directories gone, the report still
    # draws the figure from its copies of config.yaml and metrics.csv (both parts').
    copy = tmp_path / "results" / "toy_terminating-cem"
    assert (copy / "metrics.csv").read_bytes() == (
        tmp_path / "runs" / "toy_terminating-cem" / "metrics.csv").read_bytes()
    # ... and its log: `benchmarks.run_profile` reads the card from it, or, for a copy made
    # without one, from the result beside the copy.
    from benchmarks import run_profile

    assert (copy / "run.log").read_text() == (
        tmp_path / "runs" / "toy_terminating-cem" / "run.log").read_text()
    assert result["device"] and run_profile.read_run(copy)[1] == result["device"]
    (copy / "run.log").unlink()
    assert run_profile.read_run(copy)[1] == result["device"]
    shutil.rmtree(tmp_path / "runs")
    report = tmp_path / "REPRODUCTION.md"
    reproduce.main(["--results", str(tmp_path / "results"), "--report", str(report)])
    text = report.read_text()
    assert "(results/figures/toy_terminating.png)" in text
    figure = tmp_path / "results" / "figures" / "toy_terminating.png"
    assert figure.stat().st_size > 1000
    # --no-figures draws nothing and links the figures already drawn: the same report.
    drawn_at = figure.stat().st_mtime_ns
    reproduce.main(["--results", str(tmp_path / "results"), "--report", str(report),
                    "--no-figures"])
    assert report.read_text() == text and figure.stat().st_mtime_ns == drawn_at
    row = next(line for line in text.splitlines() if line.startswith("| toy_terminating | CEM |"))
    assert "| 3 (2 runs) | CPU |" in row and "episode_length=" in row
    assert reproduce.curve_dirs(tmp_path / "results", {("toy_terminating", "cem"): merged}) == [
        str(tmp_path / "results" / "toy_terminating-cem"),
        str(tmp_path / "results" / "toy_terminating-cem-s2")]


def test_the_parts_of_a_cell_merge_only_with_disjoint_seeds_and_the_same_settings():
    def part(name, scores, settings=("solver_ls_iterations=10",), steps=1000.0):
        return {"env": "hopper", "algo": "cem", "run": "cem", "parts": [name], "set":
                list(settings), "total_steps": 1_000_000, "final_scores": scores,
                "curves": {s: [[0.0, v]] for s, v in scores.items()}, "done": True,
                "device": "NVIDIA H200", "commit": "abc", "date": "2026-12-22",
                "compile_s": 10.0, "train_s": 100.0, "steps": steps, "seeds": len(scores),
                "run_dir": f"runs/{name}"}

    a, b = part("hopper-cem", {"0": 1.0, "1": 3.0}), part("hopper-cem-s2", {"2": 8.0}, steps=4000.0)
    merged = reproduce.merge_parts([a, b])
    assert merged["final_scores"] == {"0": 1.0, "1": 3.0, "2": 8.0} and merged["seeds"] == 3
    assert (merged["mean"], merged["median"]) == (4.0, 3.0)
    assert merged["std"] == pytest.approx(np.std([1.0, 3.0, 8.0]))
    assert (merged["train_s"], merged["compile_s"], merged["steps"]) == (200.0, 20.0, 2000.0)
    assert merged["device"] == "NVIDIA H200" and merged["run_dir"] == (
        "runs/hopper-cem, runs/hopper-cem-s2")
    assert merged["run_dirs"] == ["runs/hopper-cem", "runs/hopper-cem-s2"]
    # A part stopped before it logged a row: the cell is not done, its numbers the others'.
    empty = {**part("hopper-cem-s3", {}), "done": False, "steps": None, "date": None}
    cell = reproduce.merge_parts([a, empty])
    assert (cell["seeds"], cell["done"], cell["mean"], cell["steps"]) == (2, False, 2.0, 1000.0)
    assert "stopped at 1,000 steps" in reproduce._ours(cell)
    nothing = reproduce.merge_parts([{**empty, "parts": ["x"]}, empty])
    assert nothing["mean"] is None and nothing["date"] is None
    assert reproduce._ours(nothing) == "pending"
    with pytest.raises(SystemExit, match="--set seed=... : give it as --first-seed"):
        reproduce.main(["--algos", "cem", "--envs", "hopper", "--set", "seed=3"])
    with pytest.raises(SystemExit, match="seeds 1 are in more than one of"):
        reproduce.merge_parts([a, part("hopper-cem-s1", {"1": 2.0})])
    with pytest.raises(SystemExit, match="with another set"):
        reproduce.merge_parts([a, part("hopper-cem-s2", {"2": 2.0}, settings=())])


def test_a_result_names_the_commits_that_trained_it_not_the_one_that_collected_it(tmp_path):
    run, results = tmp_path / "run", tmp_path / "results.json"
    run.mkdir()
    # No launch record, no earlier collection: today's checkout.
    assert reproduce.trained_by(run, results)[0] == reproduce.head_commit()
    # An earlier collection's values stand where the run directory has no record.
    results.write_text(json.dumps({"commit": "0000001", "date": "2026-01-02"}))
    assert reproduce.trained_by(run, results) == ("0000001", "2026-01-02")
    # A run started under one commit and resumed under two more (one of them twice).
    (run / reproduce.LAUNCHES).write_text(
        "2026-03-01 aaaaaaa started\n2026-03-02 bbbbbbb resumed\n"
        "2026-03-02 bbbbbbb resumed\n2026-03-04 ccccccc resumed\n")
    assert reproduce.trained_by(run, results) == ("aaaaaaa, bbbbbbb, ccccccc", "2026-03-01")


def test_each_environment_gets_its_settings_and_a_set_of_the_same_key_wins(tmp_path):
    parser = reproduce.make_parser()
    args = parser.parse_args(["--set", "solver_ls_iterations=20", "actor_hidden=[64,64]"])
    swimmer = reproduce.command(args, "swimmer", "cem", tmp_path / "a")
    hopper = reproduce.command(args, "hopper", "cem", tmp_path / "b")
    ant = reproduce.command(args, "ant", "cem", tmp_path / "c")
    assert "backend=generalized" in swimmer and "solver_ls_iterations=20" in swimmer
    assert "solver_ls_iterations=20" in hopper and "solver_ls_iterations=10" not in hopper
    assert "actor_hidden=[64,64]" in ant and not any(a.startswith("backend=") for a in ant)
    plain = reproduce.command(parser.parse_args([]), "walker2d", "cem", tmp_path / "d")
    assert "solver_ls_iterations=10" in plain


def _result(env, algo, scores, done=True):
    values = np.array(scores, float)
    return {"env": env, "algo": algo, "seeds": len(scores), "done": done, "steps": 1e6,
            "mean": float(values.mean()), "std": float(values.std()),
            "median": float(np.median(values)), "device": "NVIDIA H100 80GB HBM3",
            "run_dir": "/nonexistent"}


def test_the_report_puts_the_paper_beside_ours_and_judges_the_claims(tmp_path):
    results = {
        ("hopper", "cem_td3"): _result("hopper", "cem_td3", [3000, 3100, 3200]),
        ("hopper", "td3"): _result("hopper", "td3", [2000, 3000, 4000]),
        ("hopper", "cem"): _result("hopper", "cem", [1000, 1100, 1200]),
        ("ant", "cem_td3"): _result("ant", "cem_td3", [1000, 1000]),
        ("ant", "td3"): _result("ant", "td3", [2000, 2000]),
        ("ant", "cem"): _result("ant", "cem", [900, 900]),
        # a cell merged from two parts, one on each card
        ("swimmer", "cem"): {**_result("swimmer", "cem", [300, 350]),
                             "device": "NVIDIA H100 80GB HBM3, NVIDIA H200"},
    }
    text = reproduce.report(results, figures=[])
    hopper = next(line for line in text.splitlines() if line.startswith("| hopper |"))
    # Table 1 columns: CEM, TD3, multi-actor TD3, CEM-TD3, each ours then the paper's.
    cells = [c.strip() for c in hopper.strip("|").split("|")][1:]
    assert cells[0].startswith("1100 ± 82") and cells[1] == "1055 (1.3%), median 1040"
    assert cells[4] == "pending" and cells[5] == "2056 (20%), median 2376"
    assert cells[6].startswith("3100 ± 82") and cells[7] == "3613 (2.9%), median 3722"
    section = text[text.index("## The paper's claims"):text.index("## The ablations")]
    claims = {line.split("**")[1]: line for line in section.splitlines() if line.startswith("- **")}
    assert "CEM-TD3 >= TD3: holds (3100 vs 3000;" in claims["hopper"]
    assert "Brax against Gym: Brax's ant lets only its feet touch the floor" in claims["ant"]
    assert "Brax against Gym" not in claims["hopper"]
    assert "CEM-TD3's spread <= TD3's" in claims["hopper"]
    assert "CEM-TD3 >> CEM (x1.5): holds" in claims["hopper"]
    assert "CEM-TD3 >= TD3: does not hold (1000 vs 2000;" in claims["ant"]
    assert "CEM-TD3 >> CEM (x1.5): does not hold" in claims["ant"]
    assert "CEM-TD3 >= TD3: pending" in claims["walker2d"]
    # Beside each claim, what the paper's own table says of it there (swimmer: CEM wins).
    assert "(3100 vs 3000; paper: holds (3613 vs 3355))" in claims["hopper"]
    assert "(2.6% vs 27.2%; paper: <= (2.9% vs 5.1%))" in claims["hopper"]
    assert "CEM-TD3 >> CEM: pending (paper: does not hold (75 vs 351))" in claims["swimmer"]
    assert "CEM-TD3 >= TD3: pending (paper: holds (75 vs 63))" in claims["swimmer"]
    assert "Cards: H100 80GB HBM3, H200." in text and "## Table 2" in text  # each card once
    assert "[3 seeds, H100 80GB HBM3]" in cells[6]


def test_the_report_gives_the_evidence_of_each_physics_setting_its_runs_used():
    """Every physics setting that a run used gets its evidence line under the runs table, once;
    settings no run used and settings that are the algorithm's (an ablation's) get none."""
    results = {
        ("hopper", "cem_td3"): {**_result("hopper", "cem_td3", [3000, 3100]),
                                "set": ["solver_ls_iterations=10", "physics=warp"]},
        ("hopper", "cem"): {**_result("hopper", "cem", [1000, 1100]),
                            "set": ["solver_ls_iterations=10"]},
        ("hopper", "cem+im"): {**_result("hopper", "cem", [1000, 1100]),
                               "set": ["solver_ls_iterations=10", "importance_mixing=true"]},
    }
    text = reproduce.report(results, figures=[])
    evidence = text[text.index("What each physics setting changes"):]
    lines = [line for line in evidence.splitlines() if line.startswith("- `")]
    assert [line.split("`")[1] for line in lines] == ["solver_ls_iterations=10", "physics=warp"]
    assert "float32 rounding on hopper" in lines[1]
    assert "What each physics setting" not in reproduce.report(
        {("hopper", "cem"): _result("hopper", "cem", [1000])}, figures=[])


def test_an_ablation_is_its_algorithm_with_the_variant_settings(tmp_path):
    parser = reproduce.make_parser()
    cmd = reproduce.command(parser.parse_args([]), "hopper", "cem_td3+im", tmp_path / "a")
    assert "algo=cem_td3" in cmd and "importance_mixing=true" in cmd
    assert "solver_ls_iterations=10" in cmd  # the environment's settings still apply
    relu = reproduce.command(parser.parse_args([]), "swimmer", "cem+relu", tmp_path / "b")
    assert "algo=cem" in relu and "actor_activation=relu" in relu and "backend=generalized" in relu
    given = reproduce.command(parser.parse_args(["--set", "importance_mixing=false"]), "ant",
                              "cem_td3+im", tmp_path / "c")
    assert "importance_mixing=false" in given and "importance_mixing=true" not in given
    # The plan: stage 4 runs CEM's ReLU actor on swimmer only (the paper's Appendix F).
    plan = reproduce.plan(parser.parse_args(["--stage", "4", "--envs", "hopper,swimmer"]))
    assert ("cem+relu", "swimmer") in plan and ("cem+relu", "hopper") not in plan
    assert ("cem_td3+an", "hopper") in plan and len(plan) == 9
    for bad, word in (("cem_td3+xx", "variant"), ("cemtd3", "algorithm")):
        with pytest.raises(SystemExit, match=f"unknown {word}"):
            reproduce.plan(parser.parse_args(["--algos", f"cem,{bad}"]))


def test_the_ablation_tables_and_changes_beside_the_paper(tmp_path):
    results = {
        ("hopper", "cem_td3"): _result("hopper", "cem_td3", [3000, 3200]),
        ("hopper", "cem_td3+im"): _result("hopper", "cem_td3", [3300, 3300]),
        ("swimmer", "cem"): _result("swimmer", "cem", [300, 300]),
        ("swimmer", "cem+relu"): _result("swimmer", "cem", [150, 150]),
        ("ant", "cem"): _result("ant", "cem", [-60, 70]),  # mean 5, std 65: near 0
        ("ant", "cem+im"): _result("ant", "cem", [10, 50]),
    }
    text = reproduce.report(results, figures=[], ablation_figures={
        "importance_mixing": ["results/figures/importance_mixing/hopper.png"]})
    table3 = text[text.index("## Table 3"):text.index("## Table 4")]
    hopper = next(line for line in table3.splitlines() if line.startswith("| hopper |"))
    cells = [c.strip() for c in hopper.strip("|").split("|")][1:]
    assert cells[0].startswith("3100 ± 100") and cells[1] == "3613 (2.9%), median 3722"
    assert cells[2].startswith("3300 ± 0") and cells[3] == "3589 (1.2%), median 3616"
    cem = text[text.index("## CEM's ablations"):text.index("## The paper's claims")]
    swimmer = next(line for line in cem.splitlines() if line.startswith("| swimmer |"))
    assert "-60% against CEM" in swimmer
    assert "| hopper |" in cem and "not in the plan" in cem.split("| hopper |")[1].split("\n")[0]
    lines = {line.split("**")[1]: line for line in
             text[text.index("## The ablations"):].splitlines() if line.startswith("- **")}
    # (3300 - 3100) / 3100 = +6.5%; the paper's (3589 - 3613) / 3613 = -0.7%.
    assert "CEM-TD3 + IM vs CEM-TD3: +6.5% (3300 vs 3100; paper: -0.7% (3589 vs 3613))" in (
        lines["hopper"])
    assert "CEM, ReLU actor vs CEM: -50.0% (150 vs 300; paper: -60% (its text))" in (
        lines["swimmer"])
    assert "CEM-TD3 + AN vs CEM-TD3: pending (paper: -2.0% (3541 vs 3613))" in lines["hopper"]
    # A base within one std of 0: the difference (30 - 5), not +500%.
    assert ("CEM + IM vs CEM: +25 (30 vs 5, a difference: CEM's mean is within one std of 0; "
            "paper: curves only)") in lines["ant"]
    assert "## Ablation curves: importance mixing" in text
    assert "(results/figures/importance_mixing/hopper.png)" in text


def test_ablation_figures_draw_only_where_an_ablation_ran():
    results = {(env, name): {} for env, name in [
        ("hopper", "cem_td3"), ("hopper", "cem"), ("hopper", "cem+im"), ("ant", "cem_td3"),
        ("ant", "td3"), ("swimmer", "cem+relu"), ("swimmer", "cem")]}
    assert set(reproduce.figure_runs(results, "")) == {
        ("hopper", "cem_td3"), ("hopper", "cem"), ("ant", "cem_td3"), ("ant", "td3"),
        ("swimmer", "cem")}
    assert set(reproduce.figure_runs(results, "importance_mixing")) == {
        ("hopper", "cem_td3"), ("hopper", "cem"), ("hopper", "cem+im")}
    assert set(reproduce.figure_runs(results, "action_noise_relu")) == {
        ("swimmer", "cem+relu"), ("swimmer", "cem")}


def test_a_run_stopped_by_a_signal_is_reported_as_stopped_not_failed(tmp_path, monkeypatch, capsys):
    """A runner that exits 128 + SIGTERM saved a checkpoint (the next call resumes it): the plan
    says so, where any other non-zero exit is a failure with the run's last lines."""
    import signal

    class Exited:
        def __init__(self, code):
            self.returncode = code

        def wait(self, timeout=None):
            return self.returncode

    codes, real_popen = iter([128 + signal.SIGTERM, 3]), reproduce.subprocess.Popen

    def popen(cmd, *args, **kwargs):  # the runner exits at once with the next code; git runs
        return Exited(next(codes)) if "experiments.run" in cmd else real_popen(cmd, *args, **kwargs)

    monkeypatch.setattr(reproduce.subprocess, "Popen", popen)
    args = ["--envs", "toy_terminating", "--algos", "cem", "--seeds", "1", "--runs",
            str(tmp_path / "runs"), "--results", str(tmp_path / "results")]
    reproduce.main(args)
    out = capsys.readouterr().out
    assert "toy_terminating cem: stopped by a signal (exit 143)" in out and "failed" not in out
    reproduce.main(args)
    assert "toy_terminating cem failed (exit 3)" in capsys.readouterr().out


def test_the_commit_named_for_a_copy_of_the_tree_wins_over_its_git_history(monkeypatch):
    """A tree copied to another machine may carry a stale .git: `$CEMRL_COMMIT` names the code."""
    monkeypatch.setenv("CEMRL_COMMIT", "0123456789abcdef")
    assert reproduce.head_commit() == "0123456"
    monkeypatch.delenv("CEMRL_COMMIT")
    assert reproduce.head_commit() != "0123456"


def test_a_stopped_run_says_what_is_left_at_its_last_generations_pace(tmp_path):
    """Two seeds, 30 generations: seed 0 gains 100 steps a generation, then 300 over its last
    ten; seed 1 gains 400 throughout. Generations take 2 s, one 9 s. With the budget at 12,000
    and a window of 10: seed 0 (at 5,000) needs ceil(7,000 / 300) = 24 generations, seed 1 (at
    12,000) none; the median generation is 2 s: ~48 s. A final-evaluation row is not a
    generation."""
    run = tmp_path / "run"
    run.mkdir()
    fields = ["seed", "generation", "env_steps", "wall_time", "final_eval"]
    with open(run / "metrics.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(fields)
        wall = 0.0
        for g in range(1, 31):
            wall += 9.0 if g == 25 else 2.0
            steps0 = 100 * min(g, 20) + 300 * max(g - 20, 0)
            writer.writerow([0, g, steps0, wall, 0])
            writer.writerow([1, g, 400 * g, wall, 0])
        writer.writerow([1, 30, 12000, wall + 50.0, 1])
    line = reproduce.pace(run, 12_000, window=10)
    assert line.startswith("counted steps per seed 5,000 to 12,000 (42% to 100% of 12,000)")
    assert "~24 generations (seed 0: 300 steps a generation) x 2.0 s = ~48 s" in line
    # Every seed at the budget: the steps alone; no generation yet: nothing to say.
    assert reproduce.pace(run, 5_000, window=10) == (
        "counted steps per seed 5,000 to 12,000 (100% to 240% of 5,000)")
    assert reproduce.pace(tmp_path, 12_000) is None
    # A run resumed from the checkpoint before its last row logs that generation again: one row
    # a generation counts (two rows of generation 30 in a row would divide by zero).
    with open(run / "metrics.csv", "a", newline="") as f:
        csv.writer(f).writerow([0, 30, 5000, 67.0, 0])
    assert "~24 generations (seed 0: 300 steps a generation) x 2.0 s" in reproduce.pace(
        run, 12_000, window=10)
