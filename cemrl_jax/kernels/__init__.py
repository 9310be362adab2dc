"""Hand-written learner steps (Pallas): `actor_step_impl` / `critic_step_impl = "pallas"`.

`common` holds the padded sizes, the layer kernels (a layer's forward pass, its backward pass,
its weight gradient with Adam) and Adam itself; `layouts` maps Flax params to the padded trees
and back; `actor_step` and `critic_step` chain the kernels into one TD3 step of CEM-RL's
gradient blocks, one launch a layer pass.

Their matmuls follow `Config.matmul_precision`. The critic's one-wide output layer is no matmul
here: q is the row sum of its terms leaky(z2) v3 and dL/dz2 elementwise, exact float32 whatever
the setting, where XLA's path runs it as a dot (TF32 under `default` on NVIDIA Ampere and newer).
"""
