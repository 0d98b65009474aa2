# CPU preset: the GIPDConfig defaults (16 demonstrations; 20 nominal and 10 challenging trials per
# method, the paper's counts) on the C engine. Timings: docs/results/gipd_boxflip.md.
backend: mujoco
