# @package _global_
# Brax halfcheetah (MuJoCo MJX physics), 1000-step episodes as in the paper.
env: halfcheetah
backend: mjx
episode_length: 1000
