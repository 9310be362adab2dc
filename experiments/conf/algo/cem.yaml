# @package _global_
# Plain CEM (sepCEM of the reference code): no critic, no replay buffer, no gradient steps.
algo: cem
