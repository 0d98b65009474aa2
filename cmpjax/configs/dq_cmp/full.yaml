# GPU-machine preset: 500 held-out start poses per method x stiffness cell in both conditions
# (5000 closed-loop trials per condition as one batch), 100 generalization poses.
backend: auto
n_threads: 16
eval:
  poses: 500
  conditions: [nominal, challenging]
  generalization_poses: 100
