# CPU preset: 60 teleoperated bottle holdings, a small model, 50 trials per cell. Timings:
# docs/results/crp_bottle.md.
task: bottle
eval: {trials: 50}
