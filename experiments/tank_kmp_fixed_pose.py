"""Energy-tank intention detection on a held pose (Energy tanks Sec. V-A, in simulation): simulated
operators push the FR3 to correct its pose; uncertainty-aware tanks vs fixed-P_d tanks vs a force
threshold.

    python experiments/tank_kmp_fixed_pose.py                  # CPU default preset
    python experiments/tank_kmp_fixed_pose.py --config full    # 500 operators per direction
    python experiments/tank_kmp_fixed_pose.py --help           # every config key, its type and default
    python experiments/tank_kmp_fixed_pose.py eval.operators=20 operator.force=[20,60]
"""
from cmpjax.harness.cli import Experiment, entry

EXPERIMENT = Experiment(name="tank_kmp_fixed_pose", prog="tank_kmp_fixed_pose", presets="tank_kmp",
                        schema="cmpjax.methods.tank_kmp.config:TankFixedPoseConfig",
                        description="Energy tanks vs fixed P_d vs force threshold on a held FR3 pose (Energy tanks Sec. V-A)",
                        run="cmpjax.methods.tank_kmp.pipeline:run_pipeline",
                        plan="cmpjax.methods.tank_kmp.pipeline:stage_plan")

if __name__ == "__main__":
    entry(EXPERIMENT)
