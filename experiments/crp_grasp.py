"""CRP teleoperated grasping (CRP Sec. A.1, Tables 1 and 4, in simulation): a LEAP-like hand grasps
ten objects of different stiffness from an operator's closing intent; CRP (currents) against the
same policy on joint positions only and a fixed closure; fist closing per KL weight.

    python experiments/crp_grasp.py                  # CPU default preset (~15 min on 2 cores)
    python experiments/crp_grasp.py --config full    # the paper's data, model and 500 trials per method
    python experiments/crp_grasp.py --help           # every config key, its type and default
    python experiments/crp_grasp.py eval.trials=20 eval.methods=[crp,fixed_closure]
"""
from cmpjax.harness.cli import Experiment, entry

EXPERIMENT = Experiment(name="crp_grasp", prog="crp_grasp", presets="crp_grasp",
                        schema="cmpjax.methods.crp.config:CRPConfig", fixed=("task=grasp",),
                        description="CRP teleoperated grasping of objects of different stiffness (CRP Tables 1, 4)",
                        run="cmpjax.methods.crp.pipeline:run_pipeline", plan="cmpjax.methods.crp.pipeline:stage_plan")

if __name__ == "__main__":
    entry(EXPERIMENT)
