"""The energy-tank fixed-pose experiment's report: tables.md, metrics.json and a Fig. 3-like plot."""
from __future__ import annotations

import os

import numpy as np

from cmpjax.eval import tables
from cmpjax.io.runs import atomic_write_json, atomic_write_text, load_npz
from cmpjax.methods import METHODS

AXES = ("x", "y", "z", "rx", "ry", "rz")


def render_report(run_dir: str, cfg, info: dict, results: dict) -> str:
    """Write ``tables.md``, ``metrics.json`` and ``fig3_<direction>.png``; returns the Markdown."""
    names = {m.name: m.display for m in METHODS}
    ci = tables.mean_ci_cell
    parts = ["# Energy tanks, fixed pose: intention detection\n",
             f"_cmpjax simulation, FR3 holding its pose, backend {info['backend']} on {info['device']}, seed "
             f"{cfg.seed}; {cfg.eval.operators} simulated operators per direction (forces {cfg.operator.force[0]:g}-"
             f"{cfg.operator.force[1]:g} N on links {', '.join(map(str, cfg.operator.links))}), the same for every "
             f"method; success counts with 95% Wilson intervals, means with 95% t-intervals. Force threshold "
             f"F_th [N, Nm], tuned on {cfg.eval.validation_operators} other operators per direction: "
             f"{', '.join(f'{a} {f:.1f}' for a, f in zip(AXES, results['threshold']['F_th']))}._\n"]
    for d in cfg.eval.directions:
        rows = []
        for m, r in results["eval"].items():
            c = r["directions"][d]
            rows.append([names[m], tables.success_cell(c["detected"], c["n"]), ci(c["latency_s"]),
                         tables.success_cell(c["false_alarm"], c["n"]), ci(c["kept_mm"], fmt="{:.1f}"),
                         tables.success_cell(c["regained"], c["softened"]), ci(c["regain_s"], fmt="{:.2f}")])
        meant = next(iter(results["eval"].values()))["directions"][d]["meant_mm"]
        parts.append(f"### Correction along {d} (meant: {ci(meant, fmt='{:.1f}')} mm)\n\n" + tables.markdown_table(
            ["Method", "Detected", "Latency [s]", "False alarm (other DoF)", "Kept correction [mm]",
             f"Regained stiffness (of softened, {cfg.episode_s:g} s)", "Regain time [s]"], rows) + "\n")
    speed = ", ".join(f"{names[m]} {r['trials_per_s']:.1f}" for m, r in results["eval"].items())
    parts.append(f"Closed-loop trials/s: {speed}.\n")
    md = "\n".join(parts)
    atomic_write_text(os.path.join(run_dir, "tables.md"), md)
    atomic_write_json(os.path.join(run_dir, "metrics.json"), {**info, **results})
    if cfg.eval.plot:
        for i, d in enumerate(cfg.eval.directions):
            trial_figure(run_dir, cfg, i * cfg.eval.operators, os.path.join(run_dir, f"fig3_{d}.png"), names)
    return md


def trial_figure(run_dir: str, cfg, trial: int, path: str, names: dict) -> None:
    """Energy tanks Fig. 3 for one operator: the push on the meant DoF and the sensed force, each
    method's tank energy (tanks only) and stiffness of that DoF, and its detections, over time."""
    import matplotlib.pyplot as plt
    from cmpjax.eval.plots import save_png
    fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for j, m in enumerate(cfg.eval.methods):
        d = load_npz(os.path.join(run_dir, "data", f"eval_{m}.npz"))
        a = int(d["axis"][trial])
        t = np.arange(d["K"].shape[1]) * float(d["log_dt"])
        if j == 0:
            ax[0].plot(t, d["push"][trial, :, a], "k-", lw=1.2, label="operator's push")
            ax[0].fill_between(t, 0, 1, where=d["intent"][trial, :, a], transform=ax[0].get_xaxis_transform(),
                               color="0.85", label="meant")
        ax[0].plot(t, d["wrench"][trial, :, a], lw=0.8, label=f"sensed ({names[m]})")
        if "tank" in m:
            ax[1].plot(t, d["E"][trial, :, a], lw=1, label=names[m])
        ax[2].plot(t, d["K"][trial, :, a], lw=1, label=names[m])
        fired = d["trigger"][trial, :, a]
        ax[2].plot(t[fired], np.full(fired.sum(), -30.0 - 30 * j), "|", ms=6)
    ax[1].axhline(cfg.tank.E_star, color="0.6", ls=":", lw=1)
    ax[0].set_ylabel(f"F_{AXES[a]} [N]")
    ax[1].set_ylabel("tank energy [J]")
    ax[2].set_ylabel(f"K_{AXES[a]} [N/m] (ticks: detections)")
    ax[2].set_xlabel("t [s]")
    for x in ax:
        x.grid(alpha=0.3)
        x.legend(fontsize=7)
    fig.suptitle(f"Fixed pose, operator {trial}: force {float(d['force_n'][trial]):.0f} N on link {int(d['link'][trial])}",
                 fontsize=9)
    fig.tight_layout()
    save_png(fig, path)
