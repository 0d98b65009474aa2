"""DQ-CMP vs DQ-DMP on bimanual foam-in-box (DQ-CMP Figs. 7-8 and the Fig. 6 stiffness sweep, in
simulation): two FR3s, one DQ-DMP, wrench primitive and GP per arm.

    python experiments/dq_cmp_foam.py                   # CPU default preset
    python experiments/dq_cmp_foam.py --config full     # GPU-machine preset: 500 start poses per cell
    python experiments/dq_cmp_foam.py --resume          # continue the latest run
    python experiments/dq_cmp_foam.py --help            # every config key, its type and default
    python experiments/dq_cmp_foam.py eval.k_w=[50,100,200,400,700]
"""
from cmpjax.harness.cli import entry
from cmpjax.methods.dq_cmp.experiment import experiment

if __name__ == "__main__":
    entry(experiment("foam"))
