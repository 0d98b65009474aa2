"""``python -m cmpjax list``: the registered tasks and methods, and the experiments that run them."""
from __future__ import annotations

import sys


def list_registries() -> str:
    from cmpjax.methods import METHODS
    from cmpjax.sim.tasks import TASKS
    w = max(len(n) for n in (*TASKS.names(), *METHODS.names()))
    lines = ["tasks (cmpjax.sim.tasks.TASKS):"]
    for t in TASKS:
        lines.append(f"  {t.name:<{w}}  [{t.paper}] {t.description}; conditions {', '.join(t.conditions)}; "
                     f"run: python experiments/{t.paper}_{t.name}.py")
    lines.append("methods (cmpjax.methods.METHODS):")
    for m in METHODS:
        lines.append(f"  {m.name:<{w}}  [{m.paper} {m.role}] {m.display}: {m.description}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if argv[:1] == ["list"]:
        print(list_registries())
        return 0
    print("usage: python -m cmpjax list      # registered tasks and methods", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
