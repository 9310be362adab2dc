"""Programs compiled beside the training: a process that ends while one still compiles keeps its
exit status (the command line ends at once, a library caller's interpreter waits), where
finalizing the interpreter under a running XLA compile aborts it (exit 134)."""

from __future__ import annotations

import subprocess
import sys

import pytest

CHILD = """
import sys, time
import jax, jax.numpy as jnp
from experiments.compiling import beside, compiling, exit_now

def chain(x):  # a program that takes seconds to compile
    for i in range(300):
        x = jnp.sin(x @ x.T) + i
    return x

beside("a long program", lambda: jax.jit(chain).lower(jnp.ones((64, 64))).compile())
time.sleep(0.5)
print("compiling at exit:", compiling(), flush=True)
if sys.argv[1] == "command line":
    exit_now(143)  # as experiments.run ends a run stopped by SIGTERM
"""


@pytest.mark.parametrize("how, status", [("command line", 143), ("library", 0)])
def test_a_process_ending_while_a_program_compiles_beside_keeps_its_exit_status(how, status):
    done = subprocess.run([sys.executable, "-c", CHILD, how], capture_output=True, text=True,
                          timeout=300)
    assert "compiling at exit: True" in done.stdout, done.stdout + done.stderr
    assert done.returncode == status, done.stderr
