"""Figures shared by the CLI and the notebooks (matplotlib, Agg backend)."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

if not os.environ.get("MPLBACKEND"):  # Jupyter sets its inline backend here; keep it
    matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxfml.cfd.diagnostics import vorticity_window  # noqa: E402


def save(fig, path) -> Path:
    """Saves ``fig`` to ``path`` (creating its folder) and closes it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _vorticity_panel(ax, x, y, w, title: str, center=(0.0, 0.0)) -> None:
    ax.pcolormesh(x, y, w.T, cmap="RdBu_r", vmin=-5, vmax=5, shading="auto")
    ax.add_patch(plt.Circle(center, 0.5, color="0.6"))
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)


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
    t_now = float(np.ravel(np.asarray(state.time))[0])
    _vorticity_panel(axes[3], *vorticity_window(cfg, state), f"vorticity at t = {t_now:.1f}",
                     cfg.center)
    return save(fig, path)


COLORS = {"baseline": "k", "zero": "k", "constant": "tab:olive", "lift_p": "g",
          "lift_pd": "tab:cyan", "ppo": "b", "ppo_residual": "tab:orange", "mpc": "r",
          "gain_mpc": "tab:purple"}
"""Line colour per run name; other runs cycle through green, magenta, cyan, yellow."""


def _color(name: str, i: int) -> str:
    return COLORS.get(name, "gmcy"[i % 4])


def _plot_cd(ax, t, cd, color: str, label: str, window: int) -> None:
    """C_D dashed every sample and solid as a moving average over ``window`` samples."""
    t, cd = np.asarray(t), np.asarray(cd)
    w = min(window, cd.size)
    ax.plot(t, cd, color=color, ls="--", lw=0.6)
    ax.plot(t[w - 1:], np.convolve(cd, np.ones(w) / w, mode="valid"), color=color, lw=1.6,
            label=label)


def plot_control_runs(runs: dict, path, cd_label: str = "$C_D$", window: int = 50) -> Path:
    """The paper's fig. 7 layout: C_D (dashed instantaneous, solid moving average over
    ``window`` samples = 5.0), control and C_L for each run.

    Args:
      runs: {name: (t [N], cd [N], cl [N], u [N], label)}.
    """
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for i, (name, (t, cd, cl, u, label)) in enumerate(runs.items()):
        c = _color(name, i)
        _plot_cd(axes[0], t, cd, c, label, window)
        axes[1].step(t, u, color=c, where="post", lw=0.8)
        axes[2].plot(t, cl, color=c, lw=0.8)
    axes[0].legend(fontsize=8)
    axes[0].set_ylabel(cd_label)
    axes[1].set_ylabel("control u")
    axes[2].set_ylabel("$C_L$")
    axes[2].set_xlabel("t")
    return save(fig, path)


def plot_vorticity_grid(panels: list, path, ncols: int = 2) -> Path:
    """Vorticity panels side by side (baseline beside controlled).

    Args:
      panels: [(x [X], y [Y], omega [X, Y], title)], filled row by row.
    """
    nrows = -(-len(panels) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 2.9 * nrows), squeeze=False)
    for ax, (x, y, w, title) in zip(axes.flat, panels, strict=False):
        _vorticity_panel(ax, x, y, w, title)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    return save(fig, path)


def plot_type2(cases: list, path, window: int = 50) -> Path:
    """The paper's Type-II figure: one C_D panel per Reynolds number, baseline and
    controlled (dashed instantaneous, solid moving average over ``window`` samples).

    Args:
      cases: [(title, t [N], {name: cd [N]})].
    """
    ncols = 3 if len(cases) > 4 else 2
    nrows = -(-len(cases) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 3.2 * nrows), squeeze=False)
    for ax, (title, t, curves) in zip(axes.flat, cases, strict=False):
        for i, (name, cd) in enumerate(curves.items()):
            _plot_cd(ax, t, cd, _color(name, i), name, window)
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("t")
        ax.set_ylabel("$C_D$")
    axes.flat[0].legend(fontsize=8)
    for ax in axes.flat[len(cases):]:
        ax.set_visible(False)
    return save(fig, path)


def plot_predictions(points: list, path, band: float = 3.0) -> Path:
    """What the surrogate predicts against what the CFD gave, one point per run: the
    free-running prediction (left) and the one re-anchored on the run's own states
    (right), each beside the identity and a band of +-``band`` points.

    Args:
      points: [(controller, Re, CFD reduction %, free-running % or None, re-anchored %
        or None)].
    """
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6), sharex=True, sharey=True)
    cfd = np.asarray([p[2] for p in points], float)
    names = list(dict.fromkeys(p[0] for p in points))
    several_re = len({p[1] for p in points}) > 1
    preds = {k: np.asarray([np.nan if p[k] is None else p[k] for p in points], float)
             for k in (3, 4)}
    every = np.concatenate([cfd, *preds.values()])
    lo, hi = float(np.nanmin(every)) - 2.0, float(np.nanmax(every)) + 2.0
    line = np.array([lo, hi])
    for ax, k, title in ((axes[0], 3, "free-running"), (axes[1], 4, "re-anchored")):
        pred = preds[k]
        ok = np.isfinite(pred)
        ax.fill_between(line, line - band, line + band, color="0.9",
                        label=f"within {band:g} points")
        ax.plot(line, line, color="0.5", lw=0.8)
        for i, name in enumerate(names):
            sel = ok & np.asarray([p[0] == name for p in points])
            ax.plot(cfd[sel], pred[sel], "o", ms=5, color=_color(name, i), label=name)
            if several_re:
                for j in np.nonzero(sel)[0]:
                    ax.annotate(f"{points[j][1]:g}", (cfd[j], pred[j]), fontsize=6,
                                xytext=(3, 2), textcoords="offset points")
        ax.set_xlim(lo, hi)
        ax.set_ylim(lo, hi)
        inside = np.abs(pred[ok] - cfd[ok]) <= band
        ax.set_title(f"surrogate {title}: {int(inside.sum())} of {int(ok.sum())} runs "
                     f"within {band:g} points", fontsize=9)
        ax.set_xlabel("drag reduction on the CFD (%)")
    axes[0].set_ylabel("drag reduction the surrogate predicts (%)")
    axes[1].legend(fontsize=7, loc="upper left")
    return save(fig, path)
