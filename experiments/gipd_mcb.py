"""GIPD on MCB switch toggling against Diffusion Policy and ACP (GIPD Tables II-IV, in simulation).

    python experiments/gipd_mcb.py                     # CPU default preset
    python experiments/gipd_mcb.py --config medium     # CPU preset: 64 demos, 100/50 trials
    python experiments/gipd_mcb.py --config full       # GPU-machine preset (64 demos, 500 trials; backend=mjx for GPU physics)
    python experiments/gipd_mcb.py --resume            # continue the latest run
    python experiments/gipd_mcb.py eval.nominal_trials=50 seed=1
"""
import sys
from pathlib import Path

from cmpjax.methods.gipd.experiment import main

if __name__ == "__main__":
    main("mcb", sys.argv[1:], config_dir=Path(__file__).resolve().parents[1] / "configs" / "gipd")
