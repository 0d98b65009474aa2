"""GIPD on BoxFlip on the 7-DoF FR3 against Diffusion Policy and ACP (GIPD Tables II-IV, in simulation).

    python experiments/gipd_boxflip_fr3.py                     # CPU default preset
    python experiments/gipd_boxflip_fr3.py --config medium     # more demonstrations and trials
    python experiments/gipd_boxflip_fr3.py --config full       # GPU-machine preset (mjx physics)
    python experiments/gipd_boxflip_fr3.py --resume            # continue the latest run
    python experiments/gipd_boxflip_fr3.py --help              # every config key, its type and default
    python experiments/gipd_boxflip_fr3.py eval.nominal_trials=50 seed=1
"""
from cmpjax.harness.cli import entry
from cmpjax.methods.gipd.experiment import experiment

if __name__ == "__main__":
    entry(experiment("boxflip_fr3"))
