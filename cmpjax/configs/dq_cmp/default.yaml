# CPU preset: 50 held-out start poses per method x stiffness cell (the paper's five stiffnesses),
# the nominal and the task's challenging condition (shoe: strong adhesion; foam: a 1.5x stiffer
# strip), 6 training poses, 20 generalization poses, on the C engine.
# Timings: docs/results/dq_cmp_shoe.md, docs/results/dq_cmp_foam.md.
backend: mujoco
eval:
  poses: 50
  conditions: [nominal, challenging]
  generalization_poses: 20
