# @package _global_
# CEM-DDPG: CEM-RL with DDPG learners (one critic, no target-policy noise).
algo: cem_ddpg
