# @package _global_
# Brax walker2d (MuJoCo MJX physics), 1000-step episodes as in the paper; falls end an episode.
env: walker2d
backend: mjx
episode_length: 1000
