"""What limits MPC: formulations scored on the surrogate and on the CFD (``jaxfml mpc-study``).

Each variant is an :class:`~jaxfml.control.mpc.MPCConfig` (iterations, step size, terminal
or summed cost, horizon, control-rate penalty). Every variant and the classical baselines
(settings from their surrogate sweep) are scored on the surrogate from the developed
histories, then run in the closed loop on the CFD from the same developed state as the
uncontrolled baseline; the CFD runs are stored and resumed like ``jaxfml control``'s.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxfml.cfd.config import QOI_DT
from jaxfml.closed_loop import run_comparison, score_window
from jaxfml.control import baselines
from jaxfml.control.controllers import make_set, mpc_controller
from jaxfml.control.env import SurrogateParams, make_surrogate_env
from jaxfml.control.evaluate import (
    SWEEP_LAST,
    SWEEP_LENGTH,
    episode_starts,
    pick_baselines,
    surrogate_comparison,
)
from jaxfml.control.mpc import PAPER, MPCConfig
from jaxfml.io import atomic_write_json, atomic_write_text, digest

VARIANTS = {
    "paper": {},
    "iters100": dict(iters=100),
    "lr0.2": dict(lr=0.2),
    "iters10": dict(iters=10),
    "summed": dict(mode="summed"),
    "h47": dict(horizon=47),
    "h47_summed": dict(horizon=47, mode="summed"),
    "rate0.05": dict(rate=0.05),  # the default, jaxfml.control.mpc.DEFAULT
    "rate0.1": dict(rate=0.1),
    "rate0.2": dict(rate=0.2),
    "summed_rate0.1": dict(mode="summed", rate=0.1),
    "residual0.3": dict(residual=0.3, rate=0.05),
    "residual0.3_h50": dict(residual=0.3, rate=0.05, horizon=50),
    "residual0.3_tail30": dict(residual=0.3, rate=0.05, tail=30),
    "summed_rate0.1_residual0.3": dict(mode="summed", rate=0.1, residual=0.3),
    "summed_rate0.1_residual0.3_tail27": dict(mode="summed", rate=0.1, residual=0.3, tail=27),
    "residual0.3_tail30_rate0.1": dict(residual=0.3, rate=0.1, tail=30),
    "residual0.15_tail30_rate0.1": dict(residual=0.15, rate=0.1, tail=30),
    "summed_rate0.1_residual0.15_tail27": dict(mode="summed", rate=0.1, residual=0.15, tail=27),
}
"""MPC variants of the study, as changes to the paper's formulation
(:data:`jaxfml.control.mpc.PAPER`: terminal J(t_n + 2.0), 40 Adam iterations at lr 0.1, no
penalty); h47 is one shedding period at Re 300 (St 0.215). The residual variants correct
the lift_pd law of the study's own sweep by at most 0.3 (h50: the cost window wholly
predicted; tail30: 20 corrections, then the law alone for 30 steps; tail27: 20 + 27 = 47
steps, one shedding period at Re 300)."""

COLUMNS = ("run", "MPC settings", "surrogate reduction", "surrogate saturated",
           "CFD reduction", "vs best baseline (CFD)", "CFD mean abs u", "CFD saturated",
           "controller p50 / p99")


def variant(kw: dict) -> MPCConfig:
    """The MPC config of a variant: the paper's with ``kw`` changed."""
    return dataclasses.replace(PAPER, **kw)


def _settings(kw: dict) -> str:
    cfg = variant(kw)
    return (f"{cfg.mode}, n_P {cfg.horizon}, {cfg.iters} it, lr {cfg.lr:g}"
            + (f", rate {cfg.rate:g}" if cfg.rate else "")
            + (f", residual {cfg.residual:g} on lift_pd" if cfg.residual else "")
            + (f", tail {cfg.tail}" if cfg.tail else ""))


def mpc_study(model, fml_params, norm, histories, cfd, re: float, out, variants=None,
              t_end: float = 200.0, cache_dir="runs/cache", spin_up=None, cfd_runs=True,
              progress: bool = True,
              sweep_window: tuple[int, int | None] = (SWEEP_LENGTH, SWEEP_LAST)) -> list[dict]:
    """Scores MPC ``variants`` ({name: MPCConfig keywords}) and the classical baselines.

    Args:
      histories: [H, L, 2] developed uncontrolled histories (surrogate episode starts and
        the baseline sweep).
      cfd, re: the closed-loop CFD and Reynolds number.
      out: folder for ``study.md``, ``study.json`` and the stored CFD runs (in a sub-folder
        named by a hash of the variants, the baseline settings and the model's content, so
        another set of variants or another model never reuses them).
      cfd_runs: False scores the surrogate only.
      sweep_window: (episode steps, scored last steps) of the baseline sweep.

    Returns:
      One row per run (baselines first), as in ``study.json``.
    """
    variants = dict(VARIANTS if variants is None else variants)
    out = Path(out)
    n_m = model.config.n_m
    env = make_surrogate_env(model)
    h = jnp.asarray(histories)
    env_params, states = SurrogateParams(fml_params, norm, h), episode_starts(h, n_m)
    sweep = pick_baselines(env, env_params, states, *sweep_window)
    settings = {f: sweep[f]["best"] for f in baselines.FAMILIES}
    ctrls = make_set(baselines.FAMILIES, baseline_settings=settings)
    for name, kw in variants.items():
        cfg = variant(kw)
        cp = (fml_params, norm) + ((jnp.asarray(settings["lift_pd"], jnp.float32),)
                                   if cfg.residual else ())
        ctrls[f"mpc_{name}"] = (*mpc_controller(model, cfg), cp)
    # Predicted like the CFD runs are scored: T = t_end, the same closing window.
    surr = surrogate_comparison(env, env_params, states, ctrls,
                                length=int(round(t_end / QOI_DT)),
                                last=int(round(score_window(t_end) / QOI_DT)))
    cfd_rows = {}
    if cfd_runs:
        info = {"variants": variants, "baseline_settings": settings,
                "fml_digest": digest(fml_params, norm, model.config.to_dict())}
        tag = hashlib.sha1(json.dumps(info, sort_keys=True).encode()).hexdigest()[:8]
        cfd_rows = run_comparison(cfd, re, ctrls, n_m, out / f"runs_{tag}", t_end=t_end,
                                  cache_dir=cache_dir, progress=progress, spin_up=spin_up,
                                  info=info)
    best = max((cfd_rows[f]["drag_reduction_pct"] for f in baselines.FAMILIES if f in cfd_rows),
               default=None)
    rows = []
    for name in ctrls:
        kw = variants.get(name.removeprefix("mpc_")) if name.startswith("mpc_") else None
        c = cfd_rows.get(name, {})
        rows.append({
            "run": name,
            "settings": (_settings(kw) if kw is not None else f"{settings[name]}"),
            "mpc": None if kw is None else variant(kw).to_dict(),
            "surrogate_reduction_pct": surr[name]["reduction_pct"],
            "surrogate_saturated": surr[name]["u_saturated"],
            "cfd_reduction_pct": c.get("drag_reduction_pct"),
            "cfd_margin_pts": (None if best is None or kw is None
                               else c["drag_reduction_pct"] - best),
            "cfd_u_abs": c.get("u_abs"), "cfd_saturated": c.get("u_saturated"),
            "controller_p50_ms": c.get("controller_p50_ms"),
            "controller_p99_ms": c.get("controller_p99_ms")})
    atomic_write_json(out / "study.json", {"re": float(re), "cfd": cfd.to_dict(),
                                           "t_end": float(t_end), "sweep": sweep,
                                           "sweep_window": list(sweep_window), "rows": rows})
    atomic_write_text(out / "study.md", _table(rows, re, cfd.cells_per_d, t_end))
    return rows


def _pct(x, fmt="{:.1f}%") -> str:
    return "-" if x is None or not np.isfinite(x) else fmt.format(x)


def _table(rows: list[dict], re: float, cells: int, t_end: float) -> str:
    lines = [f"# MPC study: Re = {re:g}, {cells} cells/D, T = {t_end:g}", "",
             f"Surrogate and CFD: runs of T = {t_end:g} scored by their means over the last "
             f"{score_window(t_end):g} time units; the surrogate from four starts in the "
             "developed history, the CFD from the developed state.", "",
             "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        lat = ("-" if r["controller_p50_ms"] is None else
               f"{r['controller_p50_ms']:.2f} / {r['controller_p99_ms']:.2f} ms")
        lines.append("| " + " | ".join([
            r["run"], r["settings"], _pct(r["surrogate_reduction_pct"]),
            _pct(100 * r["surrogate_saturated"], "{:.0f}%"), _pct(r["cfd_reduction_pct"]),
            _pct(r["cfd_margin_pts"], "{:+.1f} pts"),
            _pct(r["cfd_u_abs"], "{:.2f}"),
            _pct(None if r["cfd_saturated"] is None else 100 * r["cfd_saturated"], "{:.0f}%"),
            lat]) + " |")
    return "\n".join(lines) + "\n"
