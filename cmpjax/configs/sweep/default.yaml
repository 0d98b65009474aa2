# Sweep preset: box mass x {1, 2, 3, 5, 8} for GIPD, ACP and DP, 3 evaluation seeds x 10 trials per
# cell (150 trials per method). run: null takes the latest finished run of --task under runs/.
grid:
  object_mass_scale: [1, 2, 3, 5, 8]
methods: [gipd, acp, dp]
seeds: [0, 1, 2]
trials: 10
