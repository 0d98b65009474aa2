"""Success of GIPD runs pooled over their seeds, with intervals and the spread between runs.

    python experiments/gipd_pool.py RUN_DIR [RUN_DIR ...] [--out DIR]

The runs are one config with other ``seed`` / ``train_seed`` values (one training per method
each), e.g. ``python experiments/gipd_boxflip.py seed=1 train_seed=3``; see
:mod:`cmpjax.methods.gipd.pool`.
"""
from __future__ import annotations

import argparse

from cmpjax.methods.gipd.pool import pool_runs


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dirs", nargs="+", help="finished run folders differing only in their seeds")
    ap.add_argument("--out", default=None, help="folder for pool.md and pool.json (default: print only)")
    args = ap.parse_args(argv)
    md, summary = pool_runs(args.run_dirs, args.out)
    print(md)
    return summary


if __name__ == "__main__":  # pragma: no cover
    main()
