# GPU-machine preset: 64 demonstrations, bigger networks, 6000 training steps, 500 trials per method
# and condition. Physics on the C engine over 16 host threads (networks, sampler, executor and
# impedance jitted on the GPU): for these contact-rich scenes it needs no per-batch-size XLA
# compile of the whole rollout, which is what makes mjx slow to start (see README, "GPU").
# For batched physics on the GPU itself use backend=mjx (and experiments/sweep.py for sweeps).
backend: mujoco
n_threads: 16
demos:
  n: 64
train:
  steps: 6000
  batch_size: 256
timing:
  steps: 2000
policy:
  down_dims: [64, 128, 256]
  obs_embed: 128
eval:
  nominal_trials: 500
  challenging_trials: 500
