# @package _global_
# Brax pusher (MuJoCo MJX physics), 1000-step episodes.
env: pusher
backend: mjx
episode_length: 1000
