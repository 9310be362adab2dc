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
from conftest import CLI_TINY_ARGS

from cemrl_jax import distributed

HERE = Path(__file__).parent
ROOT = HERE.parent
TIMEOUT = 600
CLOSE_GENERATIONS = 6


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


def test_sharded_seeds_equal_each_device_s_seeds_on_one_device():
    """CEM-TD3, 4 seeds over 4 CPU devices: every leaf of the final state and of the metrics, per
    seed, bit for bit what one device gives each device's seeds."""
    run_script("seeds")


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


@pytest.mark.parametrize(
    "args, message",
    [
        (["num_seeds=4", "devices=3"], "error: num_seeds=4 does not divide evenly over devices=3"),
        (["num_seeds=4", "devices=8"], "error: devices=8 but JAX sees 4 devices (cpu)"),
        (["devices=abc"], "error: devices='abc' must be a count >= 1, or auto"),
    ],
)
def test_bad_device_counts_are_refused_in_one_line_before_compiling(tmp_path, args, message):
    run_dir = tmp_path / "run"
    command = [sys.executable, "-m", "experiments.run", *CLI_TINY_ARGS, *args]
    result = subprocess.run(
        [*command, f"hydra.run.dir={run_dir}"],
        cwd=ROOT,
        env=forced_env(4),
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(message), result.stderr
    assert "compiling" not in result.stdout + result.stderr


def test_the_cli_on_2_devices_equals_1_device_to_float_rounding(tmp_path):
    """`devices=2 num_seeds=2` (one seed a device; after the first seed retires the other runs
    alone) against `devices=1`: the same rows and counters; the floats of the first
    CLOSE_GENERATIONS generations within 1e-4 (the driver compiled for several devices rounds the
    gradients' sums differently on CPU, and training then amplifies the difference)."""
    import numpy as np
    from conftest import metrics_without_wall_time

    runs = {}
    for devices in (2, 1):
        run_dir = tmp_path / f"devices{devices}"
        result = subprocess.run(
            [
                sys.executable,
                "-m",
                "experiments.run",
                *CLI_TINY_ARGS,
                f"devices={devices}",
                "tensorboard=false",
                f"compile_cache={tmp_path / 'cache'}",
                f"hydra.run.dir={run_dir}",
            ],
            cwd=ROOT,
            env=forced_env(2),
            capture_output=True,
            text=True,
            timeout=TIMEOUT,
        )
        assert result.returncode == 0, result.stderr
        runs[devices] = metrics_without_wall_time(run_dir)
    header, *sharded = runs[2]
    assert runs[1][0] == header
    one = runs[1][1:]
    assert len(sharded) == len(one)
    exact = [header.index(c) for c in ("seed", "generation", "env_steps", "final_eval")]
    generation = header.index("generation")
    for a, b in zip(sharded, one, strict=True):
        assert [a[i] for i in exact] == [b[i] for i in exact]
        if int(a[generation]) > CLOSE_GENERATIONS:
            continue  # training amplifies the last-bit differences: later rows drift apart
        x = np.array([v or "nan" for v in a], float)
        y = np.array([v or "nan" for v in b], float)
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5, equal_nan=True)
