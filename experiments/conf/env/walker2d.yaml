# @package _global_
# Brax walker2d (MuJoCo MJX physics), 1000-step episodes as in the paper; falls end an episode.
env: walker2d
backend: mjx
episode_length: 1000
# Brax loads walker2d with its XML's MJX solver limits (4 iterations, 50 line-search
# iterations). solver_ls_iterations=10 is as close to a converged solver as those limits (one-step
# error 1.5e-4 for both; return drift 2.4e-4 for both) at 2.2x less time per step on a CPU; its
# GPU factor is not measured yet (benchmarks/RESULTS.md). Off unless you pass it.
