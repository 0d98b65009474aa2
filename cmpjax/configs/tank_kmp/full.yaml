# GPU-machine preset: 500 operators per direction and method.
backend: auto
n_threads: 16
eval:
  operators: 500
