# python -m experiments.run [key=value ...]
# Every cemrl_jax.Config field is a key too (with Config's default: the authors' reference code),
# added by experiments/run.py as the `cemrl_config` node; `--cfg job` prints them all. A field
# that some algorithm sets (ERL's networks and rates) is null there: the chosen algorithm's default.
defaults:
  - cemrl_config
  - env: ant
  - algo: cem_td3
  # an algorithm's settings for one environment, where it has any: algo_env/<algo>_<env>.yaml
  - optional algo_env: ${algo}_${env}
  - override hydra/job_logging: cemrl
  - _self_

# --- runner options (experiments.driver.RunOptions; not part of cemrl_jax.Config) -------------
seed: 0                   # first seed; seed k uses jax.random.key(k)
num_seeds: 1              # seeds seed..seed+num_seeds-1, vmapped in one program
chunk: 1                  # generations per jitted call (a lax.scan); logs/checkpoints in between
checkpoint_every: 10      # generations between checkpoints (0: only at the end)
keep_checkpoints: 3       # the last k checkpoints are kept
async_checkpoint: true    # write checkpoints in a background thread
progress: true            # progress bar on a terminal, else a status line every 30 s
tensorboard: true         # TensorBoard event files under <run dir>/tb
wandb: false              # also log to Weights & Biases (pip install wandb)
wandb_project: cemrl_jax
wandb_entity: null
deterministic: false      # XLA_FLAGS=--xla_gpu_deterministic_ops=true (slower on GPU)
compile_cache: ~/.cache/cemrl_jax/xla   # JAX's persistent compilation cache (null: off)
retire_seeds: true        # a seed that reached total_steps leaves the vmapped batch (1 recompile)
retire_saving: 50         # ... where that saves this many seed-generations (0: whenever one runs on)
retire_lag: 20            # ... after riding along this many generations while it compiles beside (0: at once)
devices: auto             # devices the seeds are sharded over: a count dividing num_seeds, or auto
pop_devices: 1            # devices every population is split over: a count dividing pop_size
num_processes: 1          # processes (hosts) of one run: 1; N with process_id and coordinator; 0 = detect
process_id: null          # this process's index in [0, num_processes)
coordinator: null         # host:port of process 0, reachable from every process
resume: null              # a run directory to continue from its last checkpoint

hydra:
  run:
    dir: ${cemrl_run_dir:${resume},runs/${env}/${algo}/${now:%Y-%m-%d_%H-%M-%S}-${cemrl_seeds:${seed},${num_seeds}}}
  sweep:
    dir: runs/sweeps/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-${env}-${algo}-${cemrl_seeds:${seed},${num_seeds}}
  output_subdir: ${cemrl_output_subdir:${resume}}   # Hydra's record; not rewritten on resume
  job:
    name: run
