# @package _global_
# The point mass with a NaN reward from step 5 on: exercises the non-finite guard.
env: toy_nan
backend: mjx
episode_length: 20
