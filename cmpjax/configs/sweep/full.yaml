# GPU preset: mass x friction grid, 3 seeds x 50 trials per cell (3750 trials per method), mjx
# backend sharded over every local GPU.
backend: mjx
grid:
  object_mass_scale: [1, 2, 3, 5, 8]
  friction_scale: [0.5, 1.0, 1.5, 2.0, 3.0]
methods: [gipd, acp, dp]
seeds: [0, 1, 2]
trials: 50
