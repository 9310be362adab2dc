"""Environments: Brax by name, plus pure-JAX toy environments with the same interface.

This is the only module that imports Brax, and only when a Brax environment is named: the rest of
the package meets environments through it, so `Config`, the algorithms and a run on a toy task
import without Brax (whose import, MJX and MuJoCo Warp with it, takes seconds). Every environment
has the interface of a `brax.envs.base.Env`: `reset(key) -> State`, `step(state, action) ->
State`, `observation_size`, `action_size`; the toy tasks' `ToyState` has the fields of Brax's
`State`. We use the raw (unwrapped) environments: the rollout owns the time limit and the validity
mask, so no auto-reset or episode wrapper is needed. `State.done` is a true termination only.

Backends: every Brax environment runs on `mjx` (the default) except `swimmer`, which Brax
implements for `generalized` only.

Physics on `mjx`: `physics="jax"` (the default) steps MJX's JAX implementation, as Brax does;
`physics="warp"` steps the same model through MuJoCo Warp (`mjx.put_model(..., impl="warp")`,
the `warp-lang` package), keeping Brax's reset, reward and observation code: only the pipeline's
`init`/`step` change (`WarpPipeline`). `benchmarks/physics.py` measures both, speed and the
per-step state difference.

Brax 0.14.2's fluid forces (swimmer's viscosity, generalized backend) call `jnp.clip(x,
a_min=...)`, a keyword JAX no longer has: every swimmer step raised a TypeError. `make_env` gives
`brax.fluid` a `jax.numpy` whose `clip` also takes the old keywords (`_OldClipKeywords`).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cemrl_jax import solver_loops
from cemrl_jax.config import LINESEARCHES, PG_LOOPS  # how the solvers run their loops
from cemrl_jax.rollout import SOLVER_LIMIT_BITS

if TYPE_CHECKING:
    from brax.envs.base import Env

BACKENDS = ("mjx", "generalized", "positional", "spring")
PHYSICS = ("jax", "warp")  # MJX's implementations: its JAX code, or MuJoCo Warp
# Brax environments that reject some backends (their constructors raise on them).
BACKEND_SUPPORT = {"swimmer": ("generalized",)}
# Brax's own test environment is not a task.
_HIDDEN_BRAX_ENVS = ("fast",)


@struct.dataclass
class ToyState:
    """A toy task's state: the fields of Brax's `brax.envs.base.State`, without physics."""

    pipeline_state: None
    obs: jax.Array  # [2]: the point
    reward: jax.Array  # []
    done: jax.Array  # []: 1.0 once the episode has ended
    metrics: dict[str, jax.Array] = struct.field(default_factory=dict)
    info: dict[str, Any] = struct.field(default_factory=dict)  # {"t": the step count}


class PointEnv:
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

    @property
    def unwrapped(self) -> PointEnv:
        return self

    def reset(self, rng: jax.Array) -> ToyState:
        x = jax.random.uniform(rng, (2,), minval=-1.0, maxval=1.0)
        zero = jnp.zeros(())
        return ToyState(
            pipeline_state=None, obs=x, reward=zero, done=zero, info={"t": jnp.zeros((), jnp.int32)}
        )

    def step(self, state: ToyState, action: jax.Array) -> ToyState:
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


TOY_RADIUS = 1.2  # toy_terminating ends an episode once the point is this far out
TOY_ENVS = {
    "toy": functools.partial(PointEnv),
    "toy_terminating": functools.partial(PointEnv, terminate_radius=TOY_RADIUS),
    "toy_nan": functools.partial(PointEnv, nan_after=5),
}


def brax_env_names() -> tuple[str, ...]:
    from brax import envs as brax_envs

    return tuple(sorted(n for n in brax_envs._envs if n not in _HIDDEN_BRAX_ENVS))


def env_names() -> tuple[str, ...]:
    return tuple(sorted(TOY_ENVS)) + brax_env_names()


def check_env(name: str, backend: str, physics: str = "jax") -> None:
    """Raises ValueError for an unknown environment, backend or physics, or a bad combination."""
    if name not in TOY_ENVS and name not in brax_env_names():
        raise ValueError(f"env={name!r} is unknown; valid environments: {', '.join(env_names())}")
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is unknown; valid backends: {', '.join(BACKENDS)}")
    supported = BACKEND_SUPPORT.get(name, BACKENDS)
    if name not in TOY_ENVS and backend not in supported:
        raise ValueError(
            f"backend={backend!r} is not supported by env={name!r}; use backend={supported[0]}"
        )
    if physics not in PHYSICS:
        raise ValueError(f"physics={physics!r} is unknown; valid values: {', '.join(PHYSICS)}")
    if physics == "warp" and (name in TOY_ENVS or backend != "mjx"):
        raise ValueError(
            f"physics='warp' steps MuJoCo models on backend=mjx; env={name!r} runs on "
            f"backend={backend!r} (use physics=jax)"
        )


def observation_size(env: Env) -> int:
    """`env.observation_size`, found by tracing `reset` instead of running it.

    Brax's `observation_size` property runs `reset` eagerly, op by op: minutes on CPU for an MJX
    environment (about two for hopper, where this takes seconds).
    """
    return int(jax.eval_shape(env.reset, jax.random.key(0)).obs.shape[-1])


class _OldClipKeywords:
    """`jax.numpy`, with a `clip` that also takes NumPy's old `a_min` / `a_max` keywords."""

    def __getattr__(self, name: str):
        return getattr(jnp, name)

    @staticmethod
    def clip(x, min=None, max=None, *, a_min=None, a_max=None):  # noqa: A002 (jnp's names)
        return jnp.clip(x, a_min if min is None else min, a_max if max is None else max)


def _old_clip_keywords_work() -> bool:
    try:
        jnp.clip(jnp.zeros(()), a_min=0.0)
        return True
    except TypeError:
        return False


@functools.cache
def _patch_brax_fluid() -> None:
    """Lets Brax's fluid model (swimmer) run on a JAX whose `clip` lost `a_min` (see above)."""
    from brax import fluid

    if not _old_clip_keywords_work():
        fluid.jp = _OldClipKeywords()


def make_env(
    name: str,
    backend: str = "mjx",
    solver_iterations: int = 0,
    solver_ls_iterations: int = 0,
    physics: str = "jax",
    warp_worlds: int = 1,
    warp_contacts_per_world: int = 0,
    warp_graph_mode: str = "auto",
    linesearch: str = "auto",
    pg_loop: str = "auto",
    warp_fuse_frames: bool = True,
) -> Env:
    """The raw environment `name` (a toy environment ignores `backend` and the solver).

    `solver_iterations` / `solver_ls_iterations` > 0 replace the MJX solver's iteration limits
    (`sys.opt.iterations` / `sys.opt.ls_iterations`); 0 keeps what Brax loads. `physics="warp"`
    steps it through MuJoCo Warp (see `use_warp`), with room for `warp_worlds` parallel worlds,
    its kernels replayed as `warp_graph_mode` says (`cemrl_jax.config.WARP_GRAPH_MODES`), an
    environment step's `n_frames` physics steps in one Warp call if `warp_fuse_frames` (else one
    call each, as Brax's pipeline makes them).
    The solvers' loops, the same numbers either way (`cemrl_jax.solver_loops`): `linesearch`
    runs MJX's JAX line search as MJX's masked scan (`"scan"`) or a while loop (`"early_exit"`),
    `pg_loop` the generalized backend's projected-gradient loops as jaxopt's masked scans
    (`"scan"`) or while loops (`"early_exit"`). `"auto"` picks the one measured faster (by
    `ls_iterations` for the line search, by platform for the projected gradient).
    """
    check_env(name, backend, physics)
    for option, value, valid in (
        ("linesearch", linesearch, LINESEARCHES),
        ("pg_loop", pg_loop, PG_LOOPS),
    ):
        if value not in valid:
            raise ValueError(f"{option}={value!r} is unknown; valid values: {', '.join(valid)}")
    if name in TOY_ENVS:
        return TOY_ENVS[name]()
    if backend != "mjx":
        _patch_brax_fluid()
    from brax import envs as brax_envs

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
    if physics == "warp":
        use_warp(env, warp_worlds, warp_contacts_per_world, warp_graph_mode, warp_fuse_frames)
    else:
        use_solver_loops(env, backend, linesearch, pg_loop)
    return env


def play_worlds(config) -> int:
    """Episodes one seed plays in one physics batch (the algorithm's spec says how many)."""
    return config.spec.play_rows(config)


def with_warp_worlds(config, num_seeds: int):
    """`config` with MuJoCo Warp's buffers sized for `num_seeds` vmapped seeds (if it uses Warp
    and leaves `warp_worlds` automatic); otherwise `config` itself."""
    if config.physics != "warp" or config.warp_worlds:
        return config
    return config.replace(warp_worlds=num_seeds * play_worlds(config))


def env_from_config(config) -> Env:
    """The environment of a run: `config.env` on `config.backend` with its physics settings."""
    return make_env(
        config.env,
        config.backend,
        config.solver_iterations,
        config.solver_ls_iterations,
        config.physics,
        config.warp_worlds or play_worlds(config),
        config.warp_contacts_per_world,
        config.warp_graph_mode,
        config.linesearch,
        config.pg_loop,
        config.warp_fuse_frames,
    )


def use_solver_loops(env: Env, backend: str, linesearch: str, pg_loop: str) -> Env:
    """Makes `env`'s pipeline run its solver's loops as the options say, where that is not
    MJX's or jaxopt's own (`cemrl_jax.solver_loops.LoopsPipeline`; in place; returns it)."""

    def early_exit(option: str, measured_faster: bool) -> bool:
        return option == "early_exit" or (option == "auto" and measured_faster)

    asked = solver_loops.Loops()
    if backend == "mjx":
        faster = solver_loops.early_exit_is_faster(int(env.sys.opt.ls_iterations))
        asked = solver_loops.Loops(mjx_linesearch_early_exit=early_exit(linesearch, faster))
    elif backend == "generalized":
        faster = solver_loops.early_exit_pg_is_faster(jax.default_backend())
        asked = solver_loops.Loops(pg_early_exit=early_exit(pg_loop, faster))
    if asked != solver_loops.Loops():
        env._pipeline = solver_loops.LoopsPipeline(env._pipeline, asked)
    return env


# --- MuJoCo Warp -------------------------------------------------------------------------------


def warp_available() -> bool:
    from mujoco.mjx.warp import WARP_INSTALLED

    return bool(WARP_INSTALLED)


def _copy_options(mj_model, opt) -> None:
    """Writes the MJX `Option` that Brax set (`env.sys.opt`) into `mj_model.opt`.

    Brax changes its environments' MJX solver settings on `env.sys` only (ant: Newton, 1
    iteration, 4 line-search iterations, no Euler damping); MuJoCo Warp is built from the
    `MjModel`, so they are copied over, field by field.
    """
    for field in dataclasses.fields(opt):
        if field.name.startswith("_") or not hasattr(mj_model.opt, field.name):
            continue
        value = getattr(opt, field.name)
        current = getattr(mj_model.opt, field.name)
        if isinstance(current, np.ndarray):
            current[...] = np.asarray(value, dtype=current.dtype)
        else:  # int, float, or a MuJoCo enum (an int)
            setattr(mj_model.opt, field.name, type(current)(value))


# MuJoCo Warp's OverflowType bits for "the solver stopped at its iteration limit" (ITERATIONS,
# LS_ITERATIONS): an accuracy setting, not a lost contact; every other bit is a full buffer.


class WarpPipeline:
    """Brax's MJX pipeline (`brax.mjx.pipeline.init` / `step`) stepping through MuJoCo Warp.

    Brax's environments call `self._pipeline.init(sys, q, qd, ...)` and
    `self._pipeline.step(sys, state, action)`; this object answers both with the Warp model and a
    Warp data template made once, and builds Brax's `State` (q, qd, x, xd and the MJX data) as
    Brax's pipeline does, so the environments' reward, termination and observation code is
    unchanged. Contacts are not converted to Brax's `Contact` (`state.contact` is None): the
    environments used here do not read them.

    MuJoCo Warp keeps contacts in one buffer shared by all worlds of a call (`naconmax`), sized
    here as `contacts_per_world * worlds`; a step that needs more sets the world's `overflow` bits,
    which `physics_overflow` reads and the trainers report as a guard. That buffer is scratch
    space (every step's collision detection refills it), so each call gets the template's, never
    the previous step's: carried through a `vmap`ped loop, the previous one would pick up the
    batch axes of an outer `vmap` (over seeds) that MuJoCo Warp refuses on shared fields.
    """

    def __init__(
        self, env: Env, worlds: int, contacts_per_world: int = 0, graph_mode: str = "auto"
    ):
        from mujoco import mjx
        from mujoco.mjx.third_party.mujoco_warp._src import io as mjwarp_io
        from mujoco.mjx.third_party.mujoco_warp._src import types as mjwarp_types

        mj_model = copy.deepcopy(env.sys.mj_model)
        _copy_options(mj_model, env.sys.opt)
        per_world = contacts_per_world or mjwarp_io._default_nconmax(mj_model)
        self.naconmax = per_world * max(1, worlds)
        model = mjx.put_model(mj_model, impl="warp", graph_mode=_graph_mode(graph_mode))
        # Print buffer overflows only, not "solver iterations limit reached": Brax's ant runs 1
        # Newton iteration by design. `physics_overflow` reads the buffer bits as a guard.
        warn = int(mjwarp_types.OverflowType.ALL & ~SOLVER_LIMIT_BITS)
        self.model = model.replace(
            opt=model.opt.replace(_impl=model.opt._impl.replace(warn_overflow=warn))
        )
        self.data = mjx.make_data(mj_model, impl="warp", naconmax=self.naconmax)
        self._quats = _quaternion_slices(mj_model)
        self._shared = {  # the fields all worlds share: the contact buffer and its counters
            k: v
            for k, v in vars(self.data._impl).items()
            if k.startswith("contact__") or k in ("nacon", "ncollision")
        }

    def _with_fresh_shared(self, data):
        return data.replace(_impl=data._impl.replace(**self._shared))

    @staticmethod
    def _brax_fields(sys, data):
        from brax import base

        x = base.Transform(pos=data.xpos[1:], rot=data.xquat[1:])
        cvel = base.Motion(vel=data.cvel[1:, 3:], ang=data.cvel[1:, :3])
        offset = data.xpos[1:, :] - data.subtree_com[sys.body_rootid[1:]]
        xd = base.Transform.create(pos=offset).vmap().do(cvel)
        return {"q": data.qpos, "qd": data.qvel, "x": x, "xd": xd}

    def init(self, sys, q, qd, act=None, ctrl=None, unused_debug=False):
        from brax.mjx.base import State as MjxState
        from mujoco import mjx

        for start in self._quats:  # MJX's JAX kinematics stores them normalised; Warp does not
            q = q.at[start : start + 4].set(
                q[start : start + 4] / jnp.linalg.norm(q[start : start + 4])
            )
        data = self.data.replace(qpos=q, qvel=qd)
        if act is not None:
            data = data.replace(act=act)
        if ctrl is not None:
            data = data.replace(ctrl=ctrl)
        data = mjx.forward(self.model, self._with_fresh_shared(data))
        return MjxState(contact=None, **self._brax_fields(sys, data), **data.__dict__)

    def step(self, sys, state, act, unused_debug=False):
        return self.step_frames(sys, state, act, 1)

    def step_frames(self, sys, state, act, frames: int):
        """`frames` physics steps with the same `act` in one MuJoCo Warp call: what Brax's
        `pipeline_step` computes with `frames` calls of `step` (MJX's step), the same kernels in
        the same order (`warp_steps`)."""
        from mujoco import mjx

        physics_step = mjx.step if frames == 1 else warp_steps(frames)
        data = physics_step(self.model, self._with_fresh_shared(state.replace(ctrl=act)))
        return data.replace(**self._brax_fields(sys, data))


@functools.cache
def warp_steps(n: int):
    """MJX's MuJoCo Warp step (`mujoco.mjx.warp.forward.step`, vmappable like it) taking `n`
    physics steps inside its one Warp call.

    MJX wraps `mujoco_warp.step` in a shim (`_step_shim`) whose arguments are the model's and
    the data's arrays, hundreds of them, and calls it through `warp.jax_callable`: on a GPU every
    call runs Python (a ctypes callback that reads each buffer's address) before Warp launches
    its graph, and Brax's `pipeline_step` calls it `n_frames` times an environment step. This
    builds the same shim and JAX wrapper (MJX's code, with their globals rebound) whose
    `mujoco_warp.step` runs `n` times: one call instead of `n`. It reads MJX's private names
    (mujoco-mjx is pinned); `tests/test_warp.py` holds it to the unfused step, bit for bit.
    """
    import types

    from mujoco.mjx.warp import ffi, forward

    class Repeated:  # what the rebound shim calls `mjwarp`: its `step` runs n times
        def __getattr__(self, name):
            return getattr(forward.mjwarp, name)

        @staticmethod
        def step(m, d):
            for _ in range(n):
                forward.mjwarp.step(m, d)

    names = dict(vars(forward), mjwarp=Repeated())

    def rebound(fn):
        new = types.FunctionType(fn.__code__, names, fn.__name__, fn.__defaults__, fn.__closure__)
        new.__annotations__ = fn.__annotations__  # the shim's types: Warp's FFI signature
        return new

    names["_step_shim"] = ffi.format_args_for_warp(rebound(forward._step_shim.__wrapped__))
    step = jax.custom_batching.custom_vmap(
        ffi.marshal_jax_warp_callable(rebound(forward._step_jax_impl))
    )

    @step.def_vmap
    @ffi.marshal_custom_vmap
    def _(unused_axis_size, is_batched, m, d):
        return step(m, d), is_batched[1]

    return step


def _quaternion_slices(mj_model) -> tuple[int, ...]:
    """qpos offsets of the quaternions of free and ball joints."""
    import mujoco

    starts = []
    for joint in range(mj_model.njnt):
        address = int(mj_model.jnt_qposadr[joint])
        if mj_model.jnt_type[joint] == mujoco.mjtJoint.mjJNT_FREE:
            starts.append(address + 3)
        elif mj_model.jnt_type[joint] == mujoco.mjtJoint.mjJNT_BALL:
            starts.append(address)
    return tuple(starts)


def _graph_mode(name: str):
    """`warp.JaxCallableGraphMode` for a `warp_graph_mode` name; None (MJX's choice) for auto.

    ValueError for a mode that captures CUDA graphs where JAX has no GPU, before anything
    compiles (Warp would fail inside the first call)."""
    import warp

    if name == "auto":
        return None
    if name != "none" and jax.default_backend() == "cpu":
        raise ValueError(
            f"warp_graph_mode={name} captures CUDA graphs, which needs a GPU (JAX runs on "
            "cpu here); use warp_graph_mode=auto or none"
        )
    return getattr(warp.JaxCallableGraphMode, name.upper())


def use_warp(env: Env, worlds: int, contacts_per_world: int = 0, graph_mode: str = "auto",
             fuse_frames: bool = True) -> Env:
    """Makes the Brax MJX environment `env` step through MuJoCo Warp (in place; returns it);
    `fuse_frames`: an environment step's `n_frames` physics steps in one Warp call, not one each
    (`WarpPipeline.step_frames`)."""
    if not warp_available():
        raise ValueError(
            "physics='warp' needs the warp-lang package: pip install 'cemrl-jax[warp]'"
        )
    pipeline = WarpPipeline(env, worlds, contacts_per_world, graph_mode)
    env._pipeline = pipeline
    if fuse_frames:  # Brax's pipeline_step, its n_frames steps in one call
        env.pipeline_step = lambda state, action: pipeline.step_frames(
            env.sys, state, action, env._n_frames
        )
    return env
