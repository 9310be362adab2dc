# @package _global_
# ERL on Ant as Khadka & Tumer's run_erl.py sets it: elite fraction 0.3, the DDPG learner
# synchronised into the population every generation (one episode per fitness, the default).
erl_elite_fraction: 0.3
erl_sync_period: 1
