# CPU preset: 50 held-out start poses per method x stiffness cell (the paper's five stiffnesses),
# nominal and strong adhesion, 6 training poses, 20 generalization poses, on the C engine.
# Timings: docs/results/dq_cmp_shoe.md.
backend: mujoco
eval:
  poses: 50
  conditions: [nominal, strong_adhesion]
  generalization_poses: 20
