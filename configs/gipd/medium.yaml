# CPU preset with enough trials to separate the methods within one seed: 64 demonstrations, 100 nominal and 50
# challenging trials per method, the default networks and training (~10 min alone on 2 cores: 590 s
# for BoxFlip seed 0 with checkpoint selection; seeds 0-2 pooled GIPD/ACP/DP 205/185/134 of 300 nominal,
# 93/93/60 of 150 heavy: see README).
# Measured on BoxFlip with earlier code (no checkpoint selection, LAPACK eigh): seed 0 GIPD 80/100,
# ACP 34/100, DP 4/100 nominal (heavy 40/50, 16/50, 0/50); seed 1 GIPD 20/100, ACP 76/100, DP 47/100
# (heavy 5/50, 32/50, 32/50): compare methods over seeds.
demos:
  n: 64
eval:
  nominal_trials: 100
  challenging_trials: 50
