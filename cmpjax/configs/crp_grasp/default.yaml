# CPU preset: 6 teleoperated demonstrations per object and 6 free-space motions, a small model,
# 10 grasps per object and method, 10 fist closings per KL weight. Timings: docs/results/crp_grasp.md.
task: grasp
