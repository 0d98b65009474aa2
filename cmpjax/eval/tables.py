"""Paper-style Markdown tables.

Success cells are written ``k/n [lo, hi]`` with the 95% Wilson interval of
:func:`cmpjax.eval.metrics.wilson_interval`; every table carries a caption line naming the
backend, device, trial counts and seeds, so a table copied out of its run folder still says
where it came from.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from cmpjax.eval.metrics import wilson_interval


def success_cell(k: int, n: int) -> str:
    """``"k/n [lo, hi]"`` with the 95% Wilson interval, or ``"-"`` when ``n == 0``."""
    if n == 0:
        return "-"
    lo, hi = (float(v) for v in wilson_interval(k, n))
    return f"{int(k)}/{int(n)} [{lo:.2f}, {hi:.2f}]"


def mean_ci_cell(c: dict, scale: float = 1.0, fmt: str = "{:.3f}") -> str:
    """``"mean [lo, hi]"`` of a ``harness.results.mean_ci`` dict (times ``scale``), or the mean alone
    for fewer than 2 values."""
    if c["n"] < 2:
        return fmt.format(scale * c["mean"])
    return f"{fmt.format(scale * c['mean'])} [{fmt.format(scale * c['lo'])}, {fmt.format(scale * c['hi'])}]"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A GitHub Markdown table; cells are ``str()``-ed, floats to 3 decimals."""
    def fmt(x):
        if isinstance(x, (float, np.floating)):
            return f"{float(x):.3f}"
        return str(x)

    lines = ["| " + " | ".join(map(str, header)) + " |",
             "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def success_table(title: str, results: Mapping[str, Mapping[str, tuple[int, int]]],
                  columns: Sequence[str], caption: str) -> str:
    """Rows = methods, columns = tasks/conditions; ``results[method][column] = (k, n)``."""
    rows = [[m] + [success_cell(*results[m][c]) if c in results[m] else "-" for c in columns]
            for m in results]
    return f"### {title}\n\n{markdown_table(['Method', *columns], rows)}\n\n_{caption}_\n"
