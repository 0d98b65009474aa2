# GPU-machine preset: 64 demonstrations, bigger networks, 6000 training steps, 500 trials per method
# and condition. Physics on the C engine over 16 host threads (networks, sampler, executor and
# impedance jitted on the GPU), chosen because it needs no XLA compile of the whole rollout per
# batch size (mjx benchmark runs of the full sizes timed out on the GPU machine); not yet timed
# end to end on a GPU. For batched physics on the GPU itself use backend=mjx.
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
