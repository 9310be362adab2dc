"""The one configuration object of a run: a flat, frozen, validated dataclass.

Defaults are the values of the authors' reference code (Pourchot & Sigaud, 2019); every field can
be overridden as `key=value` from the command line (see `experiments/`). An algorithm's spec
(`cemrl_jax.algos`) may bring its own defaults: `Config(algo="erl")` gets ERL's, and any value the
caller passes wins. Validation happens when a Config is built, so a bad value raises a
`ValueError` naming the field before anything compiles; the checks that belong to one algorithm
are its spec's, and the environment (name, backend, physics) is checked where environments are
made (`cemrl_jax.envs.check_env`, called by `make_trainer`), so building a Config imports no Brax.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

BACKENDS = ("mjx", "generalized", "positional", "spring")  # Brax's physics pipelines
PHYSICS = ("jax", "warp")  # MJX's implementations: its JAX code, or MuJoCo Warp
# How MuJoCo Warp replays its kernels (warp.JaxCallableGraphMode): auto = MJX's choice (a CUDA
# graph captured by Warp on a GPU, plain launches on a CPU); the others need a GPU but none.
# (Warp's `jax` mode, XLA capturing Warp's kernels into its own graph, fails on an H200:
# CUDA_ERROR_NOT_SUPPORTED adding Warp's graph as a child node; benchmarks/RESULTS.md.)
WARP_GRAPH_MODES = ("auto", "none", "warp", "warp_staged", "warp_staged_ex")
# How the physics solvers run their loops (cemrl_jax.solver_loops), the same results either way:
# MJX's line search and the generalized backend's projected gradient (its iterations and line
# search); early_exit stops once no world of the batch is still iterating.
LINESEARCHES = ("auto", "scan", "early_exit")
PG_LOOPS = ("auto", "scan", "early_exit")
# The appendices' variants (bool fields): an algorithm's spec lists the ones it implements.
VARIANTS = ("importance_mixing", "action_noise")
WEIGHTS = ("log", "uniform")
VAR_SCALES = ("reference", "paper")
ACTIVATIONS = ("tanh", "relu")
MATMUL_PRECISIONS = ("default", "float32")  # see Config.matmul_precision
STEP_IMPLS = ("auto", "xla", "pallas")  # see Config.actor_step_impl, Config.critic_step_impl
STEP_IMPL_FIELDS = ("actor_step_impl", "critic_step_impl")
# Where `auto` picks pallas (`choose_step_impls`): the learner shapes it was measured faster on.
AUTO_PALLAS_HIDDEN = (400, 300)  # actor_hidden and critic_hidden
AUTO_PALLAS_MAX_BATCH = 128  # batch_size at most: one padded tile of rows


@dataclass(frozen=True, kw_only=True)
class Config:
    # --- task -------------------------------------------------------------------------------
    algo: str = "cem_td3"  # cem_td3 (the paper's CEM-RL) | cem_ddpg | cem | td3 | multi_td3 | erl
    env: str = "ant"  # a Brax environment name, or a toy environment (see cemrl_jax.envs)
    backend: str = "mjx"  # Brax physics pipeline: mjx | generalized | positional | spring
    episode_length: int = 1000  # time limit of one episode (truncation is stored as not-done)
    total_steps: int = 1_000_000  # budget of counted env steps; the crossing generation completes
    start_steps: int = 10_000  # gradient steps start once counted steps > start_steps (strict)
    # MJX constraint solver (0 = as Brax loads the env). Fewer iterations trade physics fidelity
    # for speed: benchmarks/mjx_solver.py measures both. Ant/humanoid load with 1 and 4 on mjx;
    # halfcheetah/hopper/walker2d with their XML's 4 and 50.
    solver_iterations: int = 0  # Newton iterations per physics step (opt.iterations)
    solver_ls_iterations: int = 0  # line-search iterations per Newton iteration (opt.ls_iterations)
    # The line search of MJX's JAX solver: scan (MJX's own: under vmap every world computes all
    # ls_iterations iterations, the converged ones' results discarded) | early_exit (a while loop
    # that ends once no world of the batch is still searching) | auto (early_exit from 50
    # line-search iterations, where it measured faster on every card; scan at fewer). The same
    # numbers, bit for bit on CPU (tests/test_solver_loops.py); on a GPU early_exit's host round
    # trip per iteration costs more than the bodies it skips at ls_iterations 4 and 10
    # (benchmarks/solver_loops.py).
    linesearch: str = "auto"
    # The constraint solver of backend=generalized (jaxopt's projected gradient; swimmer): scan
    # (jaxopt's: its iterations and each one's FISTA line search as masked scans, every body up
    # to the limits computed for every world) | early_exit (while loops that end once no world
    # is still iterating) | auto (early_exit where it measured faster). The same numbers, bit for
    # bit on CPU (tests/test_solver_loops.py).
    pg_loop: str = "auto"
    # MJX implementation (backend=mjx): jax (MJX's JAX code, as Brax) | warp (MuJoCo Warp, the
    # warp-lang package; the same model, float32 differences only: benchmarks/physics.py).
    physics: str = "jax"
    warp_worlds: int = 0  # parallel worlds MuJoCo Warp sizes its buffers for; 0 = one seed's batch
    warp_contacts_per_world: int = 0  # contact slots per world; 0 = MuJoCo Warp's guess (48 on ant)
    # CUDA graphs of MuJoCo Warp: auto (MJX's: warp on a GPU) | none | warp (replayed while the
    # buffers keep their addresses) | warp_staged / warp_staged_ex (through fixed staging buffers)
    warp_graph_mode: str = "auto"
    # An environment step's n_frames physics steps (Brax's: 4 on hopper, 5 on ant) in one Warp
    # call instead of one call each: the same kernels in the same order (the same bits on CPU),
    # 10-13% off hopper's step on an H200; false = one call a physics step, as MJX's step
    warp_fuse_frames: bool = True
    # --- CEM ----------------------------------------------------------------------------------
    pop_size: int = 10  # individuals sampled per generation
    num_learners: int = 5  # the first num_learners individuals take TD3 gradient steps
    # top individuals (by fitness) that form the new mean and variance; None: pop_size // 2, the
    # reference's rule (resolved when the Config is built; `replace` keeps following pop_size)
    num_elites: int | None = None
    sigma_init: float = 1e-3  # initial CEM *variance* (std ~ 0.0316), as in the reference
    damp_init: float = 1e-3  # initial extra variance (epsilon) added after each update
    damp_final: float = 1e-5  # the value the extra variance decays towards (sigma_end)
    damp_tau: float = 0.95  # decay: damp <- damp_tau * damp + (1 - damp_tau) * damp_final
    weights: str = "log"  # elite weights: log (w_i ~ log((K+1)/i)) | uniform (1/K)
    var_scale: str = "reference"  # reference: var has the extra 1/K factor | paper: without
    antithetic: bool = True  # mirrored sampling: eps_1..eps_n, -eps_1..-eps_n
    elitism: bool = False  # the last individual is replaced by the previous generation's best
    # --- networks -----------------------------------------------------------------------------
    actor_hidden: tuple[int, ...] = (400, 300)  # hidden layer sizes of the actor
    critic_hidden: tuple[int, ...] = (400, 300)  # hidden layer sizes of each critic
    actor_activation: str = "tanh"  # hidden activation of the actor: tanh | relu
    layer_norm: bool = False  # LayerNorm after each hidden linear layer (actor and critic)
    # Matmuls of every network: default = JAX's choice (TF32 tensor cores on NVIDIA Ampere and
    # newer, H100/H200 included; exact float32 on CPU) | float32 = exact float32 everywhere, as
    # the reference's PyTorch (TF32 matmuls off by default since PyTorch 1.12). The two learn the
    # same on hopper (CEM-TD3, 200k steps, H200: benchmarks/RESULTS.md 2026-12-25 (f)).
    matmul_precision: str = "default"
    # The steps of CEM-RL's actor and critic blocks: xla (JAX's autodiff and optax's Adam) |
    # pallas (the same maths as a few hand-written kernels, cemrl_jax/kernels/: float32 rounding
    # apart; the paper's networks only: 2 hidden layers each, a tanh actor, no layer norm; the
    # critic's with flat_optimizer=false; on a CPU they run in Pallas' interpreter; on an H200
    # faster than xla at one seed, slower at ten: benchmarks/RESULTS.md 2026-12-25 (f)) |
    # auto (pallas where measured faster: one seed on one NVIDIA Hopper card or newer, cem_td3 or
    # cem_ddpg, 400-300 networks, batch_size <= 128; xla elsewhere, CPUs and ten seeds included;
    # cemrl_jax.config.choose_step_impls, benchmarks/RESULTS.md 2026-12-25 (g))
    actor_step_impl: str = "auto"
    critic_step_impl: str = "auto"  # the same choice for the critic blocks' steps
    # Triton's options for the pallas steps' kernels on a GPU (the same results whatever they are)
    kernel_warps: int = 4  # Triton warps per program of the pallas steps' kernels
    kernel_stages: int = 3  # Triton stages of pipelined loads in those kernels' tile loops
    kernel_rows: int = 16  # batch rows of one program's output tile (a power of 2)
    # --- TD3 ----------------------------------------------------------------------------------
    actor_lr: float = 1e-3  # Adam learning rate of the learners (a fresh Adam each generation)
    critic_lr: float = 1e-3  # Adam learning rate of the shared critic
    discount: float = 0.99  # gamma
    tau: float = 5e-3  # Polyak rate of the target critic, after every critic step
    batch_size: int = 100  # minibatch size, sampled uniformly with replacement
    buffer_size: int = 1_000_000  # capacity of the circular replay buffer (transitions)
    policy_noise: float = 0.2  # std of the target-policy smoothing noise (TD3)
    noise_clip: float = 0.5  # clip of the target-policy smoothing noise (TD3)
    # --- evaluation ---------------------------------------------------------------------------
    num_eval_episodes: int = 10  # deterministic episodes of the evaluated policy (the CEM mean)
    # counted steps between evaluations, as the reference (every algorithm but ERL, which tests
    # its champion every generation); the first generation evaluates; 0 = every generation
    eval_every: int = 5000
    max_generations: int = 0  # size of the metrics log of train(); 0 = the worst case bound
    # --- speed (never changes results) ---------------------------------------------------------
    loop_unroll: int = 8  # gradient steps per while iteration (then the rest one at a time)
    flat_optimizer: bool = False  # Adam over one flat vector (optax.flatten): fewer kernels
    # Draw a whole gradient block's minibatch indices (and target noise) before its loop instead
    # of step by step; step i draws from fold_in(block key, i) either way, so the numbers agree.
    presample_draws: bool = False
    # --- variants of the paper's appendices (all off in its main runs) ---------------------------
    importance_mixing: bool = False  # reuse previous CEM-only samples (Appendix B, Algorithm 2)
    action_noise: bool = False  # each learner also plays one noisy episode (Appendix C, n_noisy)
    action_noise_std: float = 0.1  # Gaussian action noise std (action_noise; td3/multi_td3 explore)
    # --- td3 / multi_td3 baselines (reference distributed.py; num_learners = multi_td3's actors) --
    policy_delay: int = 2  # actor and target updates once every policy_delay critic steps
    # --- erl (Khadka & Tumer 2018; defaults of their code, see cemrl_jax/algos/erl.py) -----------
    erl_elite_fraction: float = 0.1  # elites = max(1, int(fraction * pop_size))
    erl_tournament_size: int = 3  # tournament selection among this many random individuals
    erl_crossover_prob: float = 0.0  # crossover of selected pairs (unselected pairs always cross)
    erl_mutation_prob: float = 0.9  # probability that an individual (not a new elite) mutates
    erl_mutation_frac: float = 0.1  # at most this fraction of a weight matrix mutates
    erl_mutation_std: float = 0.1  # normal mutation: w += N(0, (erl_mutation_std * w)^2)
    erl_super_mutation_prob: float = 0.05  # per mutated weight: w += N(0, (super_std * w)^2)
    erl_super_mutation_std: float = 10.0  # strength of a super mutation
    erl_reset_prob: float = 0.05  # per mutated weight: w <- N(0, 1)
    erl_sync_period: int = 10  # generations between copies of the DDPG actor into the population
    erl_num_evals: int = 1  # episodes averaged into one fitness

    def __post_init__(self) -> None:
        # Accept lists (e.g. from YAML/CLI) for the tuple fields, but store tuples (hashable).
        for name in ("actor_hidden", "critic_hidden"):
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
        _check_types(self)
        # A plain attribute, not a field: whether num_elites follows pop_size (see `replace`).
        object.__setattr__(self, "_elites_follow_pop_size", self.num_elites is None)
        if self.num_elites is None:
            object.__setattr__(self, "num_elites", self.pop_size // 2)
        _check_values(self)

    # --- derived values (the algorithm's spec says) ----------------------------------------------
    @property
    def spec(self):
        """The `cemrl_jax.algos.AlgoSpec` of `algo`."""
        from cemrl_jax import algos  # the registry imports its algorithms on first use

        return algos.get(self.algo)

    @property
    def kernel_steps(self) -> tuple[str, ...]:
        """The STEP_IMPL_FIELDS set to pallas: the steps that run hand-written kernels."""
        return tuple(name for name in STEP_IMPL_FIELDS if getattr(self, name) == "pallas")

    @property
    def twin_critic(self) -> bool:
        """TD3 keeps two critics (clipped double Q); DDPG keeps one."""
        return self.spec.twin_critic

    @property
    def uses_critic(self) -> bool:
        """The algorithm keeps a critic and a replay buffer."""
        return self.spec.uses_critic(self)

    @property
    def episodes_per_generation(self) -> int:
        """Counted episodes one `step` plays at least (importance mixing's reused ones aside)."""
        return self.spec.episodes_per_generation(self)

    @property
    def generation_bound(self) -> int:
        """Most generations train() can need: every episode may end after one step."""
        if self.max_generations > 0:
            return self.max_generations
        return math.ceil(self.total_steps / self.episodes_per_generation) + 1

    def replace(self, **changes: Any) -> Config:
        """A copy with `changes`; a num_elites that was not given follows the new pop_size."""
        if self._elites_follow_pop_size and "num_elites" not in changes:
            changes["num_elites"] = None
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Config:
        """Builds a Config, rejecting unknown keys with the list of valid ones.

        A value of None means "not set": the field takes the algorithm's default, else Config's
        (the command line's base node leaves the fields that algorithms set to None).
        """
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(
                f"unknown config key(s) {unknown}; valid keys are: {', '.join(sorted(known))}"
            )
        return cls(**{k: v for k, v in values.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_dataclass_init = Config.__init__


def _init_with_the_algorithms_defaults(self, **values: Any) -> None:
    from cemrl_jax import algos

    algo = values.get("algo", Config.algo)
    _dataclass_init(self, **{**algos.defaults(algo), **values})


_init_with_the_algorithms_defaults.__doc__ = _dataclass_init.__doc__
Config.__init__ = _init_with_the_algorithms_defaults


def _expected_type(field: dataclasses.Field) -> Any:
    kind = str(field.type).removesuffix(" | None")  # an optional field: checked when given
    return {"str": str, "int": int, "float": float, "bool": bool}.get(
        kind, tuple if "tuple" in kind else None
    )


def _check_types(config: Config) -> None:
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        expected = _expected_type(field)
        if expected is None or (value is None and str(field.type).endswith("| None")):
            continue
        if expected is float and isinstance(value, int) and not isinstance(value, bool):
            object.__setattr__(config, field.name, float(value))
            continue
        if expected is int and isinstance(value, bool):
            raise ValueError(f"{field.name}={value!r} must be an integer, not a bool")
        if not isinstance(value, expected):
            raise ValueError(
                f"{field.name}={value!r} must be of type {expected.__name__}, "
                f"got {type(value).__name__}"
            )
        if expected is tuple and not all(
            isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value
        ):
            raise ValueError(f"{field.name}={value!r} must be a tuple of positive integers")


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def _check_variants(c: Config) -> None:
    """The appendices' variants and the baselines' own fields."""
    for name in VARIANTS:
        _require(
            not getattr(c, name) or name in c.spec.variants,
            f"{name}=True does not apply to algo={c.algo}; the algorithms that implement it: "
            f"{_implementing(name)}",
        )
    _require(
        math.isfinite(c.action_noise_std) and c.action_noise_std >= 0,
        f"action_noise_std={c.action_noise_std} must be finite and >= 0",
    )
    _require(c.policy_delay >= 1, f"policy_delay={c.policy_delay} must be >= 1")
    for name in (
        "erl_elite_fraction",
        "erl_crossover_prob",
        "erl_mutation_prob",
        "erl_mutation_frac",
        "erl_super_mutation_prob",
        "erl_reset_prob",
    ):
        value = getattr(c, name)
        _require(0.0 <= value <= 1.0, f"{name}={value} must be in [0, 1]")
    _require(
        c.erl_super_mutation_prob + c.erl_reset_prob <= 1.0,
        f"erl_super_mutation_prob={c.erl_super_mutation_prob} + erl_reset_prob="
        f"{c.erl_reset_prob} must be <= 1",
    )
    for name in ("erl_mutation_std", "erl_super_mutation_std"):
        value = getattr(c, name)
        _require(math.isfinite(value) and value >= 0, f"{name}={value} must be finite and >= 0")
    _require(
        c.erl_tournament_size >= 1, f"erl_tournament_size={c.erl_tournament_size} must be >= 1"
    )
    _require(c.erl_sync_period >= 1, f"erl_sync_period={c.erl_sync_period} must be >= 1")
    _require(c.erl_num_evals >= 1, f"erl_num_evals={c.erl_num_evals} must be >= 1")


def _implementing(variant: str) -> str:
    from cemrl_jax import algos

    return ", ".join(n for n in algos.names() if variant in algos.get(n).variants) or "none"


def _check_values(c: Config) -> None:
    spec = c.spec  # raises for an unknown algo, listing the registered ones
    _require(c.episode_length >= 1, f"episode_length={c.episode_length} must be >= 1")
    _require(c.total_steps >= 1, f"total_steps={c.total_steps} must be >= 1")
    _require(c.start_steps >= 0, f"start_steps={c.start_steps} must be >= 0")
    for name in ("solver_iterations", "solver_ls_iterations"):
        value = getattr(c, name)
        _require(value >= 0, f"{name}={value} must be >= 0 (0 = as Brax loads the env)")
    _require(
        c.backend == "mjx" or (c.solver_iterations == 0 and c.solver_ls_iterations == 0),
        f"solver_iterations/solver_ls_iterations apply to backend=mjx only (backend={c.backend!r})",
    )
    for name in ("warp_worlds", "warp_contacts_per_world"):
        value = getattr(c, name)
        _require(value >= 0, f"{name}={value} must be >= 0 (0 = automatic)")
    _require(c.pop_size >= 2, f"pop_size={c.pop_size} must be >= 2")
    _require(
        not c.antithetic or c.pop_size % 2 == 0,
        f"pop_size={c.pop_size} must be even when antithetic=True",
    )
    _require(
        0 <= c.num_learners <= c.pop_size,
        f"num_learners={c.num_learners} must be between 0 and pop_size={c.pop_size}",
    )
    _require(
        1 <= c.num_elites <= c.pop_size,
        f"num_elites={c.num_elites} must be between 1 and pop_size={c.pop_size}",
    )
    _require(
        not c.elitism or c.num_learners < c.pop_size,
        f"num_learners={c.num_learners} must be < pop_size={c.pop_size} when elitism=True "
        "(the elite takes the last, CEM-only, slot)",
    )
    for name in ("sigma_init", "actor_lr", "critic_lr", "tau"):
        value = getattr(c, name)
        _require(math.isfinite(value) and value > 0, f"{name}={value} must be finite and > 0")
    for name in ("damp_init", "damp_final", "policy_noise", "noise_clip"):
        value = getattr(c, name)
        _require(math.isfinite(value) and value >= 0, f"{name}={value} must be finite and >= 0")
    _require(0.0 <= c.damp_tau <= 1.0, f"damp_tau={c.damp_tau} must be in [0, 1]")
    _require(0.0 <= c.discount <= 1.0, f"discount={c.discount} must be in [0, 1]")
    _require(c.tau <= 1.0, f"tau={c.tau} must be in (0, 1]")
    _require(c.weights in WEIGHTS, f"weights={c.weights!r} must be one of {WEIGHTS}")
    _require(c.var_scale in VAR_SCALES, f"var_scale={c.var_scale!r} must be one of {VAR_SCALES}")
    _require(
        c.actor_activation in ACTIVATIONS,
        f"actor_activation={c.actor_activation!r} must be one of {ACTIVATIONS}",
    )
    _require(
        c.matmul_precision in MATMUL_PRECISIONS,
        f"matmul_precision={c.matmul_precision!r} must be one of {MATMUL_PRECISIONS}",
    )
    for name in STEP_IMPL_FIELDS:
        impl = getattr(c, name)
        _require(impl in STEP_IMPLS, f"{name}={impl!r} must be one of {STEP_IMPLS}")
        if impl == "pallas":
            _require(
                len(c.actor_hidden) == 2 and len(c.critic_hidden) == 2,
                f"{name}=pallas needs two hidden layers in actor_hidden and critic_hidden",
            )
            _require(
                c.actor_activation == "tanh" and not c.layer_norm,
                f"{name}=pallas needs actor_activation=tanh and layer_norm=false",
            )
    _require(c.kernel_warps in (1, 2, 4, 8, 16), f"kernel_warps={c.kernel_warps} must be one of "
             "1, 2, 4, 8, 16")
    _require(1 <= c.kernel_stages <= 4, f"kernel_stages={c.kernel_stages} must be in [1, 4]")
    _require(c.kernel_rows in (16, 32, 64, 128, 256), f"kernel_rows={c.kernel_rows} must be one "
             "of 16, 32, 64, 128, 256")
    _require(
        c.critic_step_impl != "pallas" or not c.flat_optimizer,
        "critic_step_impl=pallas keeps the critic's Adam state per layer: flat_optimizer=false",
    )
    _require(len(c.actor_hidden) >= 1, "actor_hidden must have at least one layer")
    _require(len(c.critic_hidden) >= 1, "critic_hidden must have at least one layer")
    _require(c.batch_size >= 1, f"batch_size={c.batch_size} must be >= 1")
    _require(
        c.buffer_size >= c.batch_size,
        f"buffer_size={c.buffer_size} must be >= batch_size={c.batch_size}",
    )
    _require(c.num_eval_episodes >= 1, f"num_eval_episodes={c.num_eval_episodes} must be >= 1")
    _require(c.max_generations >= 0, f"max_generations={c.max_generations} must be >= 0")
    _require(c.loop_unroll >= 1, f"loop_unroll={c.loop_unroll} must be >= 1")
    _require(c.eval_every >= 0, f"eval_every={c.eval_every} must be >= 0 (0 = every round)")
    one_generation = c.episodes_per_generation * c.episode_length
    _require(
        c.total_steps >= one_generation,
        f"total_steps={c.total_steps} is less than one generation of algo={c.algo}: "
        f"{c.episodes_per_generation} episodes of up to episode_length={c.episode_length} steps "
        f"count up to {one_generation:,}, so the run would stop after its first generation; "
        "raise total_steps or lower episode_length or pop_size",
    )
    _require(c.backend in BACKENDS, f"backend={c.backend!r} is unknown; valid: {BACKENDS}")
    _require(c.physics in PHYSICS, f"physics={c.physics!r} is unknown; valid: {PHYSICS}")
    _require(
        c.linesearch in LINESEARCHES,
        f"linesearch={c.linesearch!r} is unknown; valid: {LINESEARCHES}",
    )
    _require(c.pg_loop in PG_LOOPS, f"pg_loop={c.pg_loop!r} is unknown; valid: {PG_LOOPS}")
    _require(
        c.warp_graph_mode in WARP_GRAPH_MODES,
        f"warp_graph_mode={c.warp_graph_mode!r} is unknown; valid: {WARP_GRAPH_MODES}",
    )
    _check_variants(c)
    spec.check(c)


def choose_step_impls(config: Config, num_seeds: int | None, hopper_gpu: bool) -> Config:
    """`config` with each `auto` step impl decided: pallas where the kernels were measured faster
    than XLA's steps (benchmarks/RESULTS.md 2026-12-25 (f) and (g)), xla everywhere else.

    Pallas needs all of: `hopper_gpu` (the run's device is an NVIDIA card of compute capability
    9.0 or newer), `num_seeds == 1` (one seed on that device: at ten vmapped seeds XLA's steps
    are faster; None = not known, as for seeds sharded by the caller), an algorithm whose gradient
    blocks the kernels cover (`AlgoSpec.pallas_steps`), the shapes measured (AUTO_PALLAS_HIDDEN
    networks, a tanh actor, no layer norm, batch_size <= AUTO_PALLAS_MAX_BATCH) and, for the
    critic, its Adam state per layer (flat_optimizer=false). Explicit xla or pallas is kept.
    """
    auto = [name for name in STEP_IMPL_FIELDS if getattr(config, name) == "auto"]
    if not auto:
        return config
    measured = (
        hopper_gpu
        and num_seeds == 1
        and config.spec.pallas_steps
        and config.actor_hidden == config.critic_hidden == AUTO_PALLAS_HIDDEN
        and config.actor_activation == "tanh"
        and not config.layer_norm
        and config.batch_size <= AUTO_PALLAS_MAX_BATCH
    )
    chosen = {
        "actor_step_impl": "pallas" if measured else "xla",
        "critic_step_impl": "pallas" if measured and not config.flat_optimizer else "xla",
    }
    return config.replace(**{name: chosen[name] for name in auto})
