"""Energy-tank corrections of a learned bearing-ring skill (Energy tanks Sec. V-B, in simulation):
simulated operators lift the FR3 over a new obstacle and move it to a moved station; the
uncertainty-aware tanks against fixed-P_d tanks, a tuned force threshold and no correction.

    python experiments/tank_kmp_ring.py                  # CPU default preset
    python experiments/tank_kmp_ring.py --config full    # 500 operators per method
    python experiments/tank_kmp_ring.py --help           # every config key, its type and default
    python experiments/tank_kmp_ring.py eval.operators=20 eval.methods=[tank_kmp,tank_fixed_pd]
"""
from cmpjax.harness.cli import Experiment, entry

EXPERIMENT = Experiment(name="tank_kmp_ring", prog="tank_kmp_ring", presets="tank_kmp_ring",
                        schema="cmpjax.methods.tank_kmp.config:TankRingConfig",
                        description="Energy-tank corrections of a KMP bearing-ring skill (Energy tanks Sec. V-B)",
                        run="cmpjax.methods.tank_kmp.ring:run_pipeline",
                        plan="cmpjax.methods.tank_kmp.ring:stage_plan")

if __name__ == "__main__":
    entry(EXPERIMENT)
