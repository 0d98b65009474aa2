"""The bearing-ring experiment's report: tables.md, metrics.json and figures like the paper's
Fig. 5 (the learned and the corrected path with its via-points, the tanks, P_d and the sensed
forces of one trial) and Fig. 6 (z stiffness and tank energy, uncertainty-aware against fixed P_d)."""
from __future__ import annotations

import os

import numpy as np

from cmpjax.eval import tables
from cmpjax.io.runs import atomic_write_json, atomic_write_text, load_npz
from cmpjax.methods import METHODS

AXES = ("x", "y", "z", "rx", "ry", "rz")


def render_report(run_dir: str, cfg, info: dict, results: dict) -> str:
    """Write ``tables.md``, ``metrics.json``, ``fig5_<method>.png`` and ``fig6.png``; returns the Markdown."""
    names = {m.name: m.display for m in METHODS}
    ci, sc = tables.mean_ci_cell, tables.success_cell
    ev = results["eval"]
    F_th = results["threshold"]["F_th"]
    parts = ["# Energy tanks, bearing-ring insertion: corrections by a simulated operator\n",
             f"_cmpjax simulation, FR3, backend {info['backend']} on {info['device']}, seed {cfg.seed}; "
             f"{cfg.skill.demos} demonstrations in the original world; {cfg.eval.operators} operators in the changed "
             f"world (obstacle added, station moved 3-5 cm), the same for every method; successes with 95% Wilson "
             f"intervals, means with 95% t-intervals. Threshold F_th [N, Nm] (tuned on {cfg.eval.validation_operators} "
             f"validation operators): {', '.join(f'{a} {f:.1f}' for a, f in zip(AXES, F_th))}._\n"]
    rows = [[names[m], sc(r["success"], r["n"]), sc(r["replay_success"], r["n"]),
             ", ".join(f"{k} {v}" for k, v in r["replay_outcomes"].items()),
             sc(r["stiff_at_pick"], r["n"]), ci(r["regain_s"], fmt="{:.2f}")] for m, r in ev.items()]
    parts.append("### Task success\n\n" + tables.markdown_table(
        ["Method", "Corrected run", "Replay of the corrected skill", "Replay outcomes",
         "z stiff at the grasp (>= 90% K_P)", "z stiffness back after the obstacle push [s]"], rows) + "\n")
    rows = [[names[m], sc(r["detected_z"], r["n"]), ci(r["latency_z"], fmt="{:.2f}"), sc(r["detected_x"], r["n"]),
             ci(r["latency_x"], fmt="{:.2f}"), sc(r["false_contact"], r["n"]), sc(r["false_any"], r["n"]),
             ci(r["dev_pos_mm"], fmt="{:.1f}"), ci(r["dev_rot_deg"], fmt="{:.2f}")] for m, r in ev.items()]
    parts.append("### Intention detection\n\n" + tables.markdown_table(
        ["Method", "Obstacle push (z) detected", "Latency [s]", "Station push (x) detected", "Latency [s]",
         "False detection during task contact", "False detection anywhere", "Change of y [mm]",
         "Change of the rotations [deg]"], rows) + "\n")
    speed = ", ".join(f"{names[m]} {r['trials_per_s']:.2f}" for m, r in ev.items())
    parts.append(f"Closed-loop trials/s (corrected runs and replays): {speed}.\n")
    md = "\n".join(parts)
    atomic_write_text(os.path.join(run_dir, "tables.md"), md)
    atomic_write_json(os.path.join(run_dir, "metrics.json"), {**info, **results})
    if cfg.eval.plot:
        for m in ev:
            fig5(run_dir, cfg, m, 0, os.path.join(run_dir, f"fig5_{m}.png"), names)
        if "tank_kmp" in ev and "tank_fixed_pd" in ev:
            fig6(run_dir, 0, os.path.join(run_dir, "fig6.png"))
    return md


def fig5(run_dir: str, cfg, method: str, trial: int, path: str, names: dict) -> None:
    """Fig. 5 for one trial: per position DoF the learned mean, the corrected skill with its
    via-points and the replay's path; the tanks' h and E; P_d; the sensed force and the push's intent."""
    import matplotlib.pyplot as plt
    from cmpjax.eval.plots import save_png
    d = load_npz(os.path.join(run_dir, "data", f"eval_{method}.npz"))
    sk = load_npz(os.path.join(run_dir, "data", "skill.npz"))
    t, grid = d["t"], sk["s"] * float(sk["duration"])
    fig, ax = plt.subplots(3, 4, figsize=(14, 8), sharex=True)
    for r, a in enumerate((0, 1, 2)):
        x = ax[r, 0]
        x.plot(grid, sk["mu"][:, a], color="navy", lw=1.2, label="learned")
        x.fill_between(grid, sk["mu"][:, a] - 2 * np.sqrt(sk["var"][:, a]), sk["mu"][:, a] + 2 * np.sqrt(sk["var"][:, a]),
                       color="navy", alpha=0.15)
        x.plot(grid, d["mu"][trial, :, a], color="purple", lw=1.0, label="corrected")
        v = d["via"][trial, :, a]
        x.plot(grid[v], d["mu"][trial, v, a], "r*", ms=5, label="via-points")
        x.plot(t, d["replay_tcp_pos"][trial, :, a], "k:", lw=0.8, label="replay")
        x.set_ylabel(f"{AXES[a]} [m]")
        ax[r, 1].plot(t, d["h"][trial, :, a], label="h")
        ax[r, 1].plot(t, d["E"][trial, :, a], label="E [J]")
        ax[r, 1].axhline(cfg.tank.h_th, color="r", ls="--", lw=0.7)
        ax[r, 2].plot(t, d["P_d"][trial, :, a], color="teal")
        ax[r, 2].set_ylabel("P_d [W]")
        ax[r, 3].plot(t, d["wrench"][trial, :, a], color="brown", lw=0.8, label="sensed F")
        ax[r, 3].fill_between(t, 0, 1, where=d["intent"][trial, :, a], transform=ax[r, 3].get_xaxis_transform(),
                              color="orange", alpha=0.3, label="operator's intent")
        ax[r, 3].set_ylabel("F [N]")
    for x in ax.flat:
        x.grid(alpha=0.3)
    for x in ax[0]:
        x.legend(fontsize=7)
    for x in ax[-1]:
        x.set_xlabel("t [s]")
    fig.suptitle(f"{names[method]}, operator {trial}: corrected run {d['outcome'][trial]}, replay {d['replay_outcome'][trial]}",
                 fontsize=9)
    fig.tight_layout()
    save_png(fig, path)


def fig6(run_dir: str, trial: int, path: str) -> None:
    """Fig. 6: the z stiffness and the z tank's energy and ratio, uncertainty-aware against fixed P_d."""
    import matplotlib.pyplot as plt
    from cmpjax.eval.plots import save_png
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.5))
    for m, color in (("tank_kmp", "red"), ("tank_fixed_pd", "black")):
        d = load_npz(os.path.join(run_dir, "data", f"eval_{m}.npz"))
        ax[0].plot(d["t"], d["K"][trial, :, 2], color=color, label=f"{m} ({d['outcome'][trial]})")
        ax[1].plot(d["t"], d["E"][trial, :, 2], color=color, label=f"E_z {m}")
        ax[1].plot(d["t"], d["h"][trial, :, 2], color=color, ls=":", label=f"h_z {m}")
    ax[0].set_ylabel("K_z [N/m]")
    for x in ax:
        x.set_xlabel("t [s]")
        x.grid(alpha=0.3)
        x.legend(fontsize=7)
    fig.suptitle(f"Operator {trial}: uncertainty-aware against fixed P_d", fontsize=9)
    fig.tight_layout()
    save_png(fig, path)
