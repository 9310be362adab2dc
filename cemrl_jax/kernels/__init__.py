"""Hand-written learner steps (Pallas): `actor_step_impl` / `critic_step_impl = "pallas"`.

`common` holds the padded layouts' sizes, the layer kernels (a layer's forward pass, its
backward pass, its weight gradient with Adam) and Adam itself; `actor_step` and `critic_step`
chain them into one TD3 step of CEM-RL's gradient blocks, one launch a layer pass.
"""
