"""Hand-written learner steps (Pallas): `actor_step_impl` / `critic_step_impl = "pallas"`.

`common` holds the padded layouts' sizes, Adam and the layer kernel; `actor_step` and
`critic_step` each build one TD3 step of CEM-RL's gradient blocks from a rows kernel (forward and
backward over blocks of batch rows) and the layer kernels (weight gradients and Adam over tiles).
"""
