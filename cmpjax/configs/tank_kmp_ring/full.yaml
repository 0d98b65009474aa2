# GPU-machine preset: 500 evaluation operators per method, 100 validation operators.
backend: auto
n_threads: 16
eval:
  operators: 500
  validation_operators: 100
