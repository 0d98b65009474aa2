"""GIPD on LEGO insertion against Diffusion Policy and ACP (GIPD Tables II-IV, in simulation).

    python experiments/gipd_lego.py                     # CPU default preset
    python experiments/gipd_lego.py --config medium     # more demonstrations and trials
    python experiments/gipd_lego.py --config full       # GPU-machine preset (mjx physics)
    python experiments/gipd_lego.py --resume            # continue the latest run
    python experiments/gipd_lego.py --help              # every config key, its type and default
    python experiments/gipd_lego.py eval.nominal_trials=50 seed=1
"""
from cmpjax.harness.cli import entry
from cmpjax.methods.gipd.experiment import experiment

if __name__ == "__main__":
    entry(experiment("lego"))
