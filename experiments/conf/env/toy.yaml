# @package _global_
# Pure-JAX point mass that must reach the origin (cemrl_jax.envs.PointEnv); backend is ignored.
env: toy
backend: mjx
episode_length: 50
