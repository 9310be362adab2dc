# @package _global_
# ERL on Hopper as Khadka & Tumer's run_erl.py sets it: elite fraction 0.3, the DDPG learner
# synchronised into the population every generation, 5 episodes averaged into each fitness.
erl_elite_fraction: 0.3
erl_sync_period: 1
erl_num_evals: 5
