"""The benchmark harness itself: timing lock, override parsing, the algorithms table's reader.

No benchmark is timed here (speed claims live in benchmarks/, never in tests); these check the
pieces whose failure would make a benchmark's numbers wrong without any error.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from benchmarks.algorithms import summarize
from benchmarks.common import exclusive, parse_overrides

ROOT = Path(__file__).resolve().parents[1]

_HOLDER = textwrap.dedent(
    """
    import sys, time
    from benchmarks.common import exclusive
    with exclusive():
        start = time.time()
        time.sleep(1.5)
        with exclusive():  # re-entrant: the process holds the lock already
            time.sleep(0.1)
        print(start, time.time())
    """
)


def test_exclusive_lets_one_process_time_at_a_time(tmp_path):
    env = {**os.environ, "BENCH_LOCK": str(tmp_path / "lock"), "PYTHONPATH": str(ROOT)}
    procs = [
        subprocess.Popen([sys.executable, "-c", _HOLDER], env=env, stdout=subprocess.PIPE,
                         text=True, cwd=ROOT)
        for _ in range(3)
    ]
    spans = sorted(tuple(map(float, p.communicate(timeout=120)[0].split())) for p in procs)
    assert all(p.returncode == 0 for p in procs)
    for (_, end), (start, _) in zip(spans, spans[1:], strict=False):
        assert start >= end, f"two processes held the lock at once: {spans}"


def test_exclusive_without_a_lock_file_is_a_no_op(monkeypatch):
    monkeypatch.delenv("BENCH_LOCK", raising=False)
    start = time.perf_counter()
    with exclusive(), exclusive():
        pass
    assert time.perf_counter() - start < 1.0


def test_parse_overrides_types_values():
    assert parse_overrides(["episode_length=200", "actor_hidden=[64,64]", "env=hopper",
                            "flat_optimizer=True", "actor_lr=3e-4", "presample_draws=true",
                            "layer_norm=False"]) == {
        "episode_length": 200, "actor_hidden": [64, 64], "env": "hopper",
        "flat_optimizer": True, "actor_lr": 3e-4, "presample_draws": True, "layer_norm": False,
    }


def test_summarize_reads_each_seeds_last_row(tmp_path):
    (tmp_path / "metrics.csv").write_text(
        "seed,generation,env_steps,eval_env_steps,wall_time,eval_return\n"
        "0,1,100,0,1.0,5.0\n"
        "1,1,120,0,1.0,7.0\n"
        "0,2,210,100,2.0,9.0\n"
        "1,2,230,120,2.5,13.0\n"
    )
    (tmp_path / "run.log").write_text(
        "[x][INFO] td3 on toy (toy, obs 2, action 2) | seeds 0..1 | 200 steps | cpu | ~0.01 GiB "
        "| /tmp\n[x][INFO] compiled in 12.5 s (init 1.0 s, 1 generation 11.5 s)\n"
    )
    row = summarize(str(tmp_path))
    assert row["seeds"] == 2 and row["generations"] == 2 and row["steps"] == 220.0
    assert row["return_mean"] == pytest.approx(11.0) and row["return_std"] == pytest.approx(2.0)
    assert row["train_s"] == 2.5 and row["compile_s"] == 12.5 and row["device"] == "cpu"
    assert row["curves"] == {"0": [[0.0, 5.0], [100.0, 9.0]], "1": [[0.0, 7.0], [120.0, 13.0]]}


def test_summarize_curve_keeps_only_evaluated_rounds(tmp_path):
    (tmp_path / "metrics.csv").write_text(
        "seed,generation,env_steps,eval_env_steps,wall_time,eval_return,evaluated\n"
        "0,1,100,0,1.0,5.0,1\n"
        "0,2,210,0,2.0,5.0,0\n"
        "0,3,320,210,3.0,8.0,1\n"
    )
    row = summarize(str(tmp_path))
    assert row["curves"] == {"0": [[0.0, 5.0], [210.0, 8.0]]} and row["return_mean"] == 8.0


@pytest.mark.parametrize("name", sorted(__import__("benchmarks.suite").suite.JOBS))
def test_every_suite_job_parses_and_names_real_fields(name):
    """A typo in a named job would only show on the GPU machine, after a paid start."""
    import dataclasses
    import importlib

    from benchmarks.suite import JOBS
    from cemrl_jax import Config
    from experiments.driver import RunOptions

    module, *job_args = JOBS[name]
    args = importlib.import_module(module).make_parser().parse_args([*job_args, "--json", "x"])
    known = {f.name for f in dataclasses.fields(Config)} | {
        f.name for f in dataclasses.fields(RunOptions)}
    for key in parse_overrides(getattr(args, "set", [])):
        assert key in known, f"job {name}: unknown override {key}"
    if module in ("benchmarks.throughput", "benchmarks.floor"):
        from benchmarks.common import parse_variants

        for label, changes in parse_variants(args.variants):
            assert set(changes) <= known, f"job {name}: variant {label!r}"
    if module == "benchmarks.algorithms":
        from benchmarks.algorithms import ALGOS

        assert set(args.algos.split(",")) <= set(ALGOS), f"job {name}: {args.algos}"


_TINY_SET = ["episode_length=10", "actor_hidden=(16,)", "critic_hidden=(32,32)", "batch_size=16",
             "buffer_size=1000", "num_eval_episodes=2", "start_steps=100", "total_steps=1000"]


def test_throughput_compares_each_seed_count_with_its_own_floor(monkeypatch, capsys):
    """The n-seed rows are divided by a floor measured n seeds wide (env batch and learners)."""
    from benchmarks import throughput

    env_batches, learner_seeds = [], []
    real_env, real_end_to_end = throughput.env_step_seconds, throughput.end_to_end

    def env_step_seconds(env, batch, steps=200):
        env_batches.append(batch)
        return real_env(env, batch, steps=5)

    def learner_step_seconds(config, obs_size, action_size, steps=2000, num_seeds=1):
        learner_seeds.append(num_seeds)  # timed for real in test_floor_rows_name_their_seeds...
        return 1e-4 * num_seeds, 2e-4 * num_seeds, 1e-6  # critic, actor, empty loop: s a step

    def end_to_end(config, num_seeds, generations):  # one seed count timed for real
        if num_seeds == 1:
            return real_end_to_end(config, num_seeds, generations)
        return {"compile_s": 1.0, "gen_s": 0.5, "counted_steps_per_gen": 100.0,
                "env_steps_per_s": 1.0, "run_1M_s": 3.0}

    monkeypatch.setattr(throughput, "env_step_seconds", env_step_seconds)
    monkeypatch.setattr(throughput, "learner_step_seconds", learner_step_seconds)
    monkeypatch.setattr(throughput, "end_to_end", end_to_end)
    throughput.main(["--envs", "toy", "--seeds", "1,2", "--phase-seeds", "2", "--pops", "10",
                     "--generations", "1", "--repeats", "1", "--loop-unroll", "1",
                     "--no-baseline", "--set", *_TINY_SET])
    out = capsys.readouterr().out
    assert sorted(env_batches) == [12, 24] and sorted(learner_seeds) == [1, 2]  # pop 10 + 2 evals
    rows = [eval(line) for line in out.splitlines() if line.startswith("{'env'")]
    e2e = {r["seeds"]: r for r in rows if "gen_s" in r}
    (phase,) = [r for r in rows if "rollouts_s" in r]
    assert set(e2e) == {1, 2} and phase["seeds"] == 2
    for r in e2e.values():
        assert r["x_floor"] == pytest.approx(r["gen_s"] / r["gen_floor_s"])
    assert e2e[1]["gen_floor_s"] != e2e[2]["gen_floor_s"]  # two floors, not one reused
    (floor,) = [r for r in rows if r.get("floor_seeds") == 2]
    for part in ("rollouts", "critic_blocks", "actor_blocks"):  # each part against its own floor
        assert phase[f"{part}_x_floor"] == pytest.approx(
            phase[f"{part}_s"] / floor[f"{part}_floor_s"])
    assert phase["rollouts_s"] > 0 and phase["critic_blocks_s"] > 0  # timed; actor_blocks is a
    # difference of two timings, which noise can make negative on a model this small
    assert phase["actor_blocks_s"] == pytest.approx(
        phase["gradient_phase_s"] - phase["critic_blocks_s"])


def test_throughput_variants_time_each_config_side_by_side(monkeypatch, capsys, tmp_path):
    """`--variants`: one row per (seeds, variant), each timed with its own overrides on top of
    `--set`; a misspelt key stops the benchmark before anything is timed."""
    import json

    from benchmarks import throughput

    timed = []

    def end_to_end(config, num_seeds, generations):
        timed.append((num_seeds, config.presample_draws, config.flat_optimizer,
                      config.episode_length))
        return {"compile_s": 1.0, "gen_s": 2.0 + len(timed), "counted_steps_per_gen": 100.0,
                "env_steps_per_s": 1.0, "run_1M_s": 3.0}

    monkeypatch.setattr(throughput, "end_to_end", end_to_end)
    out_json = tmp_path / "tp.json"
    args = ["--envs", "toy", "--seeds", "1,3", "--no-phases", "--no-baseline", "--no-floors",
            "--set", *_TINY_SET, "--json", str(out_json)]
    throughput.main([*args, "--variants", "default; presample_draws=true flat_optimizer=true"])
    assert timed == [(1, False, False, 10), (1, True, True, 10),
                     (3, False, False, 10), (3, True, True, 10)]
    rows = json.loads(out_json.read_text())["end_to_end"]
    assert [(r["seeds"], r["variant"]) for r in rows] == [
        (1, "default"), (1, "presample_draws=true flat_optimizer=true"),
        (3, "default"), (3, "presample_draws=true flat_optimizer=true")]
    assert "| toy | presample_draws=true flat_optimizer=true | 3 |" in capsys.readouterr().out

    timed.clear()
    with pytest.raises(SystemExit, match="unknown Config keys \\['presample_draw'\\]"):
        throughput.main([*args, "--variants", "default;presample_draw=true"])
    assert timed == []


def test_variant_phases_break_down_every_variant(monkeypatch, capsys, tmp_path):
    """`--variant-phases`: one breakdown row per variant, each phase timed with its overrides
    (a fixed amount of work, where whole generations of variants that train apart differ)."""
    import json

    from benchmarks import throughput

    timed = []

    def phases(config, repeats, num_seeds):
        timed.append((num_seeds, config.actor_step_impl, config.flat_optimizer))
        return {"rollouts_s": 1.0, "critic_blocks_s": float(len(timed))}

    monkeypatch.setattr(throughput, "phases", phases)
    monkeypatch.setattr(throughput, "end_to_end", lambda config, n, g: {"gen_s": 1.0})
    out_json = tmp_path / "tp.json"
    throughput.main(["--envs", "toy", "--seeds", "1", "--phase-seeds", "1,2", "--no-baseline",
                     "--no-floors", "--set", *_TINY_SET, "--json", str(out_json),
                     "--variant-phases", "--variants", "default;flat_optimizer=true"])
    assert timed == [(1, "auto", False), (1, "auto", True), (2, "auto", False), (2, "auto", True)]
    rows = json.loads(out_json.read_text())["phases"]
    assert [(r["seeds"], r["variant"], r["critic_blocks_s"]) for r in rows] == [
        (1, "default", 1.0), (1, "flat_optimizer=true", 2.0),
        (2, "default", 3.0), (2, "flat_optimizer=true", 4.0)]
    assert "| toy | flat_optimizer=true | 2 | 10 | 1 |" in capsys.readouterr().out


def test_floor_rows_name_their_seeds_and_batch():
    from benchmarks import floor
    from cemrl_jax import Config

    config = Config(env="toy", loop_unroll=1, **parse_overrides(_TINY_SET))
    rows = floor.measure(["toy"], "mjx", config, seeds=(1, 3))
    assert [(r["seeds"], r["batch"]) for r in rows] == [(1, 12), (3, 36)]
    for r in rows:
        expected = floor.generation_floor(r["env_step_ms"] / 1e3, r["critic_step_us"] / 1e6,
                                          r["actor_step_us"] / 1e6, config,
                                          config.pop_size * config.episode_length)
        assert r["gen_floor_s"] == pytest.approx(expected) and r["gen_floor_s"] > 0


def test_floor_variants_measure_each_setting_on_top_of_set(monkeypatch, tmp_path):
    """Each `--variants` entry is measured with its overrides over `--set`'s, in order, its rows
    labelled and saved as they come; an unknown key stops before anything is measured."""
    import json

    from benchmarks import floor

    measured = []

    def measure(envs, backend, config, parts, seeds):
        measured.append((config.presample_draws, config.kernel_stages, config.batch_size))
        return [{"env": envs[0], "seeds": n, "critic_step_us": float(len(measured))}
                for n in seeds]

    monkeypatch.setattr(floor, "measure", measure)
    out_json = tmp_path / "floor.json"
    args = ["--envs", "toy", "--parts", "learner", "--seeds", "1,3", "--set", *_TINY_SET,
            "--json", str(out_json)]
    floor.main([*args, "--variants", "default;presample_draws=true kernel_stages=2"])
    assert measured == [(False, 3, 16), (True, 2, 16)]
    rows = json.loads(out_json.read_text())["rows"]
    assert [(r["variant"], r["seeds"], r["critic_step_us"]) for r in rows] == [
        ("default", 1, 1.0), ("default", 3, 1.0),
        ("presample_draws=true kernel_stages=2", 1, 2.0),
        ("presample_draws=true kernel_stages=2", 3, 2.0)]
    measured.clear()
    with pytest.raises(SystemExit, match="unknown Config keys \\['kernel_stage'\\]"):
        floor.main([*args, "--variants", "default;kernel_stage=2"])
    assert measured == []


def test_algorithms_resume_continues_its_own_run_and_refuses_another(tmp_path, capsys):
    """`--resume` picks up a run the directory holds; a run of other settings is an error."""
    import json

    from conftest import CLI_TINY_ARGS

    from benchmarks import algorithms

    skip = ("env=", "num_seeds=", "total_steps=", "checkpoint_every=")
    tiny = [a for a in CLI_TINY_ARGS if not a.startswith(skip)]
    def args(total_steps=600):
        return ["--env", "toy_terminating", "--algos", "cem", "--seeds", "2", "--total-steps",
                str(total_steps), "--runs", str(tmp_path), "--set", *tiny, "compile_cache=null"]

    run_dir = tmp_path / "toy_terminating-cem"
    assert not algorithms.saved_run(str(run_dir), {})  # nothing there yet

    algorithms.main([*args(), "--json", str(tmp_path / "first.json")])
    (first,) = json.load(open(tmp_path / "first.json"))["rows"]
    assert first["finished"] and first["steps"] >= 600
    assert algorithms.saved_run(str(run_dir), {"total_steps": 600, "compile_cache": None})

    algorithms.main([*args(), "--resume", "--json", str(tmp_path / "again.json")])
    (again,) = json.load(open(tmp_path / "again.json"))["rows"]
    assert "resumed cem" in capsys.readouterr().out
    assert again["finished"] and again["steps"] == first["steps"]  # continued, not retrained
    assert again["curves"] == first["curves"]

    with pytest.raises(ValueError, match="total_steps 600 -> 900"):
        algorithms.main([*args(total_steps=900), "--resume"])


def test_algorithms_reports_why_a_run_failed(tmp_path, capsys):
    """A runner that fails by itself (here: an unknown config key) has its error in the row."""
    import json

    from benchmarks import algorithms

    algorithms.main(["--env", "toy", "--algos", "cem", "--seeds", "1", "--total-steps", "100",
                     "--runs", str(tmp_path), "--set", "no_such_key=1",
                     "--json", str(tmp_path / "rows.json")])
    (row,) = json.load(open(tmp_path / "rows.json"))["rows"]
    assert not row["finished"] and row["exit"] != 0
    assert "no_such_key" in row["error"]
    assert "cem failed" in capsys.readouterr().out


def test_bounds_count_the_critic_steps_matmul_work():
    """benchmarks.bounds: a critic step's FLOPs are at least its matmuls' (hand-counted) and not
    far above (the elementwise work and Adam are small beside them); the bounds are FLOPs and
    bytes over the card's peaks."""
    from conftest import tiny_config

    from benchmarks import bounds

    config = tiny_config(batch_size=64)
    rows = bounds.rows_for(config, 1, bounds.CARDS["h100"])
    critic = next(r for r in rows if r["phase"].startswith("critic step"))
    obs, act, b = 2, 2, config.batch_size

    def macs(sizes):
        return sum(x * y for x, y in zip(sizes[:-1], sizes[1:], strict=True))

    q = macs([obs + act, *config.critic_hidden, 1])  # one head, one sample
    pi = macs([obs, *config.actor_hidden, act])
    # target actions (actor), 2 target heads, 2 heads forward, and their backward (2x forward)
    matmul_flops = 2 * b * (pi + 2 * q + 2 * q + 2 * 2 * q)
    flops = critic["MFLOP/step"] * 1e6
    assert matmul_flops * 0.99 <= flops <= 2.0 * matmul_flops, (flops, matmul_flops)
    assert critic["fp32_us"] == pytest.approx(flops / 67e12 * 1e6, rel=1e-2, abs=1e-3)
    assert critic["tf32_us"] < critic["fp32_us"] and critic["kernels"] > 0


SYNTHETIC_HLO = """HloModule m

%fused (p: f32[2]) -> f32[2] {
  ROOT %t = f32[2]{0} tanh(%p)
}

%body (a: (s32[], f32[2])) -> (s32[], f32[2]) {
  %f1 = f32[2]{0} fusion(%x), kind=kLoop, calls=%fused
  %f2 = f32[2]{0} fusion(%f1), kind=kLoop, calls=%fused
  %d = f32[2]{0} dot(%f1, %f2), lhs_contracting_dims={0}
}

%c (a: (s32[], f32[2])) -> pred[] {
  ROOT %c = pred[] fusion(%x), kind=kLoop, calls=%fused
}

%inner (a: (s32[], f32[2])) -> (s32[], f32[2]) {
  %g = f32[2]{0} custom-call(%x), custom_call_target="__cublas$gemm"
}

%outer (a: (s32[], f32[2])) -> (s32[], f32[2]) {
  %h = f32[2]{0} fusion(%x), kind=kLoop, calls=%fused
  %w = (s32[]) while(%t), condition=%c, body=%inner, backend_config={"known_trip_count":{"n":"4"}}
}

%branch_small (a: f32[2]) -> f32[2] {
  ROOT %s = f32[2]{0} fusion(%a), kind=kLoop, calls=%fused
}

%branch_large (a: f32[2]) -> f32[2] {
  %l1 = f32[2]{0} fusion(%a), kind=kLoop, calls=%fused
  %l2 = f32[2]{0} fusion(%l1), kind=kLoop, calls=%fused
  ROOT %l3 = f32[2]{0} fusion(%l2), kind=kLoop, calls=%fused
}

%callee (a: f32[2]) -> f32[2] {
  ROOT %k = f32[2]{0} convolution(%a, %a)
}

ENTRY %main (x: f32[2]) -> f32[2] {
  %e = f32[2]{0} fusion(%x), kind=kLoop, calls=%fused
  %w1 = (s32[]) while(%t), condition=%c, body=%body, backend_config={"known_trip_count":{"n":"5"}}
  %w2 = (s32[]) while(%t), condition=%c, body=%outer, backend_config={"known_trip_count":{"n":"3"}}
  %b = f32[2]{0} conditional(%p, %x, %x), branch_computations={%branch_small, %branch_large}
  ROOT %r = f32[2]{0} call(%x), to_apply=%callee
}
"""


def test_launches_count_each_loop_body_once_per_iteration():
    """benchmarks.bounds.launches on a hand-written module: 1 (entry) + 5 x (1 + 3) + 1 (loop
    w1 and its final condition) + 3 x (1 + 1 + 4 x (1 + 1) + 1) + 1 (w2, with a loop inside)
    + 3 (the larger branch) + 1 (the call) = 60, fused computations never entered; inexact,
    since the branches differ. On a compiled program, a fori_loop of 7 iterations counts 4
    bodies more than one of 3, and a data-dependent while loop makes the count inexact."""
    import jax
    import jax.numpy as jnp

    from benchmarks.bounds import launches

    assert launches(SYNTHETIC_HLO) == (60, False)
    equal_branches = SYNTHETIC_HLO.replace("%branch_small, %branch_large",
                                           "%branch_large, %branch_large")
    assert launches(equal_branches) == (60, True)

    w = jnp.full((8, 8), 0.1)

    def compiled(fn):
        return jax.jit(fn).lower(jnp.ones((4, 8))).compile().as_text()

    def loop(n):
        return lambda x: jax.lax.fori_loop(0, n, lambda i, x: jnp.tanh(x @ w) + i, x)

    (k3, exact3), (k7, exact7) = launches(compiled(loop(3))), launches(compiled(loop(7)))
    assert exact3 and exact7 and k7 > k3 and (k7 - k3) % 4 == 0, (k3, k7)
    per_iteration = (k7 - k3) // 4
    assert k3 >= 3 * per_iteration >= 3
    until = lambda x: jax.lax.while_loop(lambda c: c.sum() < 100.0, lambda c: c @ w + 1.0, x)  # noqa: E731
    assert launches(compiled(until))[1] is False


def test_run_profile_recovers_the_costs_a_run_was_made_of(tmp_path):
    """Calls timed as a * play + b * actor + c, two seeds vmapped (each call as long as its
    longest seed) and a final evaluation in the last call: the fit gives back a, b and c, the
    totals count every call; the first call of each launch (the run's log names a resume after
    generation 12) and a recompile's outlier are left out of the fit; the card is the log's."""
    import csv

    import numpy as np

    from benchmarks.run_profile import main

    a, b, c = 1.7e-3, 1.6e-4, 0.09
    rng = np.random.default_rng(0)
    rows, wall, play_total, actor_total = [], 0.0, 0, 0
    for generation in range(1, 31):
        play = rng.integers(50, 1001, size=2)  # per seed
        actor = rng.integers(0, 10001, size=2)
        final_play = 1000 if generation == 30 else 0
        seconds = a * (play.max() + final_play) + b * actor.max() + c
        # the first call of each launch warms up; generation 20's call recompiled
        wall += seconds + {1: 5.0, 13: 5.0, 20: 60.0}.get(generation, 0.0)  # 5 s: < 4x median
        play_total += int(play.max()) + final_play
        actor_total += int(actor.max())
        for seed in range(2):
            rows.append({"seed": seed, "generation": generation, "wall_time": round(wall, 9),
                         "play_steps": int(play[seed]), "actor_steps": int(actor[seed]),
                         "final_eval": 0})
            if final_play:
                rows.append({**rows[-1], "play_steps": final_play, "actor_steps": 0,
                             "final_eval": 1})
    with open(tmp_path / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    (tmp_path / "run.log").write_text(
        "[2026-12-22 00:29:16][INFO] cem_td3 on ant (mjx, obs 27, action 8) | seed 0 | "
        "1,000,000 steps | NVIDIA H200 | ~0.52 GiB | runs/x\n"
        "[2026-12-22 00:39:01][INFO] resuming runs/x at generation 12 (725,827 steps)\n")

    (row,) = main([str(tmp_path)])
    assert row["ms_per_play_step"] == pytest.approx(1e3 * a, rel=1e-6)
    assert row["ms_per_actor_step"] == pytest.approx(1e3 * b, rel=1e-6)
    assert row["s_per_call"] == pytest.approx(c, rel=1e-6)
    assert (row["calls"], row["generations"], row["card"]) == (30, 30, "NVIDIA H200")
    assert row["fitted_calls"] == 27
    assert (row["play_steps"], row["actor_steps"]) == (play_total, actor_total)
    assert row["train_s"] == pytest.approx(wall)
    assert row["rollouts_share"] == pytest.approx(a * play_total / wall, rel=1e-6)

    # CEM: no gradient steps, no actor_steps column; the fit is a * play + c.
    cem, wall = [], 0.0
    for generation in range(1, 31):
        play = 100 + 37 * (generation % 7)
        wall += a * play + c
        cem.append({"seed": 0, "generation": generation, "wall_time": round(wall, 9),
                    "play_steps": play, "final_eval": 0})
    with open(tmp_path / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(cem[0]))
        writer.writeheader()
        writer.writerows(cem)
    (tmp_path / "run.log").unlink()
    (cem_row,) = main([str(tmp_path)])
    assert cem_row["ms_per_play_step"] == pytest.approx(1e3 * a, rel=1e-6)
    assert cem_row["s_per_call"] == pytest.approx(c, rel=1e-6)
    assert cem_row["ms_per_actor_step"] == 0.0 and cem_row["card"] == "unknown"

    with open(tmp_path / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows[:6])  # three calls, the first one left out of the fit
    with pytest.raises(SystemExit, match="2 calls to fit in the log: too few to fit 3 costs"):
        main([str(tmp_path)])


def test_kernel_trace_counts_only_the_device_streams_kernels():
    """A trace shaped like a card's: two steps of three kernels on a stream, XLA's summary line
    and host events beside them; only the stream's kernels count, per name and per step."""
    from benchmarks.kernel_trace import device_kernels, summarize

    meta = [
        {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
        {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/device:GPU:0"}},
        {"ph": "M", "pid": 2, "tid": 7, "name": "thread_name", "args": {"name": "Stream #7"}},
        {"ph": "M", "pid": 2, "tid": 9, "name": "thread_name", "args": {"name": "XLA Ops"}},
    ]
    kernels = []
    for t0 in (100.0, 200.0):  # a step: dot 10 us, adam 4 us twice, 30 us apart
        kernels += [{"ph": "X", "pid": 2, "tid": 7, "ts": t0, "dur": 10.0, "name": "dot"},
                    {"ph": "X", "pid": 2, "tid": 7, "ts": t0 + 20, "dur": 4.0, "name": "adam"},
                    {"ph": "X", "pid": 2, "tid": 7, "ts": t0 + 30, "dur": 4.0, "name": "adam"}]
    noise = [{"ph": "X", "pid": 2, "tid": 9, "ts": 100.0, "dur": 134.0, "name": "dot"},
             {"ph": "X", "pid": 1, "tid": 3, "ts": 0.0, "dur": 500.0, "name": "python"}]
    found = device_kernels({"traceEvents": meta + kernels + noise})
    assert found == kernels
    rows, total = summarize(found, steps=2)
    assert rows == [
        {"kernel": "dot", "launches/step": 1.0, "us/step": 10.0, "us/launch": 10.0},
        {"kernel": "adam", "launches/step": 2.0, "us/step": 8.0, "us/launch": 4.0},
    ]
    # busy: 18 us a step; wall: first start (100) to last end (234), over 2 steps
    assert total == {"launches/step": 3.0, "busy_us/step": 18.0, "wall_us/step": 67.0}
