# @package _global_
# Brax halfcheetah (MuJoCo MJX physics), 1000-step episodes as in the paper.
env: halfcheetah
backend: mjx
episode_length: 1000
# Brax loads halfcheetah with its XML's MJX solver limits (4 iterations, 50 line-search
# iterations). solver_ls_iterations=10 is as close to a converged solver as those limits (one-step
# error 0; the same 0.08 return drift over 16 random 200-step episodes) at 2.2x less time per step
# on a CPU and 2.86x on an H100 (15.4 -> 5.4 ms at batch 20; benchmarks/RESULTS.md). Off unless
# you pass it.
