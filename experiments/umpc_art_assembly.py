"""uMPC-ART against CIC, MPC and MPVIC on cylinder peg-in-hole under goal uncertainty (uMPC-ART
Tables 1-3, Figs. 7-8, in simulation): trained on the large peg, evaluated on it and the others.

    python experiments/umpc_art_assembly.py                   # CPU default preset
    python experiments/umpc_art_assembly.py --config full     # GPU-machine preset: 100 trials per part and method
    python experiments/umpc_art_assembly.py --resume          # continue the latest run
    python experiments/umpc_art_assembly.py --help            # every config key, its type and default
    python experiments/umpc_art_assembly.py eval.trials=4 eval.parts=[peg_cyl12]
"""
from cmpjax.harness.cli import Experiment, entry

EXPERIMENT = Experiment(name="umpc_art_assembly", prog="umpc_art_assembly", presets="umpc_art",
                        schema="cmpjax.methods.umpc_art.config:UMPCARTConfig",
                        description="uMPC-ART vs CIC, MPC, MPVIC on peg-in-hole assembly (uMPC-ART Tables 1-3)",
                        run="cmpjax.methods.umpc_art.pipeline:run_pipeline",
                        plan="cmpjax.methods.umpc_art.pipeline:stage_plan")

if __name__ == "__main__":
    entry(EXPERIMENT)
