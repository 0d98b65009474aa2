"""The DQ-CMP experiment's report: Fig. 6 as a table and a figure, the generalization study
(Figs. 9-10), the learned primitives (Figs. 4-5) and the clips, written into the run folder:
``tables.md``, ``metrics.json``, ``fig6_rmse_success_<condition>.png``, ``fig_success_<condition>.png``,
``fig5_wrench_primitive.png``, ``fig9_10_generalization.png`` (clips: ``clips/*.gif``).
"""
from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from cmpjax.eval import tables
from cmpjax.eval.metrics import wilson_interval
from cmpjax.harness import results as hresults
from cmpjax.io.runs import atomic_write_json, atomic_write_text, load_npz
from cmpjax.geometry import dual_quaternion as dq
from cmpjax.methods import METHODS
from cmpjax.primitives import dq_dmp, wrench_primitive

FORCE_AXES = ("F_x", "F_y", "F_z")
ARM_NAMES = {1: ("",), 2: ("left arm ", "right arm ")}      # title prefixes per number of arms


def fig6_table(cells: dict, names: dict) -> str:
    """Rows: stiffness; per method: success k/n [95% Wilson], screw-error RMSE with its 95% t-interval."""
    methods = list(dict.fromkeys(m for c in cells.values() for m in c))
    header = ["k_w"] + [h for m in methods for h in (f"{names[m]} success", f"{names[m]} RMSE |xi|",
                                                     f"{names[m]} RMSE trans. [mm]")]
    rows = []
    for k, c in cells.items():
        row = [k.split("=")[1]]
        for m in methods:
            r = c[m]
            row += [tables.success_cell(r["success"], r["n"]), tables.mean_ci_cell(r["rmse"]),
                    tables.mean_ci_cell(r["rmse_trans_mm"], fmt="{:.1f}")]
        rows.append(row)
    return tables.markdown_table(header, rows)


def render_report(run_dir: str, cfg, info: dict, results: dict) -> str:
    """Write the tables, metrics and figures into ``run_dir``; returns the Markdown."""
    names = {m.name: m.display for m in METHODS}
    caption = (f"cmpjax simulation, task {info['task']}, backend {info['backend']} on {info['device']}, seed "
               f"{cfg.seed}; {cfg.record.train_poses} training start poses at k_w = {cfg.record.k_w:g}, "
               f"{cfg.eval.poses} held-out start poses per cell")
    parts = [f"# DQ-CMP {info['task']}: results\n"]
    dmp, rec = results["dmp"], results["record"]
    parts.append(f"DQ-DMP (N = {cfg.dmp.n_basis}, D = {cfg.dmp.damping:g}, tau = {dmp['tau_s']:.2f} s) reproduces "
                 f"the filtered demonstration with RMSE {dmp['reproduction_rmse_mm']:.2f} mm / "
                 f"{dmp['reproduction_rmse_deg']:.2f} deg (Fig. 4). Stiff training replays: {rec['success']}/"
                 f"{rec['poses']} succeeded.\n")
    for cond, ev in results["eval"].items():
        parts.append(f"### Fig. 6 ({cond}): success and screw-error RMSE per controller stiffness\n\n"
                     f"{fig6_table(ev['cells'], names)}\n\n_{caption}; RMSE of |xi| (eq. 19, m and rad mixed "
                     f"as in the paper) with 95% t-intervals; {ev['trials_per_s']:.2f} closed-loop trials/s._\n")
        parts.append(f"### Trial outcomes ({cond})\n\n{hresults.reasons_markdown(ev['cells'], names)}\n")
    tr = results["train"].get("dq_cmp")
    if tr:
        loo = tr["loo_weight_rmse"]
        parts.append(f"GP (eqs. 12-16): l_f = {tr['lengthscale']:.3g}, sigma_f^2 = {tr['signal_var']:.3g}, "
                     f"sigma_n^2 = {tr['noise_var']:.3g}; leave-one-out weight RMSE {loo['gp']:.3f} N "
                     f"(the other poses' mean: {loo['others_mean']:.3f} N).\n")
    gen = results.get("generalization")
    if gen:
        ci = tables.mean_ci_cell
        rows = [["GP-predicted primitive (DQ-CMP)", ci(gen["gp_rmse_n"])],
                ["demonstration pose's primitive (no generalization)", ci(gen["nominal_primitive_rmse_n"])],
                ["the pose's own fitted primitive (encoding floor)", ci(gen["own_primitive_rmse_n"])]]
        parts.append(f"### Figs. 9-10: wrench generalization to {gen['poses']} held-out start poses\n\n"
                     f"Force RMSE [N] against the wrench measured in a stiff replay at each held-out pose "
                     f"(peak {tables.mean_ci_cell(gen['measured_peak_n'], fmt='{:.1f}')} N):\n\n"
                     f"{tables.markdown_table(['Predictor', 'RMSE [N], 95% t-interval'], rows)}\n")
    clips = [c for per in (results.get("clips") or {}).values() for c in per.get("clips", [])]
    skipped = {r["skipped"] for r in (results.get("clips") or {}).values() if "skipped" in r}
    if clips or skipped:
        rows = [[f"`{c['clip']}`", c["logged_outcome"], c["replayed_outcome"]] for c in clips]
        parts.append("### Clips (re-simulated evaluation trials; blue: commanded stiffness, red: sensed force)\n\n"
                     + (tables.markdown_table(["Clip", "Logged outcome", "Re-simulated outcome"], rows) if clips else "")
                     + "".join(f"\nClips skipped: {s}\n" for s in skipped))
    md = "\n".join(parts)
    atomic_write_text(os.path.join(run_dir, "tables.md"), md)
    atomic_write_json(os.path.join(run_dir, "metrics.json"), {**info, **results})
    if cfg.eval.plot:
        data = os.path.join(run_dir, "data")
        for cond, ev in results["eval"].items():
            fig6_figure(ev["cells"], os.path.join(run_dir, f"fig6_rmse_success_{cond}.png"), names,
                        f"DQ-CMP {info['task']} ({cond}): {caption}")
            hresults.comparison_figure(ev["cells"], os.path.join(run_dir, f"fig_success_{cond}.png"),
                                       f"DQ-CMP {info['task']} ({cond}): {caption}", names)
        primitive_figure(load_npz(os.path.join(data, "record.npz")), cfg,
                         os.path.join(run_dir, "fig5_wrench_primitive.png"))
        if gen:
            dmp_config = dq_dmp.DQDMPConfig(n_basis=cfg.dmp.n_basis, damping=cfg.dmp.damping,
                                            filter_omega=cfg.dmp.filter_omega)
            generalization_figure(load_npz(os.path.join(data, "generalization.npz")),
                                  load_npz(os.path.join(data, "dmp.npz")), dmp_config,
                                  os.path.join(run_dir, "fig9_10_generalization.png"))
    return md


def fig6_figure(cells: dict, path: str, names: dict, title: str) -> None:
    """Left: screw-error RMSE vs k_w per method (95% t-intervals); right: success rate (Wilson)."""
    import matplotlib.pyplot as plt
    import textwrap
    from cmpjax.eval.plots import save_png
    ks = [float(k.split("=")[1]) for k in cells]
    methods = list(dict.fromkeys(m for c in cells.values() for m in c))
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    for m in methods:
        r = [cells[k][m] for k in cells]
        mean = np.array([c["rmse"]["mean"] for c in r])
        lo = np.array([c["rmse"]["lo"] for c in r])
        hi = np.array([c["rmse"]["hi"] for c in r])
        a1.errorbar(ks, mean, yerr=[mean - lo, hi - mean], marker="o", capsize=3, label=names[m])
        rate = np.array([c["success"] / max(1, c["n"]) for c in r])
        ci = np.array([wilson_interval(c["success"], max(1, c["n"])) for c in r], float)
        a2.errorbar(ks, rate, yerr=[rate - ci[:, 0], ci[:, 1] - rate], marker="o", capsize=3, label=names[m])
    a1.set_xlabel("controller stiffness k_w [N/m, Nm/rad]")
    a1.set_ylabel("RMSE of the screw error |xi|")
    a2.set_xlabel("controller stiffness k_w [N/m, Nm/rad]")
    a2.set_ylabel("success (95% Wilson interval)")
    a2.set_ylim(-0.05, 1.05)
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend()
    fig.suptitle(textwrap.fill(title, 110), fontsize=9)
    fig.tight_layout()
    save_png(fig, path)


def primitive_figure(rec: dict, cfg, path: str) -> None:
    """Fig. 5 (Figs. 7-8 for two arms): the measured wrench of the stiff replay from the
    demonstration pose and its primitive, one row per arm."""
    import matplotlib.pyplot as plt
    from cmpjax.eval.plots import save_png
    w = rec["wrench"][0]                                             # (T, A, 6)
    dt = float(rec["log_dt"])
    t = np.arange(w.shape[0]) * dt
    d = load_npz(os.path.join(os.path.dirname(path), "data", "dmp.npz"))
    rbf = dq_dmp.DQDMPConfig(n_basis=cfg.dmp.n_basis).rbf
    fit = np.asarray(wrench_primitive.evaluate(rbf, jnp.asarray(rec["weights"][0]), jnp.asarray(t), d["tau"]))
    A = w.shape[1]
    fig, ax = plt.subplots(A, 3, figsize=(11, 3 * A), sharex=True, squeeze=False)
    for a in range(A):
        for i in range(3):
            ax[a, i].plot(t, w[:, a, i], "r--", lw=1, label="measured (stiff replay)")
            ax[a, i].plot(t, fit[a, :, i], "b-", lw=1.2, label="wrench primitive")
            ax[a, i].set_title(f"{ARM_NAMES[A][a]}{FORCE_AXES[i]} [N], base frame", fontsize=9)
            ax[a, i].set_xlabel("t [s]")
            ax[a, i].grid(alpha=0.3)
    ax[0, 0].legend(fontsize=8)
    fig.suptitle("Wrench on the robot from the demonstration pose and its primitive (Fig. 5; Figs. 7-8 bimanual)",
                 fontsize=9)
    fig.tight_layout()
    save_png(fig, path)


def generalization_figure(gen: dict, dmp: dict, dmp_config, path: str, index: int = 0) -> None:
    """Figs. 9-10 for held-out pose ``index``, one row per arm: its DQ-DMP path (``dmp_config``, the
    run's ``DQDMPConfig``) against the filtered demonstration (x-z plane), and the GP-predicted
    primitive against the wrench measured there."""
    import matplotlib.pyplot as plt
    from cmpjax.eval.plots import save_png
    A = gen["measured"].shape[2]
    dt = float(gen["log_dt"])
    t = np.arange(gen["measured"].shape[1]) * dt
    fig, ax = plt.subplots(A, 4, figsize=(14, 3 * A), squeeze=False)
    for a in range(A):
        filt = np.asarray(dq.to_pose(jnp.asarray(dmp["filtered"][:, a]))[0])
        params = dq_dmp.DQDMPParams(weights=jnp.asarray(dmp["weights"][a]), goal=jnp.asarray(dmp["goal"][a]),
                                    tau=jnp.asarray(dmp["tau"][a]))
        x0 = dq.from_pose(jnp.asarray(gen["pos"][index, a]), jnp.asarray(gen["quat"][index, a]))
        path_new = np.asarray(dq.to_pose(dq_dmp.rollout(dmp_config, params, x0, filt.shape[0] - 1, float(dmp["dt"])))[0])
        arm = ARM_NAMES[A][a]
        ax[a, 0].plot(filt[:, 0], filt[:, 2], "r--", label="filtered demonstration")
        ax[a, 0].plot(path_new[:, 0], path_new[:, 2], "b-", label="DQ-DMP from the held-out pose")
        ax[a, 0].set_xlabel("x [m]")
        ax[a, 0].set_ylabel("z [m]")
        ax[a, 0].set_title(f"Fig. 9: {arm}TCP path (base frame)", fontsize=9)
        for i in range(3):
            ax[a, i + 1].plot(t, gen["measured"][index, :, a, i], "r--", lw=1, label="measured (stiff replay)")
            ax[a, i + 1].plot(t, gen["predicted"][index, :, a, i], "b-", lw=1.2, label="GP-predicted primitive")
            ax[a, i + 1].plot(t, gen["nominal"][index, :, a, i], "k:", lw=1, label="demonstration pose's primitive")
            ax[a, i + 1].set_title(f"Fig. 10: {arm}{FORCE_AXES[i]} [N]", fontsize=9)
            ax[a, i + 1].set_xlabel("t [s]")
    ax[0, 0].legend(fontsize=7)
    ax[0, 1].legend(fontsize=7)
    for x in ax.flat:
        x.grid(alpha=0.3)
    fig.tight_layout()
    save_png(fig, path)


def trial_figure(t, tcp_pos, ref_pos, wrench, ff, path: str, title: str) -> None:
    """One trial over time: TCP position against the primitive's (x, y, z), the sensed force on the
    robot and the feed-forward force the robot applied (``ff``), all in the base frame."""
    import matplotlib.pyplot as plt
    import textwrap
    from cmpjax.eval.plots import save_png
    fig, ax = plt.subplots(2, 3, figsize=(11, 5), sharex=True)
    for i, name in enumerate("xyz"):
        ax[0, i].plot(t, ref_pos[:, i], "k--", lw=1, label="DQ-DMP reference")
        ax[0, i].plot(t, tcp_pos[:, i], "b-", lw=1.2, label="TCP")
        ax[0, i].set_title(f"{name} [m]", fontsize=9)
        ax[1, i].plot(t, wrench[:, i], "r-", lw=1, label="sensed (on the robot)")
        ax[1, i].plot(t, ff[:, i], "g-", lw=1, label="feed-forward (by the robot)")
        ax[1, i].set_title(f"F_{name} [N]", fontsize=9)
        ax[1, i].set_xlabel("t [s]")
    ax[0, 0].legend(fontsize=7)
    ax[1, 0].legend(fontsize=7)
    for a in ax.flat:
        a.grid(alpha=0.3)
    fig.suptitle(textwrap.fill(title, 110), fontsize=9)
    fig.tight_layout()
    save_png(fig, path)
