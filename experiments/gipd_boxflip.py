"""GIPD on BoxFlip against Diffusion Policy and ACP (GIPD Tables II-IV, in simulation).

    python experiments/gipd_boxflip.py                     # CPU default preset
    python experiments/gipd_boxflip.py --config medium     # CPU preset: 64 demos, 100/50 trials (~11 min)
    python experiments/gipd_boxflip.py --config full       # GPU-machine preset (64 demos, 500 trials; backend=mjx for GPU physics)
    python experiments/gipd_boxflip.py --resume            # continue the latest run
    python experiments/gipd_boxflip.py eval.nominal_trials=50 seed=1
"""
import sys
from pathlib import Path

from cmpjax.methods.gipd.experiment import main

if __name__ == "__main__":
    main("boxflip", sys.argv[1:], config_dir=Path(__file__).resolve().parents[1] / "configs" / "gipd")
