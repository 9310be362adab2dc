# @package _global_
# Brax inverted_double_pendulum (MuJoCo MJX physics), 1000-step episodes.
env: inverted_double_pendulum
backend: mjx
episode_length: 1000
