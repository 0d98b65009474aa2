# GPU-machine preset: 64 demonstrations, bigger networks, 500 trials per method and condition, physics
# batched on the GPU (mjx); checkpoints chosen on 50 validation worlds per candidate, up to 3 trainings
# per method. backend=mujoco n_threads=16 keeps the physics on the C engine. Procedure and results:
# benchmarks/README.md, docs/results/gipd_boxflip.md.
backend: mjx
n_threads: 16
demos:
  n: 64
train:
  steps: 2000
  batch_size: 256
  ckpt_every: 1000
select:
  trials: 50
  restarts: 3
timing:
  steps: 2000
policy:
  down_dims: [64, 128, 256]
  obs_embed: 128
eval:
  nominal_trials: 500
  challenging_trials: 500
