"""Registers, spills and shared memory of the hand-written learner kernels, compiled offline.

Lowers one actor step and one critic step (`actor_step_impl` / `critic_step_impl = pallas`,
cemrl_jax/kernels/) at a task's sizes for a CUDA card, no GPU needed, then compiles every
kernel's Triton IR to PTX and SASS with the `triton` package (`pip install triton`, which
brings its own `ptxas`), and prints what each kernel uses per thread and per program:

    python -m benchmarks.kernel_resources --obs 27 --action 8       # ant's sizes, sm_90
    python -m benchmarks.kernel_resources --cc 80 --set kernel_warps=8   # another card, more warps

A kernel that spills registers or needs more shared memory than the card has (227 KiB on an
H100) will be slow or fail on it; this finds out before anything runs on a GPU. The
`triton` package compiles the IR on its own (the same dialect as jaxlib's Triton, not the same
build), so the numbers are its compiler's: a check, not the card's binary.
"""

from __future__ import annotations

import contextlib
import io
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp

from benchmarks.common import benchmark_parser, parse_overrides, table
from cemrl_jax.config import Config


def capture_triton_ir(config: Config, obs: int, action: int) -> list[tuple[str, str]]:
    """(kernel name, Triton IR text) of every kernel of one actor and one critic step."""
    from jax._src.pallas.triton import pallas_call_registration as registration

    from cemrl_jax.kernels import actor_step, critic_step, layouts
    from cemrl_jax.kernels.common import Backend, Dims
    from cemrl_jax.networks import make_actor, make_critic, matmul_precision
    from cemrl_jax.replay import Transition
    from cemrl_jax.td3 import make_td3

    dims = Dims.of(config, obs, action)
    actor, critic = make_actor(config, action), make_critic(config)
    actor_params = actor.init(jax.random.key(0), jnp.zeros((1, obs)))
    critic_params = critic.init(jax.random.key(1), jnp.zeros((1, obs)), jnp.zeros((1, action)))
    td3 = make_td3(config, actor, critic)
    kwargs = dict(max_action=1.0, precision=matmul_precision(config.matmul_precision),
                  backend=Backend(False, config.kernel_warps, config.kernel_stages,
                                  config.kernel_rows))
    a_step = actor_step.make_actor_step(dims, lr=config.actor_lr, **kwargs)
    c_step = critic_step.make_critic_step(dims, config, **kwargs)
    head = actor_step.critic_head(dims, critic_params)
    b = config.batch_size
    batch = Transition(jnp.zeros((b, obs)), jnp.zeros((b, action)), jnp.zeros(b),
                       jnp.zeros((b, obs)), jnp.zeros(b))

    def actor_fn(params):
        return a_step(actor_step.init_padded(dims, params), head, batch.obs)

    def critic_fn(state):
        padded_actor = layouts.pad_actor(dims, actor_params)
        return c_step(critic_step.to_padded(dims, state), padded_actor, batch, batch.action)

    captured = []
    lower = registration.lowering.lower_jaxpr_to_triton_module

    def keep(jaxpr, *args, **kwargs):  # every pallas_call's Triton module, as it is lowered
        result = lower(jaxpr, *args, **kwargs)
        name = jaxpr.debug_info.func_name.strip("_") if jaxpr.debug_info else "kernel"
        captured.append((name, result.module.operation.get_asm()))  # the steps name them
        return result

    registration.lowering.lower_jaxpr_to_triton_module = keep
    try:
        for fn, arg in ((actor_fn, actor_params), (critic_fn, td3.init_critic(critic_params))):
            jax.jit(fn).trace(arg).lower(lowering_platforms=("cuda",))
    finally:
        registration.lowering.lower_jaxpr_to_triton_module = lower
    return captured


def compile_kernel(ir: str, cc: int, num_warps: int, num_stages: int) -> dict:
    """Compile Triton IR with the `triton` package; its ptxas' register and spill counts."""
    import triton
    from triton.backends.compiler import GPUTarget

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "kernel.ttir"
        path.write_text(ir)
        kernel = triton.compile(str(path), target=GPUTarget("cuda", cc, 32),
                                options={"num_warps": num_warps, "num_stages": num_stages})
        ptx = Path(tmp) / "kernel.ptx"
        ptx.write_text(kernel.asm["ptx"])
        ptxas = Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / "ptxas"
        arch = f"sm_{cc}a" if cc >= 90 else f"sm_{cc}"
        report = subprocess.run([str(ptxas), f"-arch={arch}", "-v", str(ptx), "-o", "/dev/null"],
                                capture_output=True, text=True, check=True).stderr

    def number(pattern):
        match = re.search(pattern, report)
        return int(match.group(1)) if match else 0

    return {
        "registers": number(r"Used (\d+) registers"),
        "spill_stores_B": number(r"(\d+) bytes spill stores"),
        "spill_loads_B": number(r"(\d+) bytes spill loads"),
        "shared_KiB": round(kernel.metadata.shared / 1024, 1),
    }


def main(argv=None):
    parser = benchmark_parser(__doc__)
    parser.add_argument("--obs", type=int, default=27, help="observation size (ant: 27)")
    parser.add_argument("--action", type=int, default=8, help="action size (ant: 8)")
    parser.add_argument("--cc", type=int, default=90, help="compute capability (H100/H200: 90)")
    args = parser.parse_args(argv)
    try:
        import triton
    except ImportError:
        print("error: this needs the `triton` package: pip install triton", file=sys.stderr)
        sys.exit(2)
    config = Config(env="toy", **parse_overrides(args.set))
    with contextlib.redirect_stdout(io.StringIO()):
        kernels = capture_triton_ir(config, args.obs, args.action)
    rows = []
    for name, ir in kernels:
        rows.append({"kernel": name, **compile_kernel(ir, args.cc, config.kernel_warps,
                                                      config.kernel_stages)})
    print(f"offline compile: triton {triton.__version__} for sm_{args.cc}, "
          f"kernel_warps={config.kernel_warps}, kernel_stages={config.kernel_stages}, "
          f"kernel_rows={config.kernel_rows} | "
          f"jax {jax.__version__} | "
          f"obs {args.obs}, action {args.action}, actor {config.actor_hidden}, "
          f"critic {config.critic_hidden}, batch {config.batch_size}")
    print(table(rows, ["kernel", "registers", "spill_stores_B", "spill_loads_B", "shared_KiB"]))
    if args.json:
        import json

        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
