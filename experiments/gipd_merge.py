"""Merge per-method GIPD runs of one comparison into one report (Tables II-IV).

    python experiments/gipd_merge.py RUN_DIR [RUN_DIR ...] --out DIR

Each RUN_DIR evaluated some of the methods (``eval.methods=[...]``) on the same data stages
(``--reuse-data``), e.g. as parallel processes on one GPU; see :mod:`cmpjax.methods.gipd.merge`.
"""
from __future__ import annotations

import argparse

from cmpjax.methods.gipd.merge import merge_runs


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dirs", nargs="+", help="finished run folders, one comparison")
    ap.add_argument("--out", required=True, help="new folder for tables.md, metrics.json, config.yaml, plot")
    args = ap.parse_args(argv)
    md = merge_runs(args.run_dirs, args.out)
    print(md)
    print(f"[merge] report in {args.out}")
    return args.out


if __name__ == "__main__":  # pragma: no cover
    main()
