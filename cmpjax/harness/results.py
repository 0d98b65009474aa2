"""The results writer every paper's experiment uses: success tables with 95% Wilson intervals,
per-trial failure reasons, ``metrics.json`` and a comparison figure, all written atomically.

An experiment's evaluation is a mapping ``outcomes[condition][method] = Outcomes`` (success and
failure reason per trial). :func:`success_markdown` renders the paper-style table (k/n [lo, hi]),
:func:`reasons_markdown` the failure reasons, :func:`comparison_figure` the success rates with
their intervals beside the stacked failure reasons.
"""
from __future__ import annotations

from collections import Counter
from typing import Mapping, Sequence

import numpy as np

from cmpjax.eval import tables
from cmpjax.eval.metrics import wilson_interval


# Failure reasons' colours in the stacked outcome bars (green is kept for success).
FAILURE_COLOURS = ["tab:orange", "tab:red", "tab:purple", "tab:brown", "tab:gray", "tab:pink", "tab:olive",
                   "tab:cyan", "tab:blue"]


def count(items: Sequence[str]) -> dict[str, int]:
    """``{reason: number of trials}`` in first-seen order."""
    return dict(Counter(items))


def mean_ci(v) -> dict:
    """Mean of per-trial values and its 95% t-interval (Student t, ``n - 1`` degrees of freedom):
    ``{"mean", "lo", "hi", "n"}``; NaN bounds for fewer than 2 values, NaN values dropped."""
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    n = v.size
    if n < 2:
        return {"mean": float(v.mean()) if n else float("nan"), "lo": float("nan"), "hi": float("nan"), "n": n}
    from scipy import stats
    h = float(stats.t.ppf(0.975, n - 1) * v.std(ddof=1) / np.sqrt(n))
    return {"mean": float(v.mean()), "lo": float(v.mean() - h), "hi": float(v.mean() + h), "n": n}


def summary(success: Sequence[bool], reasons: Sequence[str]) -> dict:
    """One method x condition cell: ``{"success": k, "n": n, "reasons": {reason: count}}``."""
    success = np.asarray(success, bool)
    if len(reasons) != len(success):
        raise ValueError(f"{len(success)} trial outcomes but {len(reasons)} failure reasons")
    return {"success": int(success.sum()), "n": int(success.size), "reasons": count(list(reasons))}


def success_markdown(title: str, cells: Mapping[str, Mapping[str, dict]], caption: str,
                     names: Mapping[str, str] | None = None) -> str:
    """Table with one row per method and one column per condition; ``cells[condition][method]``
    holds :func:`summary` dicts. ``names`` maps method keys to display names."""
    names = names or {}
    conds = list(cells)
    methods = list(dict.fromkeys(m for c in conds for m in cells[c]))
    res = {names.get(m, m): {c: (cells[c][m]["success"], cells[c][m]["n"]) for c in conds if m in cells[c]}
           for m in methods}
    return tables.success_table(title, res, conds, caption)


def reasons_markdown(cells: Mapping[str, Mapping[str, dict]], names: Mapping[str, str] | None = None) -> str:
    """Per method and condition, the count of every trial outcome (``success`` or the failure reason)."""
    names = names or {}
    rows = [[names.get(m, m), c, ", ".join(f"{k}: {v}" for k, v in sorted(r["reasons"].items()))]
            for c in cells for m, r in cells[c].items()]
    return tables.markdown_table(["Method", "Condition", "Outcomes"], rows)


def comparison_figure(cells: Mapping[str, Mapping[str, dict]], path: str, title: str,
                      names: Mapping[str, str] | None = None) -> None:
    """Left: success rate per method and condition with 95% Wilson intervals. Right: the trial
    outcomes of each method and condition stacked (fraction of trials per reason). PNG at ``path``."""
    import matplotlib.pyplot as plt
    from cmpjax.eval.plots import save_png

    names = names or {}
    conds = list(cells)
    methods = list(dict.fromkeys(m for c in conds for m in cells[c]))
    n_bars = sum(len(cells[c]) for c in conds)
    many = n_bars > 12                  # then one rotated line per bar, and a wider right panel
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10 + (0.22 * n_bars if many else 0), 3.8 + (1.6 if many else 0)),
                                  gridspec_kw={"width_ratios": [1, 1 + (0.05 * n_bars if many else 0)]})
    w = 0.8 / max(1, len(conds))
    for j, c in enumerate(conds):
        ms = [m for m in methods if m in cells[c]]
        x = np.array([methods.index(m) for m in ms]) + (j - (len(conds) - 1) / 2) * w
        k = np.array([cells[c][m]["success"] for m in ms])
        n = np.array([max(1, cells[c][m]["n"]) for m in ms])
        ci = np.array([wilson_interval(int(a), int(b)) for a, b in zip(k, n)], float)
        rate = k / n
        ax.bar(x, rate, w, label=c, alpha=0.8)
        ax.errorbar(x, rate, yerr=[rate - ci[:, 0], ci[:, 1] - rate], fmt="none", ecolor="k", capsize=3)
    ax.set_xticks(range(len(methods)), [names.get(m, m) for m in methods], rotation=30 if many else 0,
                  ha="right" if many else "center", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% Wilson interval)")
    ax.legend(title="condition", fontsize=7 if many else None)
    ax.grid(axis="y", alpha=0.3)
    reasons = sorted({r for c in conds for m in cells[c] for r in cells[c][m]["reasons"]},
                     key=lambda r: (r != "success", r))
    sep = " | " if many else "\n"
    labels = [f"{names.get(m, m)}{sep}{c}" for c in conds for m in methods if m in cells[c]]
    bottom = np.zeros(len(labels))
    failures = iter(FAILURE_COLOURS * (1 + len(reasons) // len(FAILURE_COLOURS)))
    for r in reasons:
        frac = np.array([cells[c][m]["reasons"].get(r, 0) / max(1, cells[c][m]["n"])
                         for c in conds for m in methods if m in cells[c]])
        ax2.bar(range(len(labels)), frac, 0.7, bottom=bottom, label=r,
                color="tab:green" if r == "success" else next(failures))
        bottom += frac
    ax2.set_xticks(range(len(labels)), labels, fontsize=7 if many else 8, rotation=90 if many else 0)
    ax2.set_ylabel("fraction of trials")
    ax2.set_ylim(0, 1.05)
    ax2.legend(title="outcome", fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    import textwrap
    fig.suptitle(textwrap.fill(title, 110), fontsize=9)
    fig.tight_layout()
    save_png(fig, path)
