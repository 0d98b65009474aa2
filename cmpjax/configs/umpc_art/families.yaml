# CPU preset over the three task families: trained on the 16 mm cylinder peg, the 3-prong plug and
# the wheel bearing; 4 trials per method on a square peg, a gear, both plugs and both car parts.
backend: mujoco
eval:
  trials: 4
  parts: [peg_sq12, gear_40, plug_3prong, plug_2prong, brake_bearing, brake_disc]
