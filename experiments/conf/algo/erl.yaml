# @package _global_
# ERL (Khadka & Tumer, NeurIPS 2018) with its published defaults, including its DDPG learner's
# own networks and rates: the algorithm's spec sets them (cemrl_jax/algos/erl.py, DEFAULTS).
algo: erl
