# @package _global_
# Brax reacher (MuJoCo MJX physics), 1000-step episodes.
env: reacher
backend: mjx
episode_length: 1000
