# @package _global_
# Brax ant (MuJoCo MJX physics), 1000-step episodes as in the paper.
env: ant
backend: mjx
episode_length: 1000
