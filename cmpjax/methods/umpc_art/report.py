"""The uMPC-ART experiment's report: ``tables.md`` (Tables 1-3 of the paper: success per part with
95% Wilson intervals, completion time of the successes, retrievals, the success per task family
and overall),
``metrics.json`` and figures: ``outcomes.png`` (success and failure reasons per part), ``fig7.png``
(contact forces per task family and method, the paper's Fig. 7) and ``fig8_<part>.png`` (distance to the assembled
pose over time, Fig. 8)."""
from __future__ import annotations

import os

import numpy as np

from cmpjax.eval import tables
from cmpjax.harness import results as hresults
from cmpjax.io.runs import atomic_write_json, atomic_write_text, load_npz
from cmpjax.methods import METHODS


def training_line(train_part: str, r: dict) -> str:
    """One training's summary: the classifier the grid search chose and the GMM."""
    ch, unc = r["classifier"]["chosen"], r["uncertainty"]
    return (f"- **{train_part}** (demonstration {'succeeded' if r['demo']['success'] else 'FAILED'}): classifier "
            f"(grid of {r['classifier']['grid_points']}) window {ch['window']}, overlap {ch['overlap']}, pool {ch['pool']}, "
            f"rho_lb {ch['rho_lb']}, rho_ub {ch['rho_ub']}: held-out aligned streams recognised "
            f"{ch['aligned_recognised']:.2f}, jammed rejected {ch['jammed_rejected']:.2f} ({ch['nodes']} nodes); "
            f"GMM K = {unc['k']}, covariance floor {unc['reg']:g}: S < 1/2 in {unc['nominal_certain']:.2f} of the "
            f"closed-loop validation worlds' alignment ticks, S > 1/2 in {unc['jammed_uncertain']:.2f} of the "
            f"jammed runs' contact; median S on the insertions {unc['S_insertion']:.3f}.")


def contact_force_per_trial(trials: list[dict], method: str) -> np.ndarray:
    """The mean contact force while in contact (> 0.5 N) [N] of each trial of ``method`` in the
    saved ``eval_<part>.npz`` contents ``trials`` that touched at all."""
    f = np.concatenate([d["force"][d["method"] == method] for d in trials])
    touching = f > 0.5
    return (np.where(touching, f, 0.0).sum(1) / np.maximum(touching.sum(1), 1))[touching.any(1)]


def pooled_forces(trials: list[dict], methods) -> dict:
    """Per method, over the trials of every part (the paper's Fig. 7 inset): the mean contact force
    and the peak force [N], each as ``hresults.mean_ci``."""
    return {m: {"contact": hresults.mean_ci(contact_force_per_trial(trials, m)),
                "peak": hresults.mean_ci(np.concatenate([d["peak"][d["method"] == m] for d in trials]))}
            for m in methods}


def render_report(run_dir: str, cfg, info: dict, results: dict) -> str:
    """Write ``tables.md``, ``metrics.json`` and the figures; returns the Markdown."""
    from cmpjax.sim.tasks import get_task
    names = {m.name: m.display for m in METHODS}
    ci, sc = tables.mean_ci_cell, tables.success_cell
    ev, methods = results["eval"], list(cfg.eval.methods)
    parts = ["# uMPC-ART: assembly under goal uncertainty\n",
             f"_cmpjax simulation, FR3 with a compliant grasp, backend {info['backend']} on {info['device']}, seed "
             f"{cfg.seed}. One demonstration and {cfg.assist.worlds} assistive runs per kind on each family's training "
             f"part; {cfg.eval.trials} trials per part and method in the {cfg.eval.condition} condition, the same worlds "
             f"for every method; successes with 95% Wilson intervals, means with 95% t-intervals._\n",
             "Trainings:\n\n" + "\n".join(training_line(t, r) for t, r in results["training"].items()) + "\n"]
    header = ["Method", *ev]
    parts.append("### Table 1: success per part\n\n" + tables.markdown_table(
        header, [[names[m], *(sc(ev[p]["cells"][m]["success"], ev[p]["cells"][m]["n"]) for p in ev)] for m in methods]) + "\n")
    parts.append("### Table 2: completion time of the successes [s]\n\n" + tables.markdown_table(
        header, [[names[m], *(ci(ev[p]["cells"][m]["completion_s"], fmt="{:.2f}") if ev[p]["cells"][m]["success"] else "-"
                              for p in ev)] for m in methods]) + "\n")
    family = {p: get_task(p).family for p in ev}
    groups = {f: [p for p in ev if family[p] == f] for f in dict.fromkeys(family.values())}
    count = lambda m, ps: (sum(ev[p]["cells"][m]["success"] for p in ps), sum(ev[p]["cells"][m]["n"] for p in ps))  # noqa: E731
    sub = [f"{f} ({len(ps)} parts)" for f, ps in groups.items()] if len(groups) > 1 else []
    trials = {p: load_npz(os.path.join(run_dir, "data", f"eval_{p}.npz")) for p in ev}
    force = pooled_forces(list(trials.values()), methods)
    parts.append("### Table 3: overall\n\n" + tables.markdown_table(
        ["Method", *sub, "Overall", "Retrievals per trial", "Mean contact force [N]", "Peak force [N]"],
        [[names[m], *(sc(*count(m, ps)) for ps in groups.values() if sub), sc(*count(m, list(ev))),
          f"{np.mean([ev[p]['cells'][m]['retrievals'] for p in ev]):.2f}",
          ci(force[m]["contact"], fmt="{:.1f}"), ci(force[m]["peak"], fmt="{:.1f}")] for m in methods]) + "\n")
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
        fig7({f: [trials[p] for p in ps] for f, ps in groups.items()}, groups, methods, names,
             os.path.join(run_dir, "fig7.png"))
        for p in ev:
            fig8(run_dir, p, methods, names, os.path.join(run_dir, f"fig8_{p}.png"))
    return md


def fig7(trials: dict, groups: dict, methods, names: dict, path: str) -> None:
    """Fig. 7: per task family (``groups``: family -> parts; ``trials``: family -> those parts'
    saved trials) and method, the distribution over trials of the mean contact force in contact."""
    import matplotlib.pyplot as plt
    from cmpjax.eval.plots import save_png
    fig, ax = plt.subplots(1, len(groups), figsize=(4.5 * len(groups), 3.6), squeeze=False)
    for a, (family, ps) in zip(ax[0], groups.items()):
        a.boxplot([contact_force_per_trial(trials[family], m) for m in methods], showfliers=False)
        a.set_xticks(range(1, len(methods) + 1), [names[m] for m in methods], rotation=30, fontsize=8)
        a.set_ylabel("mean contact force [N]")
        a.set_title(f"{family}: {', '.join(ps)}", fontsize=8)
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
