# @package _global_
# Brax hopper (MuJoCo MJX physics), 1000-step episodes as in the paper; falls end an episode.
env: hopper
backend: mjx
episode_length: 1000
