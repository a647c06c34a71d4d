"""Receding-horizon MPC through the CFD itself: an offline reference controller.

Every ``replan`` intervals, Adam minimises the open-loop cost of
:mod:`jaxfml.control.optimal` over the next ``horizon`` intervals, differentiated through
the solver from the current flow state, and the first ``replan`` controls of the plan are
applied on the CFD; the next plan is warm-started from the rest of this one. It sees the
flow field and runs the solver inside every decision, so it is **not on-the-fly** and not
a controller the paper's setting allows: it tells how far the on-the-fly controllers are
from what the same cost and smoothing can reach with a perfect model.

The run is checkpointed after every decision (flow, plan and records), so a cut run
resumes. The result is a :class:`jaxfml.closed_loop.LoopResult` stored as ``cfd_mpc.npz``
beside a ``jaxfml control`` folder's runs, with its row added to that folder's
``results.json`` (marked offline), so ``jaxfml figures`` shows it in the same tables.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxfml.cfd import adjoint
from jaxfml.cfd.config import QOI_DT, CylinderConfig
from jaxfml.cfd.diagnostics import vorticity_window
from jaxfml.cfd.solver import jitted_trajectory
from jaxfml.closed_loop import LoopResult, load_run, save_run, summarize
from jaxfml.control.cost import W_LIFT
from jaxfml.control.optimal import adam_step, smoothed
from jaxfml.errors import ConfigError, RunFileError
from jaxfml.io import atomic_save_npz, atomic_write_json


@dataclasses.dataclass(frozen=True)
class CFDMPCConfig:
    """Attributes:
      horizon: intervals planned (47: one shedding period at Re = 300, St = 0.21).
      replan: intervals applied between decisions.
      iters, lr: Adam iterations and learning rate per decision (on z, u = smoothed(z)).
      w_lift: w_L in J.
      remat: rematerialisation of the gradient (:data:`jaxfml.cfd.adjoint.REMAT`).
    """

    horizon: int = 47
    replan: int = 5
    iters: int = 10
    lr: float = 0.1
    w_lift: float = W_LIFT
    remat: str = adjoint.DEFAULT

    def __post_init__(self):
        if not (1 <= self.replan <= self.horizon) or self.iters < 1 or not self.lr > 0:
            raise ConfigError(f"need 1 <= replan <= horizon, iters >= 1, lr > 0: {self}")
        if self.remat not in adjoint.REMAT:
            raise ConfigError(f"unknown remat {self.remat!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@functools.lru_cache(maxsize=None)
def _planner(cfd: CylinderConfig, cfg: CFDMPCConfig):
    """Jitted ``plan(z, flow, u_prev, re) -> (z_best, J_best)``: ``iters`` iterations of
    the open-loop optimum's Adam step (:func:`jaxfml.control.optimal.adam_step`) from a
    fresh Adam state, keeping the best iterate."""
    step, init = adam_step(cfd, cfg.lr, cfg.w_lift, cfg.remat)

    @jax.jit
    def plan(z, flow, u_prev, re):
        def body(c, _):
            z, s, best_z, best_j = c
            z_new, s, j, _ = step(z, s, flow, re, u_prev)
            better = j < best_j
            best_z, best_j = jnp.where(better, z, best_z), jnp.where(better, j, best_j)
            return (z_new, s, best_z, best_j), None

        start = (z, init(z), z, jnp.asarray(jnp.inf, z.dtype))
        (_, _, best_z, best_j), _ = jax.lax.scan(body, start, None, length=cfg.iters)
        return best_z, best_j

    return plan


def run_cfd_mpc(cfd: CylinderConfig, re: float, state, cfg: CFDMPCConfig, t_end: float,
                out, setup: dict | None = None, progress: bool = True) -> LoopResult:
    """Runs (or resumes) the receding-horizon MPC for ``t_end`` from ``state``; the
    checkpoint (flow, plan and records of the last decision) is ``out/cfd_mpc_ckpt.npz``.

    Returns:
      the run as a LoopResult (controller_ms: each decision's time on its first interval).
    """
    out = Path(out).absolute()
    n_total = int(round(t_end / QOI_DT))
    setup = {"re": float(re), "cfd": cfd.key(), "t_end": float(t_end), **cfg.to_dict(),
             **(setup or {})}
    plan = _planner(cfd, cfg)
    traj = jitted_trajectory(cfd)
    re_j = jnp.float32(re)
    rec = {k: [] for k in ("cd", "cl", "u", "controller_ms", "cfd_ms")}
    z, flow, half = jnp.zeros(cfg.horizon, jnp.float32), state, np.zeros(0, np.float32)
    ckpt = out / "cfd_mpc_ckpt.npz"
    treedef = jax.tree_util.tree_structure(state)
    if ckpt.exists():
        try:
            with np.load(ckpt) as f:
                stored = json.loads(str(f["setup"]))
                rec = {k: f[k].tolist() for k in rec}
                z, half = jnp.asarray(f["z"]), f["half"]
                flow = jax.tree_util.tree_unflatten(
                    treedef, [jnp.asarray(f[f"flow{i}"]) for i in range(treedef.num_leaves)])
        except Exception as exc:
            raise RunFileError(f"cannot read the CFD-MPC checkpoint {ckpt}: {exc}; delete "
                               "it") from exc
        if stored != json.loads(json.dumps(setup, sort_keys=True)):
            raise RunFileError(f"{ckpt} belongs to another CFD-MPC setup; delete it")
    bar = tqdm(total=n_total, initial=len(rec["u"]), desc=f"CFD-MPC Re={re:g}", unit="dt",
               disable=not progress)
    n_half = n_total // 2
    while len(rec["u"]) < n_total:
        done = len(rec["u"])
        k = min(cfg.replan, (n_half if done < n_half else n_total) - done)
        u_prev = jnp.float32(rec["u"][-1] if rec["u"] else 0.0)
        tic = time.perf_counter()
        z, _ = plan(z, flow, u_prev, re_j)
        u = jax.block_until_ready(smoothed(z, u_prev)[:k])
        plan_ms = 1e3 * (time.perf_counter() - tic)
        tic = time.perf_counter()
        flow, s = traj(flow, u, re_j)
        cd = np.asarray(s.cd)
        if not np.all(np.isfinite(cd)):
            raise FloatingPointError(f"CFD-MPC: the flow diverged near t = {QOI_DT * done:.1f}")
        rec["cd"] += cd.tolist()
        rec["cl"] += np.asarray(s.cl).tolist()
        rec["u"] += np.asarray(u).tolist()
        rec["controller_ms"] += [plan_ms] + [0.0] * (k - 1)
        rec["cfd_ms"] += [1e3 * (time.perf_counter() - tic) / k] * k
        z = jnp.concatenate([z[k:], jnp.repeat(z[-1:], k)])
        if len(rec["u"]) == n_half:
            half = np.asarray(vorticity_window(cfd, flow)[2], np.float32)
        # One file for flow, plan and records, written atomically: a cut run never
        # resumes a flow with records of another decision.
        atomic_save_npz(ckpt, setup=np.asarray(json.dumps(setup, sort_keys=True)),
                        z=np.asarray(z), half=half,
                        **{k: np.asarray(v) for k, v in rec.items()},
                        **{f"flow{i}": np.asarray(x)
                           for i, x in enumerate(jax.tree_util.tree_leaves(flow))})
        bar.update(len(u))
    bar.close()
    x, y, w = vorticity_window(cfd, flow)
    return LoopResult(QOI_DT * (1 + np.arange(n_total)), *(np.asarray(rec[k]) for k in
                                                          ("cd", "cl", "u", "controller_ms",
                                                           "cfd_ms")),
                      np.asarray([n_half * QOI_DT, t_end]), x, y,
                      np.stack([half, np.asarray(w, np.float32)]))


def decision_seconds(res: LoopResult) -> float:
    """Median wall time of one decision, seconds (the intervals between decisions record
    no controller time)."""
    return float(np.median(res.controller_ms[res.controller_ms > 0])) / 1e3


def add_to_comparison(folder, res: LoopResult, setup: dict) -> dict:
    """Stores ``res`` as ``folder/cfd_mpc.npz`` beside a ``jaxfml control`` case folder's
    runs and adds its row (marked offline) to ``folder/results.json``.

    Raises:
      RunFileError: the folder's runs are of another grid, Re or length.
    """
    folder = Path(folder)
    results = json.loads((folder / "results.json").read_text())
    base = load_run(folder / "baseline.npz")
    if (CylinderConfig.from_dict(results["cfd"]).key(), float(results["re"]),
            float(results["t_end"])) != (setup["cfd"], float(setup["re"]),
                                         float(setup["t_end"])) or len(base.cd) != len(res.cd):
        raise RunFileError(f"{folder} holds runs of another grid, Re or length than this "
                           "CFD-MPC run; run `jaxfml control` with the same --t-end first")
    save_run(folder / "cfd_mpc.npz", res, setup)
    row = summarize(res, base, last=results["runs"]["baseline"]["last"])
    row = {**row, "offline": True, "decision_s": decision_seconds(res)}
    results["runs"]["cfd_mpc"] = row
    atomic_write_json(folder / "results.json", results)
    return row
