"""Environments: Brax by name, plus pure-JAX toy environments with the same interface.

This is the only module that knows about Brax. Every environment is a `brax.envs.base.Env`:
`reset(key) -> State`, `step(state, action) -> State`, `observation_size`, `action_size`. We use the
raw (unwrapped) environments: the rollout owns the time limit and the validity mask, so no
auto-reset or episode wrapper is needed. `State.done` is a true termination only.

Backends: every Brax environment runs on `mjx` (the default) except `swimmer`, which Brax
implements for `generalized` only.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from brax import envs as brax_envs
from brax.envs.base import Env, State

BACKENDS = ("mjx", "generalized", "positional", "spring")
# Brax environments that reject some backends (their constructors raise on them).
BACKEND_SUPPORT = {"swimmer": ("generalized",)}
# Brax's own test environment is not a task.
_HIDDEN_BRAX_ENVS = ("fast",)


class PointEnv(Env):
    """A point in the plane that must reach the origin: x' = clip(x + 0.1 a), r = 1 - |x'|.

    Cheap to compile and solved by a linear policy (a = -x), so a learning check needs a few
    hundred steps. With `terminate_radius`, an episode ends when the point leaves that radius,
    which exercises early termination.
    """

    def __init__(self, terminate_radius: float | None = None, nan_after: int | None = None):
        self._terminate_radius = terminate_radius
        self._nan_after = nan_after  # emit a NaN reward from this step on (for guards' tests)

    @property
    def observation_size(self) -> int:
        return 2

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "toy"

    def reset(self, rng: jax.Array) -> State:
        x = jax.random.uniform(rng, (2,), minval=-1.0, maxval=1.0)
        zero = jnp.zeros(())
        return State(
            pipeline_state=None, obs=x, reward=zero, done=zero, info={"t": jnp.zeros((), jnp.int32)}
        )

    def step(self, state: State, action: jax.Array) -> State:
        x = jnp.clip(state.obs + 0.1 * jnp.clip(action, -1.0, 1.0), -2.0, 2.0)
        dist = jnp.linalg.norm(x)
        reward = 1.0 - dist
        t = state.info["t"] + 1
        if self._nan_after is not None:
            reward = jnp.where(t >= self._nan_after, jnp.nan, reward)
        done = jnp.zeros(())
        if self._terminate_radius is not None:
            done = (dist > self._terminate_radius).astype(jnp.float32)
        return state.replace(obs=x, reward=reward, done=done, info={"t": t})


TOY_ENVS = {
    "toy": functools.partial(PointEnv),
    "toy_terminating": functools.partial(PointEnv, terminate_radius=1.2),
    "toy_nan": functools.partial(PointEnv, nan_after=5),
}


def brax_env_names() -> tuple[str, ...]:
    return tuple(sorted(n for n in brax_envs._envs if n not in _HIDDEN_BRAX_ENVS))


def env_names() -> tuple[str, ...]:
    return tuple(sorted(TOY_ENVS)) + brax_env_names()


def check_env(name: str, backend: str) -> None:
    """Raises ValueError for an unknown environment or an unsupported backend."""
    if name not in TOY_ENVS and name not in brax_env_names():
        raise ValueError(f"env={name!r} is unknown; valid environments: {', '.join(env_names())}")
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is unknown; valid backends: {', '.join(BACKENDS)}")
    supported = BACKEND_SUPPORT.get(name, BACKENDS)
    if name not in TOY_ENVS and backend not in supported:
        raise ValueError(
            f"backend={backend!r} is not supported by env={name!r}; use backend={supported[0]}"
        )


def observation_size(env: Env) -> int:
    """`env.observation_size`, found by tracing `reset` instead of running it.

    Brax's `observation_size` property runs `reset` eagerly, op by op: minutes on CPU for an MJX
    environment (about two for hopper, where this takes seconds).
    """
    return int(jax.eval_shape(env.reset, jax.random.key(0)).obs.shape[-1])


def make_env(
    name: str, backend: str = "mjx", solver_iterations: int = 0, solver_ls_iterations: int = 0
) -> Env:
    """The raw environment `name` (a toy environment ignores `backend` and the solver).

    `solver_iterations` / `solver_ls_iterations` > 0 replace the MJX solver's iteration limits
    (`sys.opt.iterations` / `sys.opt.ls_iterations`); 0 keeps what Brax loads.
    """
    check_env(name, backend)
    if name in TOY_ENVS:
        return TOY_ENVS[name]()
    env = brax_envs.get_environment(name, backend=backend)
    options = {}
    if solver_iterations:
        options["opt.iterations"] = solver_iterations
    if solver_ls_iterations:
        options["opt.ls_iterations"] = solver_ls_iterations
    if options:
        if backend != "mjx":
            raise ValueError("solver_iterations/solver_ls_iterations apply to backend=mjx only")
        env.sys = env.sys.tree_replace(options)
    return env


def env_from_config(config) -> Env:
    """The environment of a run: `config.env` on `config.backend` with its solver settings."""
    return make_env(
        config.env, config.backend, config.solver_iterations, config.solver_ls_iterations
    )
