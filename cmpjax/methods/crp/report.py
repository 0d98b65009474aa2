"""The CRP experiments' report: ``tables.md``, ``metrics.json`` and figures.

Grasping: success and crushing per object and method, and Table 4 (fist closing per KL weight).
Bottle: Table 3 (grasp and hold success per aggregation window M; hold counted among the
grasps, as the paper's), the methods at ``M_default``, Table 5 (grasp success per KL weight), and
a figure of load, motor current, command and grip force over time for one trial per cell.
Every success count carries its 95% Wilson interval.
"""
from __future__ import annotations

import os

import numpy as np

from cmpjax.eval import tables
from cmpjax.harness import results as hresults
from cmpjax.io.runs import atomic_write_json, atomic_write_text, load_npz
from cmpjax.methods import METHODS

sc = tables.success_cell


def _display(name: str) -> str:
    names = {m.name: m.display for m in METHODS}
    return names.get(name, f"CRP, KL {name[len('crp_kl'):]}" if name.startswith("crp_kl") else name)


def _short(cell: str) -> str:
    """A bar's label: ``crp_M3`` -> ``CRP M=3``, ``crp_kl0.0001`` -> ``KL 0.0001``."""
    if cell.startswith("crp_kl"):
        return f"KL {cell[len('crp_kl'):]}"
    if cell.startswith("crp_M"):
        return f"CRP M={cell[len('crp_M'):]}"
    return {"crp": "CRP", "crp_position_only": "Pos. only", "fixed_closure": "Fixed"}.get(cell, cell)


def _kl_table(cfg, ev: dict, train: dict) -> str:
    """Per KL weight: fist closing and grasping (grasp task; Table 4) or bottle grasping (Table 5),
    and the held-out action error with the deployed zero style and with the posterior's style."""
    from cmpjax.methods.crp.pipeline import kl_variants
    rows = []
    for name, kl in kl_variants(cfg).items():
        grasp = ev.get(f"eval_{name}") or ev[f"eval_crp_M{cfg.eval.M_default}" if cfg.task == "bottle" else "eval_crp"]
        row = [f"{kl:g}" + (" (CRP's)" if kl == cfg.train.kl_max else "")]
        if cfg.task == "grasp":
            row.append(sc(ev[f"fist_{name}"]["success"], ev[f"fist_{name}"]["n"]))
        row += [sc(grasp["grasp"] if cfg.task == "bottle" else grasp["success"], grasp["n"]),
                f"{train[name]['val_action_mse']:.4f}", f"{train[name]['val_action_mse_posterior']:.4f}"]
        rows.append(row)
    head = ["lambda_KL^max"] + ([f"Fist closed (flexion within {cfg.eval.fist_tolerance} rad)"] if cfg.task == "grasp" else [])
    return tables.markdown_table(head + ["Grasp success", "Held-out MSE, zero style (deployed)",
                                         "Held-out MSE, posterior style"], rows)


def grasp_tables(cfg, run_dir: str, ev: dict, train: dict) -> str:
    methods = [m for m in cfg.eval.methods if f"eval_{m}" in ev]
    per = {m: load_npz(os.path.join(run_dir, "data", f"eval_{m}.npz")) for m in methods}
    objects = list(dict.fromkeys(per[methods[0]]["objects"])) if methods else []
    rows = []
    for o in objects:
        row = [o]
        for m in methods:
            sel = per[m]["objects"] == o
            row += [sc(int(per[m]["success"][sel].sum()), int(sel.sum())), sc(int(per[m]["crushed"][sel].sum()), int(sel.sum()))]
        rows.append(row)
    rows.append(["**all**"] + [c for m in methods for c in (sc(ev[f"eval_{m}"]["success"], ev[f"eval_{m}"]["n"]),
                                                            sc(int(per[m]["crushed"].sum()), ev[f"eval_{m}"]["n"]))])
    head = ["Object"] + [c for m in methods for c in (f"{_display(m)}: success", f"{_display(m)}: crushed")]
    out = ["### Teleoperated grasping (success: lifted 3 cm and never crushed)\n\n" + tables.markdown_table(head, rows)]
    out.append("### Table 4: free-space fist closing (and grasping) per KL weight\n\n" + _kl_table(cfg, ev, train))
    return "\n\n".join(out)


def bottle_tables(cfg, ev: dict, train: dict) -> str:
    rows = []
    for M in cfg.eval.M:
        r = ev.get(f"eval_crp_M{M}")
        if r is not None:
            rows.append([str(M) + (" (CRP's)" if M == cfg.eval.M_default else ""), sc(r["grasp"], r["n"]), sc(r["success"], r["grasp"])])
    out = ["### Table 3: execution aggregation (CRP, rising load 0 -> 250 g)\n\n"
           + tables.markdown_table(["Aggregated frames M", "Grasp success", "Hold success (of the grasps)"], rows)]
    rows = []
    for m in cfg.eval.methods:
        stage = f"eval_crp_M{cfg.eval.M_default}" if m == "crp" else f"eval_{m}"
        r = ev[stage]
        rows.append([_display(m), sc(r["grasp"], r["n"]), sc(r["success"], r["grasp"]), sc(r["success"], r["n"]),
                     ", ".join(f"{k} {v}" for k, v in sorted(r["reasons"].items()))])
    out.append(f"### Methods (M = {cfg.eval.M_default})\n\n" + tables.markdown_table(
        ["Method", "Grasp", "Hold (of the grasps)", "Grasp and hold", "Outcomes"], rows))
    out.append("### Table 5: bottle grasping per KL weight\n\n" + _kl_table(cfg, ev, train))
    return "\n\n".join(out)


def time_series_figure(run_dir: str, stages: list[str], path: str, title: str, obj: str | None = None) -> None:
    """Load, hand current, flexion command and grip force over time: the first trial of each stage
    (the first with object ``obj`` when given)."""
    import matplotlib.pyplot as plt
    from cmpjax.eval.plots import save_png
    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    for s in stages:
        d = load_npz(os.path.join(run_dir, "data", f"{s}.npz"))
        i = int(np.flatnonzero(d["objects"] == obj)[0]) if obj is not None else 0
        t = d["log_t"]
        axes[0].plot(t, 1e3 * d["log_mass"][i], label=s)
        axes[1].plot(t, np.abs(d["log_current"][i]).sum(axis=-1))
        n_arm = d["log_ctrl"].shape[-1] - 16
        axes[2].plot(t, d["log_ctrl"][i, :, n_arm + 1::4].mean(axis=-1))
        axes[3].plot(t, d["log_pad_force"][i].max(axis=-1))
    axes[3].plot(t, d["log_crush"][i], "k--", lw=0.8, label="crush force")
    for ax, lab in zip(axes, ("object mass [g]", "sum |I| [A]", "mean MCP command [rad]", "grip (pad) force [N]")):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[3].legend(fontsize=7)
    axes[3].set_xlabel("time [s]")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_png(fig, path)


def render_report(run_dir: str, cfg, results: dict) -> str:
    """Write ``tables.md``, ``metrics.json`` and the figures; returns the Markdown."""
    ev = results["eval"]
    d = results["demos"]
    what = "teleoperated grasping" if cfg.task == "grasp" else "dynamic bottle holding under a rising load"
    parts = [f"# CRP, {what}\n",
             f"_cmpjax simulation: LEAP-like 16-DoF hand on a lifting wrist, C MuJoCo, seed {cfg.seed}; "
             f"{d['kept']}/{d['demos']} teleoperated demonstrations kept ({d['length_s']:.0f} s at {d['rate_hz']:.0f} Hz), "
             f"80/20 split; model H={cfg.model.H}, K={cfg.model.K}, width {cfg.model.d_model}, {cfg.train.epochs} epochs; "
             f"the same evaluation worlds for every method; successes with 95% Wilson intervals._\n"]
    tr = results["train"]
    parts.append(grasp_tables(cfg, run_dir, ev, tr) if cfg.task == "grasp" else bottle_tables(cfg, ev, tr))
    rows = [[n, r["train_samples"], f"{r['val_action_mse']:.4f}", f"{r['val_action_mse_posterior']:.4f}", f"{r['wall_s']:.0f}"]
            for n, r in tr.items()]
    parts.append("### Trainings\n\nHeld-out action MSE in normalised units, with the zero style the policy deploys (CRP "
                 "Sec. A.3) and with the action encoder's posterior mean (which sees the future chunk): a gap says the "
                 "decoder relies on a style the deployed policy never has.\n\n"
                 + tables.markdown_table(["Training", "Samples", "Held-out MSE, zero style", "Held-out MSE, posterior style",
                                          "Wall [s]"], rows))
    rows = [[s, r["n"], f"{r['trials_per_s']:.2f}"] for s, r in ev.items()]
    parts.append("### Speed\n\n" + tables.markdown_table(["Evaluation", "Trials", "Trials/s"], rows))
    md = "\n\n".join(parts) + "\n"
    atomic_write_text(os.path.join(run_dir, "tables.md"), md)
    atomic_write_json(os.path.join(run_dir, "metrics.json"), results)
    if cfg.eval.plot:
        cells = {}
        for s, r in ev.items():
            if s.startswith("eval_"):
                cells.setdefault("evaluation", {})[s[len("eval_"):]] = hresults.summary(
                    np.arange(r["n"]) < r["success"], sum(([k] * v for k, v in r["reasons"].items()), []))
        if cells:
            hresults.comparison_figure(cells, os.path.join(run_dir, "outcomes.png"), f"CRP, {what}",
                                       names={k: _short(k) for k in cells["evaluation"]})
        if cfg.task == "bottle":
            time_series_figure(run_dir, [s for s in ev if s.startswith("eval_")][:6], os.path.join(run_dir, "time_series.png"),
                               "Bottle holding, first trial of each evaluation: load, current, command, grip")
        else:
            time_series_figure(run_dir, [f"eval_{m}" for m in cfg.eval.methods], os.path.join(run_dir, "time_series.png"),
                               "Grasping a grape, first such trial of each method: current, command, grip", obj="grape")
    return md
