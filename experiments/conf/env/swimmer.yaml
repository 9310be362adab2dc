# @package _global_
# Brax swimmer: Brax implements it for the generalized backend only.
env: swimmer
backend: generalized
episode_length: 1000
