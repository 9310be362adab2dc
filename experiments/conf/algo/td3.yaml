# @package _global_
# TD3 as the CEM-RL authors ran it: the CEM-RL networks, 10,000 random start steps, Gaussian
# exploration noise 0.1, policy delay 2, a target actor, training after each episode for as many
# iterations as steps collected, the actor evaluated over 10 deterministic episodes every
# eval_every=5000 counted steps (see cemrl_jax/algos/multi_td3.py).
algo: td3
