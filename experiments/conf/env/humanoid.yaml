# @package _global_
# Brax humanoid (MuJoCo MJX physics), 1000-step episodes; falls end an episode.
env: humanoid
backend: mjx
episode_length: 1000
