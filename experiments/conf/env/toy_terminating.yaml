# @package _global_
# The point mass, whose episode ends when it leaves radius 1.2 (early termination).
env: toy_terminating
backend: mjx
episode_length: 50
