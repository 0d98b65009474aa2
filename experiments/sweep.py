"""Batched ablation sweep of a trained GIPD run over task physics (mass, friction, initial pose).

    python experiments/sweep.py                                   # latest boxflip run, default grid
    python experiments/sweep.py run=runs/gipd_boxflip/<ts> grid.friction_scale=[0.5,1,2] trials=20
    python experiments/sweep.py --task mcb grid.object_mass_scale=null grid.friction_scale=[0.25,1]
    python experiments/sweep.py --config full                     # GPU: mjx, sharded over all GPUs
    python experiments/sweep.py --resume                          # finish the latest sweep of the run

Every (method, condition) is ONE batched rollout over all cells x seeds x trials; on the mjx
backend the worlds are sharded over every local device (``cmpjax.sim.sharding``). Results go to
``<run>/sweeps/<ts>/``: sweep.md, sweep.json, sweep.png, log.txt.
"""
import sys

from cmpjax.harness.cli import EXPECTED

if __name__ == "__main__":
    try:
        from cmpjax.methods.gipd.sweep import main
        main(sys.argv[1:])
    except KeyboardInterrupt:
        sys.exit(130)
    except EXPECTED as e:
        print(f"sweep: error: {e}", file=sys.stderr)
        sys.exit(2)
