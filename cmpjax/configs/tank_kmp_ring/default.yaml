# CPU preset: 3 demonstrations, 60 evaluation operators (and 20 validation operators for the
# threshold), four methods, 10 s episodes on the C engine. Timings: docs/results/tank_kmp_ring.md.
backend: mujoco
eval:
  operators: 60
