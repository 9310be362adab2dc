# @package _global_
# Brax humanoidstandup (MuJoCo MJX physics), 1000-step episodes.
env: humanoidstandup
backend: mjx
episode_length: 1000
