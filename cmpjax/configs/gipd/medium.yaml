# CPU preset with enough trials to separate the methods within one seed: 64 demonstrations,
# 100 nominal and 50 challenging trials per method. Results: docs/results/gipd_boxflip.md.
backend: mujoco
demos:
  n: 64
eval:
  nominal_trials: 100
  challenging_trials: 50
