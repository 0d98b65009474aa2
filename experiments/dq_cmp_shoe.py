"""DQ-CMP vs DQ-DMP on shoe-sole detachment (DQ-CMP Figs. 4-6 and 9-10, in simulation).

    python experiments/dq_cmp_shoe.py                   # CPU default preset
    python experiments/dq_cmp_shoe.py --config full     # GPU-machine preset: 500 start poses per cell
    python experiments/dq_cmp_shoe.py --resume          # continue the latest run
    python experiments/dq_cmp_shoe.py --help            # every config key, its type and default
    python experiments/dq_cmp_shoe.py eval.poses=50 eval.conditions=[nominal,strong_adhesion]
"""
from cmpjax.harness.cli import entry
from cmpjax.methods.dq_cmp.experiment import experiment

if __name__ == "__main__":
    entry(experiment("shoe"))
