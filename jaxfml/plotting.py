"""Figures shared by the CLI and the notebooks (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def vorticity(cfg, state) -> np.ndarray:
    """Vorticity dv/dx - du/dy at the interior cell corners [nx-1, ny-1] (first member)."""
    u = np.asarray(state.u.data).reshape((-1,) + cfg.shape)[0]
    v = np.asarray(state.v.data).reshape((-1,) + cfg.shape)[0]
    return (np.diff(v, axis=0)[:, :-1] - np.diff(u, axis=1)[:-1, :]) / cfg.h


def plot_simulation(t, cd, cl, u, cfg, state, path) -> Path:
    """C_D, C_L, control against time, and the final vorticity near the cylinder."""
    fig, axes = plt.subplots(4, 1, figsize=(9, 11), gridspec_kw={"height_ratios": [1, 1, .6, 1.6]})
    axes[0].plot(t, cd, "k-", lw=1)
    axes[0].set_ylabel("$C_D$")
    axes[1].plot(t, cl, "b-", lw=1)
    axes[1].set_ylabel("$C_L$")
    axes[2].step(t, u, "r-", where="post", lw=1)
    axes[2].set_ylabel("jet $u$")
    axes[2].set_xlabel("t")
    w = vorticity(cfg, state)
    h = cfg.h
    x = cfg.x_range[0] + h * (1 + np.arange(w.shape[0]))
    y = cfg.y_range[0] + h * (1 + np.arange(w.shape[1]))
    keep_x, keep_y = (x > -2) & (x < 10), (y > -3) & (y < 3)
    axes[3].pcolormesh(x[keep_x], y[keep_y], w[np.ix_(keep_x, keep_y)].T, cmap="RdBu_r",
                       vmin=-5, vmax=5, shading="auto")
    axes[3].add_patch(plt.Circle(cfg.center, 0.5, color="0.6"))
    axes[3].set_aspect("equal")
    axes[3].set_title(f"vorticity at t = {float(np.ravel(np.asarray(state.time))[0]):.1f}")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_control_runs(runs: dict, path, cd_label: str = "$C_D$", window: int = 50) -> Path:
    """The paper's fig. 7 layout: C_D (dashed instantaneous, solid moving average over
    ``window`` samples = 5.0), control and C_L for each run.

    Args:
      runs: {name: (t [N], cd [N], cl [N], u [N], label)}.
    """
    colors = {"baseline": "k", "zero": "k", "ppo": "b", "mpc": "r"}
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for name, (t, cd, cl, u, label) in runs.items():
        c = colors.get(name, "g")
        cd = np.asarray(cd)
        avg = np.convolve(cd, np.ones(window) / window, mode="valid")
        axes[0].plot(t, cd, c + "--", lw=0.6)
        axes[0].plot(np.asarray(t)[window - 1:], avg, c + "-", lw=1.6, label=label)
        axes[1].step(t, u, c + "-", where="post", lw=0.8)
        axes[2].plot(t, cl, c + "-", lw=0.8)
    axes[0].legend(fontsize=8)
    axes[0].set_ylabel(cd_label)
    axes[1].set_ylabel("control u")
    axes[2].set_ylabel("$C_L$")
    axes[2].set_xlabel("t")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
