"""`python -m experiments.evaluate <run dir>`: play a trained policy, print returns, write a replay.

  python -m experiments.evaluate runs/ant/cem_td3/<time>-seed0                # 10 episodes
  python -m experiments.evaluate <run dir> --episodes 5 --seed 3 --out /tmp/x  # trained seed 3

Loads `<run dir>/policy/` (the final mean actor, or the latest checkpoint's for a run that is
still going), plays deterministic episodes from `jax.random.key(--key + i)`, prints each return
and writes into `<run dir>/eval/` (or --out): `returns.json`, and a replay: `replay.html` (Brax's
viewer with its scripts inlined, so it opens offline: the first episode) for Brax environments,
`replay.png` (the point's paths in the plane, every episode) for the toy environments. Exit status
2 for bad arguments (e.g. --episode-length 0, --out naming a file), a run without a policy or an
environment whose observation/action sizes differ from the policy's; 4 if a file cannot be
written.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
from pathlib import Path

with contextlib.redirect_stdout(io.StringIO()):  # mujoco prints "Failed to import warp" here
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cemrl_jax.envs import TOY_ENVS, make_env, observation_size
    from cemrl_jax.networks import Actor
    from cemrl_jax.policy import load_policy, read_info
    from cemrl_jax.rollout import rollout
    from experiments.checkpoints import POLICY_DIR
    from experiments.progress import quiet_libraries
    from experiments.rundir import EXIT_IO, FileSystemError, doing


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.evaluate",
        description="Play a trained policy: print episode returns and write a replay.",
    )
    parser.add_argument("run_dir", type=Path, help="a run directory (holds policy/)")
    parser.add_argument("--episodes", type=int, default=10, help="episodes to play (10)")
    parser.add_argument("--seed", type=int, default=None, help="which trained seed (the first)")
    parser.add_argument("--key", type=int, default=0, help="episode i starts from key(key + i)")
    parser.add_argument("--env", default=None, help="another environment (default: the run's)")
    parser.add_argument("--backend", default=None, help="another Brax backend")
    parser.add_argument(
        "--episode-length", type=int, default=None, help="steps per episode (the run's)"
    )
    parser.add_argument("--out", type=Path, default=None, help="default: <run dir>/eval")
    parser.add_argument("--no-replay", action="store_true", help="only print the returns")
    return parser.parse_args(argv)


def _render_brax(env, key, actor: Actor, params, episode_length: int, path: Path) -> None:
    """One episode as Brax's HTML viewer (three.js; open the file in a browser)."""
    from brax.io import html

    @jax.jit
    def play(key):
        def step(state, _):
            next_state = env.step(state, actor.apply(params, state.obs))
            return next_state, (next_state.pipeline_state, next_state.done)

        first = env.reset(key)
        _, (states, done) = jax.lax.scan(step, first, length=episode_length)
        return first.pipeline_state, states, done

    first, states, done = jax.device_get(play(key))
    ended = np.flatnonzero(np.asarray(done) > 0)
    num = int(ended[0]) + 1 if ended.size else episode_length  # frames up to the termination
    frames = [first] + [jax.tree.map(lambda x, i=i: x[i], states) for i in range(num)]
    from experiments.replay_html import self_contained

    text = self_contained(html.render(env.sys, frames))
    with doing("write", path):
        path.write_text(text)


def _plot_toy(episodes, path: Path, radius: float | None) -> None:
    """The point's path in the plane for each episode; the target is the origin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    obs = np.asarray(episodes.transitions.obs)  # [episodes, episode_length, 2]
    next_obs = np.asarray(episodes.transitions.next_obs)
    mask = np.asarray(episodes.mask)
    fig, ax = plt.subplots(figsize=(5, 5))
    for i in range(obs.shape[0]):
        steps = int(mask[i].sum())
        path_xy = np.concatenate([obs[i, :1], next_obs[i, :steps]])
        ax.plot(path_xy[:, 0], path_xy[:, 1], "-", lw=1, alpha=0.8)
        ax.plot(*path_xy[0], "o", ms=4, color="gray")
    ax.plot(0, 0, "*", ms=14, color="crimson", label="target")
    if radius is not None:
        ax.add_patch(plt.Circle((0, 0), radius, fill=False, ls="--", color="gray"))
    ax.set_aspect("equal")
    ax.set_xlim(-2, 2)
    ax.set_ylim(-2, 2)
    ax.set_title("mean actor: paths from the starts (dots) to the target")
    ax.legend(loc="upper right")
    fig.tight_layout()
    with doing("write", path):
        fig.savefig(path, dpi=100)
    plt.close(fig)


def evaluate(args: argparse.Namespace) -> int:
    policy_dir = args.run_dir / POLICY_DIR
    info = read_info(policy_dir)
    env_name = args.env or info["env"]
    backend = args.backend or info["backend"]
    episode_length = info["episode_length"] if args.episode_length is None else args.episode_length
    if args.episodes < 1:
        raise ValueError(f"--episodes={args.episodes} must be >= 1")
    if episode_length < 1:
        raise ValueError(f"--episode-length={episode_length} must be >= 1")
    out = args.out or args.run_dir / "eval"
    if out.exists() and not out.is_dir():
        raise ValueError(f"cannot write the evaluation into {out}: it is a file, not a folder")
    env = make_env(  # the physics the policy was trained on
        env_name, backend, info.get("solver_iterations", 0), info.get("solver_ls_iterations", 0)
    )
    actor, params, seed, info = load_policy(
        policy_dir, args.seed, observation_size(env), env.action_size
    )
    keys = jax.vmap(jax.random.key)(jnp.arange(args.key, args.key + args.episodes))
    play = jax.jit(jax.vmap(lambda k: rollout(k, env, actor.apply, params, episode_length)))
    episodes = jax.device_get(play(keys))
    returns = np.asarray(episodes.episode_return, np.float64)
    lengths = np.asarray(episodes.length)
    physics = "pure JAX" if env_name in TOY_ENVS else backend
    state = "final" if info.get("final") else f"generation {info.get('generation')} (not final)"
    print(
        f"{info['algo']} policy of seed {seed} ({state}) on {env_name} ({physics}), "
        f"{args.episodes} episodes of at most {episode_length} steps:"
    )
    for i, (ret, length) in enumerate(zip(returns, lengths, strict=True)):
        print(f"  episode {i}: return {ret:.4g} ({int(length)} steps)")
    print(
        f"mean {returns.mean():.4g} ± {returns.std():.4g} (std), min {returns.min():.4g}, "
        f"max {returns.max():.4g}"
    )

    with doing("create the folder", out):
        out.mkdir(parents=True, exist_ok=True)
    record = {
        "env": env_name,
        "backend": backend,
        "seed": seed,
        "episode_length": episode_length,
        "keys": list(range(args.key, args.key + args.episodes)),
        "returns": returns.tolist(),
        "lengths": lengths.tolist(),
    }
    with doing("write", out / "returns.json"):
        (out / "returns.json").write_text(json.dumps(record, indent=2) + "\n")
    if not args.no_replay:
        if env_name in TOY_ENVS:
            path = out / "replay.png"
            _plot_toy(episodes, path, 1.2 if env_name == "toy_terminating" else None)
        else:
            path = out / "replay.html"
            _render_brax(env, keys[0], actor, params, episode_length, path)
        print(f"replay of episode 0: {path}")
    return 0


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    quiet_libraries()
    try:
        status = evaluate(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except FileSystemError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(EXIT_IO)
    if status:
        sys.exit(status)


if __name__ == "__main__":
    main()
