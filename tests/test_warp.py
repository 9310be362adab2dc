"""MuJoCo Warp physics (`physics="warp"`): the same Brax task as MJX's JAX physics, on the CPU.

Warp runs its kernels on the CPU too (compiled once, then cached under ~/.cache/warp), so these
check the environment layer against MJX's JAX implementation here; the step times and the
1000-step table of every task are GPU measurements (`python -m benchmarks.physics`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import HOPPER_GROUP, step_trajectory, tiny_config

from cemrl_jax import guards, make_trainer
from cemrl_jax.config import Config
from cemrl_jax.envs import make_env, play_worlds, with_warp_worlds
from cemrl_jax.rollout import physics_overflow, rollout_batch

pytestmark = [pytest.mark.slow, HOPPER_GROUP]  # one worker compiles Warp's kernels once


def _linear_policy(params, obs):
    return jnp.tanh(params @ jnp.concatenate([obs, jnp.ones(1)]))


def _play(env, seeds: int, batch: int, steps: int):
    """Episodes of random linear policies, `seeds` x `batch` (a vmap over seeds, as train's)."""
    obs_size = int(jax.eval_shape(env.reset, jax.random.key(0)).obs.shape[-1])

    def one_seed(key):
        key_params, key_reset = jax.random.split(key)
        params = 0.3 * jax.random.normal(key_params, (batch, env.action_size, obs_size + 1))
        return rollout_batch(jax.random.split(key_reset, batch), env, _linear_policy, params, steps)

    return jax.jit(jax.vmap(one_seed))(jax.random.split(jax.random.key(0), seeds))


def test_warp_hopper_equals_mjx_jax_and_fused_frames_the_unfused_bits_under_nested_vmap():
    """Hopper, 2 seeds x 3 worlds vmapped as training runs them, 30 steps: Warp's states equal
    MJX's JAX physics to float32 rounding. `warp_fuse_frames` (the default) runs an environment
    step's `n_frames` physics steps (4 on hopper) in one MuJoCo Warp call: on the CPU its steps
    are the same bits as with one call a physics step, and its step's program holds one Warp
    call and no loop, where the plain one loops over the frames."""
    reference = step_trajectory(make_env("hopper", "mjx"))  # test_solver_loops.py's program
    fused = make_env("hopper", "mjx", physics="warp", warp_worlds=6)
    plain = make_env("hopper", "mjx", physics="warp", warp_worlds=6, warp_fuse_frames=False)
    warp = step_trajectory(fused)
    jax.tree.map(np.testing.assert_array_equal, warp, step_trajectory(plain))
    names = ("obs", "reward", "done", "qvel", "overflow")
    for name, got, want in zip(names, warp, reference, strict=True):
        np.testing.assert_allclose(got, want, atol=2e-4, rtol=1e-4, err_msg=name)
    done, overflow = np.asarray(reference[2]), np.asarray(warp[4])
    assert done.any() and not done.all()  # some worlds fell: their terminations agree too
    assert not overflow.any()

    state, action = plain.reset(jax.random.key(0)), jnp.zeros(plain.action_size)
    programs = [jax.jit(env.step).lower(state, action).as_text() for env in (plain, fused)]
    assert [p.count("stablehlo.custom_call") for p in programs] == [1, 1]
    assert ["stablehlo.while" in p for p in programs] == [True, False]


def test_warp_copies_brax_s_solver_settings_and_reports_a_full_contact_buffer():
    """Brax sets ant's solver on env.sys only; Warp gets it, and the same reset observations
    (the reset quaternion normalised). One contact slot for every world: the ant's feet overflow
    it, and the episode says so; with the default slots nothing overflows."""
    roomy = make_env("ant", "mjx", physics="warp", warp_worlds=2)
    model = roomy._pipeline.model
    assert (int(model.opt.iterations), int(model.opt.ls_iterations)) == (1, 4)  # Brax's ant
    keys = jax.random.split(jax.random.key(3), 2)
    mjx_reset = jax.jit(jax.vmap(make_env("ant", "mjx").reset))(keys)
    got = jax.jit(jax.vmap(roomy.reset))(keys).obs
    np.testing.assert_allclose(got, mjx_reset.obs, atol=1e-6)
    assert not np.asarray(jax.vmap(physics_overflow)(mjx_reset)).any()  # MJX's JAX: never
    tuned = make_env("hopper", "mjx", 0, 10, physics="warp")
    assert int(tuned.sys.opt.ls_iterations) == 10
    assert int(tuned._pipeline.model.opt.ls_iterations) == 10

    tight = make_env("ant", "mjx", physics="warp", warp_worlds=1, warp_contacts_per_world=1)
    episodes = _play(tight, 1, 2, 5)
    assert np.asarray(episodes.physics_overflow).all()
    assert not np.asarray(_play(roomy, 1, 2, 5).physics_overflow).any()
    mask = guards.nonfinite_mask({"physics_overflow": episodes.physics_overflow})
    assert guards.describe(int(mask)) == ["physics_overflow"]


def test_cem_td3_trains_with_warp_physics_through_the_runner_s_driver():
    """CEM-TD3 on hopper with Warp, 2 seeds vmapped in the runner's driver (4 generations a
    call, the budget reached after 3): finite, no overflow, and a seed past the budget frozen
    (the budget guard is a select under the seed vmap, where Warp refuses a batched model)."""
    from experiments.driver import RunOptions, make_driver, make_final_evaluation, row_shapes

    config = tiny_config(
        env="hopper",
        physics="warp",
        episode_length=10,
        start_steps=0,
        total_steps=100,
        pop_size=4,
        num_learners=2,
        num_elites=2,
        num_eval_episodes=1,
    )
    config = with_warp_worlds(config, 2)
    assert config.warp_worlds == 2 * play_worlds(config)
    trainer = make_trainer(config)
    state = jax.jit(jax.vmap(trainer.init))(jax.random.split(jax.random.key(0), 2))
    driver = make_driver(RunOptions(num_seeds=2, chunk=4), trainer)
    state, metrics, progress = driver(state, jnp.int32(config.total_steps))
    evaluation = make_final_evaluation(trainer, row_shapes(metrics))
    state, final = evaluation((state, progress["crossed"]))
    active = np.asarray(metrics["active"])  # [seeds, chunk]
    steps = np.asarray(metrics["env_steps"])
    assert active[:, 0].all() and not active[:, -1].any()
    last = steps[np.arange(2), active.sum(axis=1) - 1]  # [seeds] after the last real generation
    assert (last >= config.total_steps).all()
    np.testing.assert_array_equal(np.asarray(state.total_steps), last)  # then frozen
    assert np.asarray(final["active"]).all()  # each seed's final evaluation, in this call
    assert (np.asarray(metrics["nonfinite"])[active] == 0).all()
    assert np.isfinite(np.asarray(metrics["critic_loss"])[active]).all()


def test_the_graph_mode_reaches_warp_and_none_steps_as_mjx_s_choice_on_the_cpu():
    """`warp_graph_mode` is the mode MuJoCo Warp's calls are built with; on a CPU, `none` plays
    the same bits as `auto` (MJX's choice there, plain launches), and a mode that captures CUDA
    graphs is refused when the environment is made, before anything compiles."""
    import warp

    def hopper(mode):
        return make_env("hopper", "mjx", physics="warp", warp_worlds=2, warp_graph_mode=mode)

    none = hopper("none")
    assert none._pipeline.model.opt._impl.graph_mode == warp.JaxCallableGraphMode.NONE
    if jax.default_backend() == "cpu":
        with pytest.raises(ValueError, match="warp_graph_mode=warp_staged captures CUDA graphs"):
            hopper("warp_staged")
        auto = _play(hopper("auto"), 1, 2, 5)
        jax.tree.map(np.testing.assert_array_equal, _play(none, 1, 2, 5), auto)
    else:  # a GPU: the capturing modes are built as named
        staged = hopper("warp_staged")._pipeline.model.opt._impl.graph_mode
        assert staged == warp.JaxCallableGraphMode.WARP_STAGED


def test_physics_is_validated_before_anything_is_built():
    # Where environments are made (make_trainer), before anything compiles
    with pytest.raises(ValueError, match="physics='warp' steps MuJoCo models on backend=mjx"):
        make_trainer(Config(env="toy", physics="warp"))
    with pytest.raises(ValueError, match="physics='warp' steps MuJoCo models on backend=mjx"):
        make_trainer(Config(env="swimmer", backend="generalized", physics="warp"))
    with pytest.raises(ValueError, match="physics='bogus' is unknown"):
        Config(env="hopper", physics="bogus")
    with pytest.raises(ValueError, match="warp_worlds=-1 must be >= 0"):
        Config(env="hopper", physics="warp", warp_worlds=-1)
    with pytest.raises(ValueError, match="warp_graph_mode='cuda' is unknown; valid: .*warp_staged"):
        Config(env="hopper", physics="warp", warp_graph_mode="cuda")
    assert with_warp_worlds(Config(env="hopper"), 10).warp_worlds == 0  # jax physics: untouched


def test_physics_benchmark_times_each_graph_mode_against_mjx(monkeypatch, capsys):
    """`benchmarks.physics --no-fidelity --graph-modes auto,none`: per batch, MJX's step and one
    column per mode, each timed on an env built with that mode; the speedup is MJX's time over
    the fastest mode's; a misspelt mode stops it before any env is made."""
    import warp

    from benchmarks import physics

    none = warp.JaxCallableGraphMode.NONE  # 1 ms; MJX's choice of mode (auto) 4 ms; MJX 6 ms
    timed = []

    def env_step_seconds(env, batch, steps=200):
        pipeline = env._pipeline
        mode = pipeline.model.opt._impl.graph_mode if hasattr(pipeline, "model") else "jax"
        timed.append((mode, batch))
        return 6e-3 if mode == "jax" else 1e-3 if mode == none else 4e-3

    monkeypatch.setattr(physics, "env_step_seconds", env_step_seconds)
    rows = physics.main(["--envs", "hopper", "--no-fidelity", "--batches", "2,3",
                         "--graph-modes", "auto,none"])
    auto = next(mode for mode, _ in timed if mode != "jax")
    assert auto != none  # auto is MJX's choice, not `none`
    assert timed == [("jax", 2), (auto, 2), (none, 2), ("jax", 3), (auto, 3), (none, 3)]
    assert [r["batch"] for r in rows] == [2, 3] and "qpos_diff_max" not in rows[0]
    assert rows[0]["jax_step_ms"] == pytest.approx(6.0)
    assert rows[0]["warp_none_step_ms"] == pytest.approx(1.0)
    assert rows[0]["speedup"] == pytest.approx(6.0)  # against the fastest mode, `none`
    assert "| hopper | 2 | 6 |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="--graph-modes 'auto,cuda'"):
        physics.main(["--envs", "hopper", "--no-fidelity", "--graph-modes", "auto,cuda"])

    timed.clear()  # --unfused: each mode again with warp_fuse_frames=false, built that way
    monkeypatch.setattr(physics, "env_step_seconds", lambda env, batch, steps=200: (
        timed.append("pipeline_step" in vars(env)) or 2e-3))
    rows = physics.main(["--envs", "hopper", "--no-fidelity", "--batches", "2",
                         "--graph-modes", "auto,none", "--unfused"])
    assert timed == [False, True, False, True, False]  # MJX's, then auto, unfused, none, unfused
    assert [k for k in rows[0] if k.endswith("_ms")] == [
        "jax_step_ms", "warp_step_ms", "warp_unfused_step_ms", "warp_none_step_ms",
        "warp_none_unfused_step_ms"]
