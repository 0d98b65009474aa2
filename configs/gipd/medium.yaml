# CPU preset with enough data to separate the methods: 64 demonstrations, 100 nominal and 50
# challenging trials per method, the default networks and training (~11 min on 2 cores).
# Measured (BoxFlip, seed 0): GIPD 80/100, ACP 34/100, DP 4/100 nominal; heavy 40/50, 16/50, 0/50.
demos:
  n: 64
eval:
  nominal_trials: 100
  challenging_trials: 50
