# GPU-machine preset: 100 trials per part and method on all three cylinder pegs (1800 closed-loop
# trials), 16 assistive runs per kind.
backend: auto
n_threads: 16
assist:
  worlds: 16
eval:
  trials: 100
  parts: [peg_cyl16, peg_cyl12, peg_cyl8]
