# GPU-machine preset: the paper's protocol on every part (Tables 1-2): trained on the 16 mm cylinder
# peg, the 3-prong plug and the wheel bearing, evaluated with 100 trials per part and method on all
# 13 parts (7800 closed-loop trials), 16 assistive runs per kind.
backend: auto
n_threads: 16
assist:
  worlds: 16
eval:
  trials: 100
  parts: [peg_cyl16, peg_cyl12, peg_cyl8, peg_sq16, peg_sq12, peg_sq8, gear_20, gear_40, gear_60,
          plug_3prong, plug_2prong, brake_bearing, brake_disc]
