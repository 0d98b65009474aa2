# GPU-machine preset: 64 demonstrations, bigger networks, 500 trials per method and condition, physics
# batched on the GPU (mjx). backend=mujoco n_threads=16 keeps the physics on the C engine (results
# differ between backends: see README).
# Measured on one H200 (2026-12-15, benchmarks/gpu_gipd_full.sh): every 64-world rollout of the data
# stages took 84-91 s including its XLA compile (not timed apart), the data stages 400 s in all. The
# GIPD training stage at 6000 steps took 425 s: ~195 s of steps by the logged 26 ms/step, the rest
# dataset building, compiles, validation and saving. Its held-out loss bottomed out at 1500-2000
# steps (0.0126) and rose to 0.0184 by 6000, hence 2000 steps here.
# End to end (2026-12-15, H200, commit 7b91d28): with the data stages restored, PARALLEL=1 trained
# the three methods and ran their 3000 evaluation trials in 406 s. BoxFlip nominal GIPD / ACP / DP
# 0 / 401 / 171 of 500, heavy 0 / 388 / 84: GIPD's single training stalled, and without selection
# (trials: 0) nothing caught it. The default preset shows select.trials>0 with select.restarts=3
# catching such trainings (README); not yet run at this size.
backend: mjx
n_threads: 16
demos:
  n: 64
train:
  steps: 2000
  batch_size: 256
  ckpt_every: 1000
select:
  trials: 0             # select.trials=50 adds per method one rollout compile (candidates share it:
                        # weights are rollout arguments) and select.candidates rollouts of 50 worlds
timing:
  steps: 2000
policy:
  down_dims: [64, 128, 256]
  obs_embed: 128
eval:
  nominal_trials: 500
  challenging_trials: 500
