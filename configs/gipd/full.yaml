# GPU-machine preset: 64 demonstrations, bigger networks, 6000 training steps, 500 trials per method
# and condition, physics batched on the GPU (mjx). Measured on one H100 (2026-12-15): a 1000-world
# batch of 3 s BoxFlip episodes takes 100-127 s on mjx including its XLA compile. The C engine over
# that machine's 16 cores ran 3.9e3 world control ticks/s at batch 256, i.e. ~385 s for the same
# 1000 x 1500 ticks (estimated from that rate, not run), so mjx is ~3.5x faster at this size. Not yet run end to end: expect ~15-20 min (about 10 batched rollouts of 64-500
# worlds at ~1-2 min each, 3 x 6000 training steps), i.e. two or three back-to-back device calls
# with RESUME=1 (benchmarks/gpu_gipd_full.sh) while the machine stays warm. backend=mujoco
# n_threads=16 keeps the physics on the C engine (results differ between backends: see README).
backend: mjx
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
