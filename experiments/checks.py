"""Runs that would not do what their options say: refused before anything compiles.

`cemrl_jax.Config` checks that each value is valid; these are combinations that are valid but
silently change nothing or change the algorithm: physics options on a pure-JAX task, and a
critic-based algorithm whose budget ends before its first gradient step.
"""

from __future__ import annotations

from cemrl_jax.config import Config
from cemrl_jax.envs import TOY_ENVS

# Config fields that only the Brax physics reads, and the value that leaves them out.
PHYSICS_OPTIONS = {
    "backend": "mjx",
    "physics": "jax",
    "solver_iterations": 0,
    "solver_ls_iterations": 0,
    "warp_worlds": 0,
    "warp_contacts_per_world": 0,
    "warp_graph_mode": "auto",
    "warp_fuse_frames": True,
    "linesearch": "auto",
    "pg_loop": "auto",
}
# The solver-loop options (cemrl_jax.solver_loops) and the (backend, physics) whose solver has them.
LOOP_OPTIONS = {
    "linesearch": ("mjx", "jax"),
    "pg_loop": ("generalized", "jax"),
}
WARP_OPTIONS = tuple(name for name in PHYSICS_OPTIONS if name.startswith("warp_"))


def useless_options(config: Config) -> list[str]:
    """One message per option that would do nothing, or silently make the run another one."""
    problems = []
    if config.env in TOY_ENVS:
        for name, inert in PHYSICS_OPTIONS.items():
            value = getattr(config, name)
            if value != inert:
                problems.append(
                    f"{name}={value} does nothing for env={config.env} (a pure-JAX task without "
                    f"Brax physics); leave it at {inert}"
                )
    elif config.physics != "warp":
        for name in WARP_OPTIONS:
            if getattr(config, name) != PHYSICS_OPTIONS[name]:
                problems.append(
                    f"{name}={getattr(config, name)} applies to physics=warp only "
                    f"(physics={config.physics})"
                )
    if config.env not in TOY_ENVS:
        for name, physics in LOOP_OPTIONS.items():
            if getattr(config, name) != PHYSICS_OPTIONS[name] and (
                config.backend, config.physics
            ) != physics:
                problems.append(
                    f"{name}={getattr(config, name)} applies to backend={physics[0]} "
                    f"physics={physics[1]} only (here backend={config.backend} "
                    f"physics={config.physics})"
                )
    if config.uses_critic and config.start_steps >= config.total_steps:
        problems.append(
            f"start_steps={config.start_steps:,} >= total_steps={config.total_steps:,}: "
            f"algo={config.algo} would never take a gradient step (they start once the counted "
            "steps exceed start_steps); lower start_steps or raise total_steps"
        )
    return problems


def check_useful(config: Config) -> None:
    """ValueError naming the first useless option (see `useless_options`)."""
    problems = useless_options(config)
    if problems:
        raise ValueError(problems[0])
