"""PNG figures of the offline study, after the paper's Figs. 2-6 (matplotlib, Agg backend)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

LABEL = {"sf-smc": "M1 SF-SMC", "lqr-smo": "M2 LQR+SMO", "aem-dsmc": "M3 AEM-DSMC", "pole-placement": "M4 linear"}


def _decimate(tr, every: int):
    return slice(None, None, every)


def study_figures(trajs: dict, out: Path, projected=None) -> list[Path]:
    """Figs. 2-6: positions and estimates, velocities, current and voltage, u' and sigma, sliding surfaces."""
    paths = []
    first = next(iter(trajs.values()))
    ev = max(1, len(first.t_s) // 5000)
    sl = slice(None, None, ev)

    def save(fig, name):
        p = out / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    for idx, (name, fname, ylabel) in enumerate([((0, 2), "fig2_positions.png", "position, m"),
                                                 ((1, 3), "fig3_velocities.png", "velocity, m/s")]):
        fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        for ax, i in zip(axes, name):
            for m, tr in trajs.items():
                ax.plot(tr.t_s[sl], tr.xhat[sl, i], lw=0.8, label=f"{LABEL[m]} estimate")
            ax.plot(first.t_s[sl], first.x[sl, i], "k--", lw=1.0, label="truth (M1 run)")
            ax.set_ylabel(f"x{i + 1} {ylabel}")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7, ncol=3)
        axes[-1].set_xlabel("t, s")
        save(fig, fname)

    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for m, tr in trajs.items():
        axes[0].plot(tr.t_s[sl], tr.x[sl, 4], lw=0.8, label=LABEL[m])
        axes[1].plot(tr.t_s[sl], tr.u_v[sl], lw=0.6, label=LABEL[m])
    axes[0].set_ylabel("armature current i_a, A")
    axes[1].set_ylabel("armature voltage v_a, V")
    axes[1].set_xlabel("t, s")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=4)
    save(fig, "fig4_current_voltage.png")

    if "aem-dsmc" in trajs:
        tr = trajs["aem-dsmc"]
        fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        udot = np.diff(tr.u_v) / np.diff(tr.t_s)
        axes[0].plot(tr.t_s[1:][sl], udot[sl], lw=0.5, label="sign (paper)")
        axes[1].plot(tr.t_s[sl], tr.sigma[sl, 0], lw=0.5, label="sign (paper)")
        if projected is not None:
            ud2 = np.diff(projected.u_v) / np.diff(projected.t_s)
            axes[0].plot(projected.t_s[1:][sl], ud2[sl], lw=0.5, label="projected")
            axes[1].plot(projected.t_s[sl], projected.sigma[sl, 0], lw=0.5, label="projected")
        axes[0].set_ylabel("u', V/s")
        axes[1].set_ylabel("sigma, V")
        axes[1].set_xlabel("t, s")
        for ax in axes:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        save(fig, "fig5_udot_sigma.png")

    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    if "sf-smc" in trajs:
        axes[0].plot(trajs["sf-smc"].t_s[sl], trajs["sf-smc"].sigma[sl, 0], lw=0.5)
        axes[0].set_ylabel("SF-SMC sigma = K_smc x_hat")
    if "lqr-smo" in trajs:
        s = trajs["lqr-smo"].sigma
        axes[1].plot(trajs["lqr-smo"].t_s[sl], s[sl, 0], lw=0.5, label="e2,1 = y1 - x_bar4")
        axes[1].plot(trajs["lqr-smo"].t_s[sl], s[sl, 1], lw=0.5, label="e2,2 = y2 - x_bar5")
        axes[1].set_ylabel("SMO sliding surfaces, m")
        axes[1].legend(fontsize=7)
    axes[1].set_xlabel("t, s")
    for ax in axes:
        ax.grid(alpha=0.3)
    save(fig, "fig6_sliding_surfaces.png")
    return paths
