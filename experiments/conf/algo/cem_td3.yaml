# @package _global_
# CEM-TD3, the paper's CEM-RL (Pourchot & Sigaud 2019): population 10, 5 elites, 5 TD3 learners;
# every other setting is cemrl_jax.Config's default, i.e. the authors' reference code.
# A new algorithm is one module under cemrl_jax/algos/ that registers its spec, plus one file
# like this one (algo: <name>).
algo: cem_td3
