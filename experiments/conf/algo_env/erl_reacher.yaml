# @package _global_
# ERL on Reacher as Khadka & Tumer's run_erl.py sets it: elite fraction 0.2, 5 episodes averaged
# into each fitness (synchronisation every 10 generations, the default).
erl_elite_fraction: 0.2
erl_num_evals: 5
