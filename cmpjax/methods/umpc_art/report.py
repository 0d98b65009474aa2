"""The uMPC-ART experiment's report: ``tables.md`` (Tables 1-3 of the paper: success per part with
95% Wilson intervals, completion time of the successes, retrievals, the overall success),
``metrics.json`` and figures: ``outcomes.png`` (success and failure reasons per part), ``fig7.png``
(contact forces per method, the paper's Fig. 7) and ``fig8_<part>.png`` (distance to the assembled
pose over time, Fig. 8)."""
from __future__ import annotations

import os

import numpy as np

from cmpjax.eval import tables
from cmpjax.harness import results as hresults
from cmpjax.io.runs import atomic_write_json, atomic_write_text, load_npz
from cmpjax.methods import METHODS


def render_report(run_dir: str, cfg, info: dict, results: dict) -> str:
    """Write ``tables.md``, ``metrics.json`` and the figures; returns the Markdown."""
    names = {m.name: m.display for m in METHODS}
    ci, sc = tables.mean_ci_cell, tables.success_cell
    ev, methods = results["eval"], list(cfg.eval.methods)
    clf, unc = results["classifier"], results["uncertainty"]
    ch = clf["chosen"]
    parts = ["# uMPC-ART: assembly under goal uncertainty\n",
             f"_cmpjax simulation, FR3 with a compliant grasp, backend {info['backend']} on {info['device']}, seed "
             f"{cfg.seed}. Trained on {cfg.train_part} (one demonstration, {cfg.assist.worlds} assistive runs per kind); "
             f"{cfg.eval.trials} trials per part and method in the {cfg.eval.condition} condition, the same worlds for every "
             f"method; successes with 95% Wilson intervals, means with 95% t-intervals._\n",
             f"Classifier (grid search over {clf['grid_points']} points): window {ch['window']}, overlap {ch['overlap']}, "
             f"pool {ch['pool']}, rho_lb {ch['rho_lb']}, rho_ub {ch['rho_ub']}: held-out aligned streams recognised "
             f"{ch['aligned_recognised']:.2f}, jammed rejected {ch['jammed_rejected']:.2f} ({ch['nodes']} nodes). "
             f"GMM: K = {unc['k']}, covariance floor {unc['reg']:g} (of {', '.join(f'{r:g}' for r in cfg.gmm.regs)}): "
             f"S < 1/2 in {unc['nominal_certain']:.2f} of the closed-loop validation worlds' alignment ticks, "
             f"S > 1/2 in {unc['jammed_uncertain']:.2f} of the jammed runs' contact; median S on the "
             f"insertions {unc['S_insertion']:.3f}.\n"]
    header = ["Method", *ev]
    parts.append("### Table 1: success per part\n\n" + tables.markdown_table(
        header, [[names[m], *(sc(ev[p]["cells"][m]["success"], ev[p]["cells"][m]["n"]) for p in ev)] for m in methods]) + "\n")
    parts.append("### Table 2: completion time of the successes [s]\n\n" + tables.markdown_table(
        header, [[names[m], *(ci(ev[p]["cells"][m]["completion_s"], fmt="{:.2f}") if ev[p]["cells"][m]["success"] else "-"
                              for p in ev)] for m in methods]) + "\n")
    total = {m: (sum(ev[p]["cells"][m]["success"] for p in ev), sum(ev[p]["cells"][m]["n"] for p in ev)) for m in methods}
    parts.append("### Table 3: overall\n\n" + tables.markdown_table(
        ["Method", "Success", "Retrievals per trial", "Mean contact force [N]", "Peak force [N]"],
        [[names[m], sc(*total[m]), f"{np.mean([ev[p]['cells'][m]['retrievals'] for p in ev]):.2f}",
          " / ".join(ci(ev[p]["cells"][m]["contact_force_n"], fmt="{:.1f}") for p in ev),
          " / ".join(ci(ev[p]["cells"][m]["peak_force_n"], fmt="{:.1f}") for p in ev)] for m in methods]) + "\n")
    cells = {p: ev[p]["cells"] for p in ev}
    parts.append("### Outcomes\n\n" + hresults.reasons_markdown(cells, names) + "\n")
    speed = ", ".join(f"{p} {ev[p]['trials_per_s']:.3f}" for p in ev)
    parts.append(f"Closed-loop trials/s (all methods in one batch per part): {speed}.\n")
    md = "\n".join(parts)
    atomic_write_text(os.path.join(run_dir, "tables.md"), md)
    atomic_write_json(os.path.join(run_dir, "metrics.json"), {**info, **results})
    if cfg.eval.plot:
        hresults.comparison_figure(cells, os.path.join(run_dir, "outcomes.png"),
                                   f"uMPC-ART assembly ({cfg.eval.condition}): success per part", names)
        fig7(run_dir, list(ev), methods, names, os.path.join(run_dir, "fig7.png"))
        for p in ev:
            fig8(run_dir, p, methods, names, os.path.join(run_dir, f"fig8_{p}.png"))
    return md


def fig7(run_dir: str, part_names, methods, names: dict, path: str) -> None:
    """Fig. 7: per method the distribution over trials of the mean contact force while in contact."""
    import matplotlib.pyplot as plt
    from cmpjax.eval.plots import save_png
    fig, ax = plt.subplots(1, len(part_names), figsize=(4.5 * len(part_names), 3.6), squeeze=False)
    for a, p in zip(ax[0], part_names):
        d = load_npz(os.path.join(run_dir, "data", f"eval_{p}.npz"))
        f = np.where(d["force"] > 0.5, d["force"], np.nan)
        vals = [np.nan_to_num(np.nanmean(f[d["method"] == m], axis=1)) for m in methods]
        a.boxplot(vals, showfliers=False)
        a.set_xticks(range(1, len(methods) + 1), [names[m] for m in methods], rotation=30, fontsize=8)
        a.set_ylabel("mean contact force [N]")
        a.set_title(p, fontsize=9)
        a.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    save_png(fig, path)


def fig8(run_dir: str, part: str, methods, names: dict, path: str) -> None:
    """Fig. 8: distance of the TCP to the assembled pose over time, median and quartiles per method."""
    import matplotlib.pyplot as plt
    from cmpjax.eval.plots import save_png
    d = load_npz(os.path.join(run_dir, "data", f"eval_{part}.npz"))
    t = np.arange(d["goal_dist"].shape[1]) * float(d["log_dt"])
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    for m in methods:
        g = 1e3 * d["goal_dist"][d["method"] == m]
        q1, med, q3 = np.percentile(g, [25, 50, 75], axis=0)
        ax.plot(t, med, lw=1.2, label=names[m])
        ax.fill_between(t, q1, q3, alpha=0.15)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance to the assembled pose [mm]")
    ax.set_title(f"{part}: median and quartiles over trials", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_png(fig, path)
