# CPU preset (the defaults in cmpjax/methods/gipd/defaults.py): ~6 min on 2 cores (BoxFlip 372 s) with the
# paper's trial counts (20 nominal, 10 challenging per method).
backend: mujoco
