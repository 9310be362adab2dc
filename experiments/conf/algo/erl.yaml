# @package _global_
# ERL (Khadka & Tumer, NeurIPS 2018) with its published defaults, including its DDPG learner's
# own networks and rates: the algorithm's spec sets them (cemrl_jax/algos/erl.py, DEFAULTS).
# Their per-task settings (Hopper, Ant, Walker2d, Reacher) are in
# experiments/conf/algo_env/erl_<env>.yaml.
algo: erl
