# CPU preset: trained on the 16 mm peg, 6 trials per method on the 16 mm and 8 mm pegs in the
# uncertain condition (goal 1-3 mm off), 8 s episodes, on the C engine.
# Timings: docs/results/umpc_art_assembly.md.
backend: mujoco
