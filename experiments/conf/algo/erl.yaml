# @package _global_
# ERL (Khadka & Tumer, NeurIPS 2018) with its published defaults (cemrl_jax/algos/erl.py), and
# its DDPG learner's own settings (erl.REFERENCE_OVERRIDES). Their per-task settings (Hopper, Ant,
# Walker2d, Reacher) are in experiments/conf/algo_env/erl_<env>.yaml.
algo: erl
actor_hidden: [128, 128]
layer_norm: true
actor_lr: 5.0e-5
critic_lr: 5.0e-4
tau: 1.0e-3
batch_size: 128
