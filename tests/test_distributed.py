"""Seeds over devices (cemrl_jax.distributed, the runner's `devices=`): the device count is fixed
when JAX starts, so the sharded checks run in subprocesses with forced CPU devices
(`tests/distributed_script.py`), each compared against the same seeds on one device.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import CLI_TINY_ARGS, SESSION_CACHE

from cemrl_jax import distributed

HERE = Path(__file__).parent
ROOT = HERE.parent
TIMEOUT = 600
CLOSE_GENERATIONS = 6
# The command-line runs here, each with its budget: at most half CLI_TINY_ARGS's (~22 generations).
CLI_BASE = [a for a in CLI_TINY_ARGS if not a.startswith("total_steps=")]


def forced_env(num_devices: int) -> dict[str, str]:
    flags = os.environ.get("XLA_FLAGS", "")
    flags = f"{flags} --xla_force_host_platform_device_count={num_devices}".strip()
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "XLA_FLAGS": flags, "PYTHONPATH": path}


def run_script(*args: str, devices: int = 4) -> None:
    result = subprocess.run(
        [sys.executable, str(HERE / "distributed_script.py"), *args],
        env=forced_env(devices),
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"ok {args[0]}" in result.stdout


def cli(args: list[str], devices: int) -> subprocess.CompletedProcess:
    """`python -m experiments.run *args` with `devices` forced CPU devices."""
    return subprocess.run(
        [sys.executable, "-m", "experiments.run", *args],
        cwd=ROOT,
        env=forced_env(devices),
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )


def run_together(commands: list[list[str]], devices: int) -> None:
    """The processes `commands` at once (one run of several), each with `devices` forced CPU
    devices; each must exit 0."""
    procs = [
        subprocess.Popen(
            command,
            cwd=ROOT,
            env=forced_env(devices),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for command in commands
    ]
    try:
        logs = [p.communicate(timeout=TIMEOUT)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log[-3000:]


def test_a_population_split_over_4_devices_equals_one_device_to_float_rounding():
    run_script("population")


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        return sock.getsockname()[1]


def test_seeds_over_4_devices_of_one_process_or_of_two_equal_each_device_s_seed_alone(tmp_path):
    """CEM-TD3, 4 seeds, one a device: over the 4 devices of two processes with 2 forced CPU
    devices each (`distributed.initialize`, a local coordinator; gathered), over the 4 devices
    of one process, and each device's seed run on one device: every leaf of the final state and
    of the metrics bit for bit the same."""
    out, port = tmp_path / "two_hosts.npz", str(free_port())
    script = [sys.executable, str(HERE / "distributed_script.py"), "process"]
    run_together([[*script, str(i), "2", port, str(out)] for i in range(2)], devices=2)
    run_script("one_process", str(out), "4", devices=4)


def test_a_sharded_checkpoint_restores_onto_2_and_1_devices_bit_for_bit(tmp_path):
    run_script("checkpoint", str(tmp_path / "checkpoints"))


def test_the_device_rule_in_one_line():
    with pytest.raises(ValueError, match=r"^devices=8 but JAX sees 4 devices"):
        distributed.check_devices(8, 8, available=4)
    with pytest.raises(ValueError, match=r"^num_seeds=6 does not divide evenly over devices=4"):
        distributed.check_devices(4, 6, available=4)
    with pytest.raises(ValueError, match=r"^devices=0 must be a count"):
        distributed.check_devices(0, 4, available=4)
    assert distributed.choose_devices("auto", 3) == (1, None)  # one device here
    assert distributed.choose_devices(1, 3) == (1, None)
    assert [distributed.fallback_devices(4, n) for n in (4, 3, 2, 1, 6)] == [4, 3, 2, 1, 3]


REFUSALS = [
    (["num_seeds=4", "devices=3"], "error: num_seeds=4 does not divide evenly over devices=3"),
    (["num_seeds=4", "devices=8"], "error: devices=8 but JAX sees 4 devices (cpu)"),
    (["devices=abc"], "error: devices='abc' must be a count >= 1, or auto"),
    (["pop_devices=3"], "error: pop_size=4 does not divide evenly over pop_devices=3"),
    (["pop_devices=8"], "error: pop_devices=8 but JAX sees 4 devices (cpu)"),
    (["devices=2", "pop_devices=2"], "error: devices=2 and pop_devices=2: shard the seeds or"),
    (["num_processes=2"], "error: num_processes=2 needs process_id=<0..1> and coordinator="),
    (
        ["num_processes=2", "process_id=2", "coordinator=localhost:1"],
        "error: process_id=2 must be in [0, 2)",
    ),
]


def test_bad_device_counts_are_refused_in_one_line_before_compiling(tmp_path):
    """Every case through the command line's `main` (in one process with 4 forced CPU devices):
    exit status 2, one line on stderr, nothing compiled."""
    import json

    cases = [
        [*CLI_TINY_ARGS, *args, f"hydra.run.dir={tmp_path / f'run{i}'}"]
        for i, (args, _) in enumerate(REFUSALS)
    ]
    result = subprocess.run(
        [sys.executable, str(HERE / "distributed_script.py"), "refusals", json.dumps(cases)],
        env=forced_env(4),
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    outcomes = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    assert len(outcomes) == len(REFUSALS), result.stdout + result.stderr
    for (args, message), outcome in zip(REFUSALS, outcomes, strict=True):
        lines = [line for line in outcome["stderr"].splitlines() if line.strip()]
        assert outcome["status"] == 2, (args, outcome)
        assert len(lines) == 1 and lines[0].startswith(message), (args, outcome)
        assert "compiling" not in outcome["stdout"] + outcome["stderr"], (args, outcome)


# The command-line runs below: 2 seeds, each on a device of its own (`devices=2`), every seed in
# the batch to the end; both tests compare against this one run (`straight`, on their worker).
STRAIGHT = [*CLI_BASE, "tensorboard=false", SESSION_CACHE, "retire_seeds=false"]


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> Path:
    """The run dir of STRAIGHT, 1500 steps, with `devices=2` of 2 forced devices."""
    run_dir = tmp_path_factory.mktemp("straight") / "run"
    result = cli([*STRAIGHT, "total_steps=1500", "devices=2", f"hydra.run.dir={run_dir}"],
                 devices=2)
    assert result.returncode == 0, result.stderr
    return run_dir


def test_the_cli_with_a_retirement_and_with_a_split_population_equals_the_straight_run(
    tmp_path, straight
):
    """Against `straight` (seeds over 2 devices, both in the batch to the end): the same run with
    retirements on (`retire_saving=0`: after the first seed retires the other runs alone, sharded
    over 1 of the devices), and one device with each population split over both
    (`pop_devices=2`): the same rows and counters; the floats of the first CLOSE_GENERATIONS
    generations within 1e-4 (a program compiled for other devices rounds the gradients' sums
    differently on CPU, and training then amplifies the difference)."""
    from conftest import metrics_without_wall_time

    runs = {}
    for name, placement in (("retired", ["devices=2", "retire_saving=0"]),
                            ("pop2", ["devices=1", "pop_devices=2", "retire_seeds=false"])):
        run_dir = tmp_path / name
        args = [*CLI_BASE, "total_steps=1500", *placement, "tensorboard=false", SESSION_CACHE,
                f"hydra.run.dir={run_dir}"]
        result = cli(args, devices=2)
        assert result.returncode == 0, result.stderr
        if name == "retired":
            assert "1 seed left: sharded over 1 of the devices" in result.stdout + result.stderr
        runs[name] = metrics_without_wall_time(run_dir)
    header, *one = metrics_without_wall_time(straight)
    exact = [header.index(c) for c in ("seed", "generation", "env_steps", "final_eval")]
    generation = header.index("generation")
    # A retirement: every row's counters equal. A split population plays each episode in
    # another batch shape, so its physics rounds differently too, and on this terminating task
    # the episode lengths part after some tens of generations: only the first rows compare.
    for sharded, all_rows in ((runs["retired"], True), (runs["pop2"], False)):
        assert sharded[0] == header
        assert_close_rows(sharded[1:], one, exact, generation, all_rows)


def assert_close_rows(sharded, one, exact, generation, all_rows: bool) -> None:
    import numpy as np

    if all_rows:
        assert len(sharded) == len(one)
    for a, b in zip(sharded, one, strict=all_rows):
        if all_rows or int(a[generation]) <= CLOSE_GENERATIONS:
            assert [a[i] for i in exact] == [b[i] for i in exact]
        if int(a[generation]) > CLOSE_GENERATIONS:
            continue  # training amplifies the last-bit differences: later rows drift apart
        x = np.array([v or "nan" for v in a], float)
        y = np.array([v or "nan" for v in b], float)
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5, equal_nan=True)


def run_processes(args_of, num_processes: int = 2, devices: int = 1) -> None:
    """`python -m experiments.run` as `num_processes` processes of one run (a local
    coordinator); `args_of(i)` is process i's arguments."""
    port = str(free_port())
    run = [sys.executable, "-m", "experiments.run"]
    placement = [f"num_processes={num_processes}", f"coordinator=localhost:{port}"]
    commands = [[*run, *args_of(i), *placement, f"process_id={i}"] for i in range(num_processes)]
    run_together(commands, devices)


def test_the_cli_as_two_processes_resumed_equals_one_process_bit_for_bit(tmp_path, straight):
    """Two processes of one device each (`num_processes=2`), then both resumed with a larger
    budget (process 0's checkpoint, broadcast), against one process with 2 devices run straight
    through (`straight`): process 0's metrics.csv equals it, bit for bit; only process 0 writes
    the run."""
    from conftest import metrics_without_wall_time

    dirs = [tmp_path / f"process{i}" for i in range(2)]
    run_processes(lambda i: [*STRAIGHT, "total_steps=800", f"hydra.run.dir={dirs[i]}"])
    assert (dirs[0] / "checkpoints").is_dir() and (dirs[0] / "policy").is_dir()
    assert not (dirs[1] / "checkpoints").exists() and not (dirs[1] / "metrics.csv").exists()
    run_processes(lambda i: [f"resume={dirs[i]}", "total_steps=1500"])
    # The first budget's final evaluations are rows of the resumed run alone (the evaluation
    # changes no state), and a seed that waited at the first budget logs its later generations
    # after the other's: per seed, the rest is the uninterrupted run's.
    header, *rows = metrics_without_wall_time(dirs[0])
    final, steps = header.index("final_eval"), header.index("env_steps")
    first = [r for r in rows if r[final] in ("1", "True") and int(r[steps]) < 1500]
    assert len(first) == 2  # one a seed
    kept = [r for r in rows if r not in first]
    ref_header, *ref = metrics_without_wall_time(straight)
    assert header == ref_header
    seed, generation = header.index("seed"), header.index("generation")

    def by_seed(table):
        return sorted(table, key=lambda r: (int(r[seed]), int(r[generation]), r[final]))

    assert by_seed(kept) == by_seed(ref)
