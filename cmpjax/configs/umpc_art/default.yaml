# CPU preset: the peg family (trained on the 16 mm cylinder peg), 5 trials per method on the 16 mm
# and 8 mm pegs in the uncertain condition (goal 1-3 mm off), on the C engine.
# Timings: docs/results/umpc_art_assembly.md.
backend: mujoco
