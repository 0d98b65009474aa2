"""``python -m cmpjax``: the registries, and replaying a trial of a finished run.

    python -m cmpjax list                                   # registered tasks and methods
    python -m cmpjax replay RUN --method gipd --trial 3 [--condition challenging] [--no-clip] [--viewer]
    python -m cmpjax replay RUN --method dq_cmp --trial 0     # a DQ-CMP run: the method's N-th world
"""
from __future__ import annotations

import argparse
import json
import os
import sys


def list_registries() -> str:
    from cmpjax.methods import METHODS
    from cmpjax.sim.tasks import TASKS
    w = max(len(n) for n in (*TASKS.names(), *METHODS.names()))
    lines = ["tasks (cmpjax.sim.tasks.TASKS):"]
    for t in TASKS:
        lines.append(f"  {t.name:<{w}}  [{t.paper}] {t.description}; conditions {', '.join(t.conditions)}; "
                     f"run: python {t.command}")
    lines.append("methods (cmpjax.methods.METHODS):")
    for m in METHODS:
        lines.append(f"  {m.name:<{w}}  [{m.paper} {m.role}] {m.display}: {m.description}")
    return "\n".join(lines)


def _replay_for(run_dir: str):
    """The ``replay`` function of the experiment that wrote ``run_dir`` (from its task's paper)."""
    import importlib.util

    import yaml

    from cmpjax.harness.config import ConfigError
    from cmpjax.sim.tasks import TASKS
    with open(os.path.join(run_dir, "config.yaml")) as f:
        task = (yaml.safe_load(f) or {}).get("task")
    paper = TASKS.get(str(task)).paper
    module = f"cmpjax.methods.{paper}.replay"
    if importlib.util.find_spec(module) is None:
        raise ConfigError(f"the {paper} experiment has no replay")
    return importlib.import_module(module).replay


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m cmpjax", description="cmpjax registries and trial replay")
    sub = ap.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="print the registered tasks and methods")
    rp = sub.add_parser("replay", help="re-simulate one evaluation trial of a finished run and plot it")
    rp.add_argument("run", help="a finished run folder (runs/<experiment>/<timestamp>)")
    rp.add_argument("--method", required=True, help="a method the run evaluated, e.g. gipd")
    rp.add_argument("--trial", type=int, required=True, help="trial index in that evaluation (from 0)")
    rp.add_argument("--condition", default="nominal", choices=("nominal", "challenging"))
    rp.add_argument("--no-clip", action="store_true", help="skip the rendered clip (.gif)")
    rp.add_argument("--viewer", action="store_true", help="play the trial in MuJoCo's viewer (needs a display)")
    args = ap.parse_args(argv)
    if args.command == "list":
        print(list_registries())
        return 0
    if not os.path.isfile(os.path.join(args.run, "config.yaml")):
        print(f"python -m cmpjax replay: error: {args.run!r} is not a run folder (no config.yaml)", file=sys.stderr)
        return 2
    from cmpjax.harness.cli import EXPECTED
    try:
        replay = _replay_for(args.run)
        out = replay(args.run, args.method, args.trial, args.condition, clip=not args.no_clip, viewer=args.viewer)
    except EXPECTED as e:
        print(f"python -m cmpjax replay: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
