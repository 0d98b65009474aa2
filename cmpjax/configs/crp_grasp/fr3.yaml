# The hand under a Franka FR3 flange (the paper's LEAP Hand on a Franka), otherwise the default preset.
mount: fr3
task: grasp
