"""CRP dynamic bottle holding (CRP Sec. A.5, Tables 3 and 5, in simulation): a LEAP-like hand grasps
an empty bottle, lifts it and holds it while 250 g of water are poured in; CRP with M = 1..4
aggregated chunks, against the position-only policy and a fixed closure; grasping per KL weight.

    python experiments/crp_bottle.py                  # CPU default preset (~15 min on 2 cores)
    python experiments/crp_bottle.py --config full    # the paper's data and model, 500 trials per cell
    python experiments/crp_bottle.py --help           # every config key, its type and default
    python experiments/crp_bottle.py eval.M=[1,3] eval.trials=20
"""
from cmpjax.harness.cli import Experiment, entry

EXPERIMENT = Experiment(name="crp_bottle", prog="crp_bottle", presets="crp_bottle",
                        schema="cmpjax.methods.crp.config:CRPConfig", fixed=("task=bottle",),
                        description="CRP bottle holding under a rising load (CRP Tables 3, 5)",
                        run="cmpjax.methods.crp.pipeline:run_pipeline", plan="cmpjax.methods.crp.pipeline:stage_plan")

if __name__ == "__main__":
    entry(EXPERIMENT)
