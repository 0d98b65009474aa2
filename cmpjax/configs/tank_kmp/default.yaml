# CPU preset: 50 operators per correction direction (x, y, z), every method on the same operators,
# 6 s episodes on the C engine. Timings: docs/results/tank_kmp_fixed_pose.md.
backend: mujoco
eval:
  operators: 50
