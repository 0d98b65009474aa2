"""Figures: a GIPD Fig. 4-style view of one closed-loop rollout; success against swept variables.

The figure shows the executed TCP path with tool frames, stiffness ellipsoids (principal axes of
``K``, scaled by compliance ``1/k``), the interaction direction ``n`` and the opposing force along
it while admittance is active (gate on), plus time series of the projected force ``f_c``, the
correction ``rho`` and the timing predictions ``A``, ``Z``.
"""
from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cmpjax.io.runs import atomic_write_bytes  # noqa: E402


def _rotmat(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def gip_rollout_figure(eps, index: int, path: str, title: str = "GIPD rollout", every: int = 10) -> None:
    """Write a PNG of episode ``index`` of an :class:`~cmpjax.methods.gipd.episodes.Episodes`.

    Left: x-z path with tool frames (x red, z blue) and commanded stiffness ellipses (green; long
    axis = compliant direction) every ``every`` log entries, and the measured contact force
    direction (orange) where the admittance gate is on. Right: ``|f|`` with the gate's on-intervals
    shaded, the correction ``rho``, and the timing predictors ``A`` (admittance required), ``Z``
    (completion) beside the task progress. The title names the trial and its outcome.
    """
    p, q, K = eps.tcp_pos[index], eps.tcp_quat[index], eps.ref_K[index]
    f = eps.wrench[index, :, :3]
    gate = eps.gate[index] > 0.5
    t = np.arange(p.shape[0]) * eps.log_dt
    fig = plt.figure(figsize=(11, 5))
    ax = fig.add_subplot(1, 2, 1)
    ax.plot(p[:, 0], p[:, 2], color="0.4", lw=1, label="TCP path")
    ax.plot(p[gate, 0], p[gate, 2], ".", color="tab:cyan", ms=3, label="admittance active")
    scale = 0.01
    for i in range(0, p.shape[0], every):
        R = _rotmat(q[i])
        for c, col in ((0, "r"), (2, "b")):
            ax.plot([p[i, 0], p[i, 0] + scale * R[0, c]], [p[i, 2], p[i, 2] + scale * R[2, c]], col, lw=0.8)
        Kxz = K[i][np.ix_([0, 2], [0, 2])]
        w, v = np.linalg.eigh(Kxz)
        th = np.linspace(0, 2 * np.pi, 40)
        r = 0.004 * np.sqrt(w.max() / np.maximum(w, 1e-6))
        ell = (v @ (r[:, None] * np.stack([np.cos(th), np.sin(th)])))
        ax.plot(p[i, 0] + ell[0], p[i, 2] + ell[1], color="tab:green", lw=0.6)
        if gate[i]:
            n = -f[i] / max(np.linalg.norm(f[i]), 1e-9)
            ax.arrow(p[i, 0], p[i, 2], 0.012 * n[0], 0.012 * n[2], color="orange", width=1e-4)
    from matplotlib.lines import Line2D
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_aspect("equal", adjustable="datalim")
    outcome = "success" if bool(eps.success[index]) else f"failed: {eps.failure_reasons()[index]}"
    ax.set_title(f"{title}, trial {index} ({outcome})", fontsize=10)
    handles, _ = ax.get_legend_handles_labels()
    handles += [Line2D([], [], color="r", lw=0.8, label="tool x axis"), Line2D([], [], color="b", lw=0.8, label="tool z axis"),
                Line2D([], [], color="tab:green", lw=0.6, label="stiffness ellipse (x-z)"),
                Line2D([], [], color="orange", lw=1.2, label="contact force direction")]
    ax.legend(handles=handles, loc="best", fontsize=7)
    ax2 = fig.add_subplot(3, 2, 2)
    ax2.plot(t, np.linalg.norm(f, axis=-1), label="|f| [N]")
    ax2.fill_between(t, 0, np.where(gate, np.linalg.norm(f, axis=-1).max(), 0), color="tab:cyan", alpha=0.2,
                     label="admittance gate on")
    ax2.legend(fontsize=7)
    ax3 = fig.add_subplot(3, 2, 4)
    ax3.plot(t, 1e3 * eps.rho[index], label="rho [mm]")
    ax3.legend(fontsize=7)
    ax4 = fig.add_subplot(3, 2, 6)
    ax4.plot(t, eps.A[index], label="A: admittance required (predicted)")
    ax4.plot(t, eps.Z[index], label="Z: task complete (predicted)")
    ax4.plot(t, eps.progress[index], label="task progress (simulator)")
    ax4.set_xlabel("t [s]")
    ax4.legend(fontsize=7)
    fig.tight_layout()
    save_png(fig, path, dpi=110)


def save_png(fig, path: str, dpi: int = 110) -> None:
    """Write ``fig`` as PNG atomically (an interrupted run never leaves a truncated file); closes it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def sweep_figure(rows, variables, path: str, title: str) -> None:
    """One panel per swept variable: success rate per method pooled over the other variables, with
    95% Wilson intervals as error bars (rows of :func:`cmpjax.eval.sweep.summarize`). PNG at ``path``."""
    from cmpjax.eval.metrics import wilson_interval
    from cmpjax.eval.sweep import marginal

    fig, axes = plt.subplots(1, len(variables), figsize=(4.2 * len(variables), 3.4), squeeze=False)
    for ax, var in zip(axes[0], variables):
        for m, pts in marginal(rows, var).items():
            numeric = all(isinstance(v, (int, float)) for v, _, _ in pts)
            x = np.array([float(v) for v, _, _ in pts]) if numeric else np.arange(len(pts))
            rate = np.array([k / n for _, k, n in pts])
            ci = np.array([wilson_interval(k, n) for _, k, n in pts], dtype=float)
            ax.errorbar(x, rate, yerr=[rate - ci[:, 0], ci[:, 1] - rate], marker="o", capsize=3, label=m)
            if not numeric:
                ax.set_xticks(x, [str(v) for v, _, _ in pts])
        ax.set_xlabel(var)
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    save_png(fig, path, dpi=120)


def trial_figure(eps, index: int, path: str, title: str) -> None:
    """One trial of an :class:`~cmpjax.methods.gipd.episodes.Episodes` over time, PNG at ``path``:
    TCP position against the commanded reference (m), the sensed force (N), the commanded
    stiffness's eigenvalues (N/m), and the gate signals (admittance gate, ``A``, ``Z``, task progress)."""
    t = np.arange(eps.tcp_pos.shape[1]) * eps.log_dt
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    for k, (c, name) in enumerate(zip(("tab:blue", "tab:orange", "tab:green"), "xyz")):
        axes[0].plot(t, eps.tcp_pos[index, :, k], color=c, label=f"TCP {name}")
        axes[0].plot(t, eps.ref_pos[index, :, k], color=c, ls="--", lw=0.8, label=f"reference {name}")
    axes[0].set_ylabel("position [m]")
    axes[0].legend(fontsize=7, ncol=3)
    for k, name in enumerate("xyz"):
        axes[1].plot(t, eps.wrench[index, :, k], label=f"f{name}")
    axes[1].plot(t, np.linalg.norm(eps.wrench[index, :, :3], axis=-1), color="k", lw=0.8, label="|f|")
    axes[1].set_ylabel("sensed force [N]")
    axes[1].legend(fontsize=7, ncol=4)
    eig = np.linalg.eigvalsh(eps.ref_K[index])
    for k in range(3):
        axes[2].plot(t, eig[:, k], label=f"eigenvalue {k + 1}")
    axes[2].set_ylabel("commanded stiffness [N/m]")
    axes[2].legend(fontsize=7, ncol=3)
    for name, y in (("admittance gate", eps.gate[index]), ("A: admittance required (predicted)", eps.A[index]),
                    ("Z: task complete (predicted)", eps.Z[index]), ("task progress (simulator)", eps.progress[index])):
        axes[3].plot(t, y, label=name)
    axes[3].set_ylabel("gate signals")
    axes[3].set_xlabel("t [s]")
    axes[3].legend(fontsize=7, ncol=2)
    outcome = "success" if bool(eps.success[index]) else f"failed: {eps.failure_reasons()[index]}"
    fig.suptitle(f"{title} ({outcome})", fontsize=10)
    fig.tight_layout()
    save_png(fig, path)
