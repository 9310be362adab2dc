# @package _global_
# Brax inverted_pendulum (MuJoCo MJX physics), 1000-step episodes.
env: inverted_pendulum
backend: mjx
episode_length: 1000
