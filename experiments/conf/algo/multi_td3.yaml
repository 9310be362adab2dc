# @package _global_
# Multi-actor TD3 (the paper's ablation): num_learners=5 actors share one critic, no CEM.
algo: multi_td3
