# @package _global_
# Brax hopper (MuJoCo MJX physics), 1000-step episodes as in the paper; falls end an episode.
env: hopper
backend: mjx
episode_length: 1000
# Brax loads hopper with its XML's MJX solver limits (4 iterations, 50 line-search iterations).
# solver_ls_iterations=10 makes the step 2.8x faster with results identical to a converged
# solver on every state checked (benchmarks/RESULTS.md); it is off unless you pass it.
