"""On-the-fly closed-loop control on the CFD (paper section 5.1).

The solver advances the flow one 0.1 interval at a time; after each interval the
controller receives only the QoI history (an :class:`~jaxfml.control.env.EnvState` of
recent (C_D, C_L) and u) and answers with u_n, which sets the jets for the next interval.
No CFD runs inside the controller. Both the CFD interval and the controller are jitted;
the loop is on the host so that each controller call is timed beside the CFD interval.
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxfml.cfd.config import QOI_DT, CylinderConfig, check_re
from jaxfml.cfd.developed import check_health, developed_states
from jaxfml.cfd.solver import make_interval
from jaxfml.control.env import initial_state, push
from jaxfml.plotting import plot_control_runs, vorticity


class LoopResult(NamedTuple):
    """Histories every 0.1 and timings.

    Attributes:
      t: [N] times after each interval (from the developed state).
      cd, cl, u: [N] coefficients after each interval and the control applied in it.
      controller_ms, cfd_ms: [N] wall time of each controller call and CFD interval.
      snapshots: {time: vorticity [nx-1, ny-1]}.
    """

    t: np.ndarray
    cd: np.ndarray
    cl: np.ndarray
    u: np.ndarray
    controller_ms: np.ndarray
    cfd_ms: np.ndarray
    snapshots: dict


def run_closed_loop(cfd: CylinderConfig, re: float, controller: Callable, ctrl_params,
                    n_m: int, t_end: float = 200.0, plan0=None, snapshot_times=(),
                    cache_dir="runs/cache", progress: bool = True) -> LoopResult:
    """Runs the CFD for ``t_end`` from the developed state at ``re`` with ``controller``.

    Args:
      controller: ``controller(ctrl_params, qoi: EnvState, plan) -> (u_n, plan)``; it is
        jitted here and sees the QoI history only.
      n_m: memory of the controller's model (length of the control history it needs).
      plan0: initial controller carry (MPC warm start), or None.
      snapshot_times: times (from the developed state) at which vorticity is kept.

    Raises:
      DivergenceError: naming the interval where the flow broke.
    """
    check_re(re, cfd)
    flow, hist, _ = developed_states(cfd, [re], cache_dir=cache_dir, progress=progress)
    flow = jax.tree_util.tree_map(lambda x: x[0], flow)
    qoi = initial_state(jnp.asarray(hist[0]), n_m)
    interval = jax.jit(make_interval(cfd))
    ctrl = jax.jit(controller)
    re_j = jnp.float32(re)
    plan = jnp.zeros(1) if plan0 is None else jnp.asarray(plan0)
    ctrl(ctrl_params, qoi, plan)  # compile outside the timed loop
    n = int(round(t_end / QOI_DT))
    out = {k: np.zeros(n) for k in ("cd", "cl", "u", "controller_ms", "cfd_ms")}
    snaps, want = {}, {int(round(s / QOI_DT)) for s in snapshot_times}
    t0 = float(flow.time)
    for k in tqdm(range(n), desc=f"closed loop Re={re:g}", disable=not progress, unit="dt"):
        tic = time.perf_counter()
        u, plan = ctrl(ctrl_params, qoi, plan)
        u = jax.block_until_ready(u)
        toc = time.perf_counter()
        flow, sample = interval(flow, u, re_j)
        cd = float(sample.cd)  # blocks until the interval is done
        out["cfd_ms"][k] = 1e3 * (time.perf_counter() - toc)
        out["controller_ms"][k] = 1e3 * (toc - tic)
        check_health(jax.tree_util.tree_map(lambda x: np.asarray(x)[None], sample),
                     t0 + k * QOI_DT)
        qoi = push(qoi, jnp.stack([sample.cd, sample.cl]), u)
        out["cd"][k], out["cl"][k], out["u"][k] = cd, float(sample.cl), float(u)
        if k + 1 in want:
            snaps[round((k + 1) * QOI_DT, 6)] = vorticity(cfd, flow)
    return LoopResult(QOI_DT * (1 + np.arange(n)), out["cd"], out["cl"], out["u"],
                      out["controller_ms"], out["cfd_ms"], snaps)



def summarize(res: LoopResult, baseline: LoopResult | None, last: float = 100.0) -> dict:
    """Mean C_D over the last ``last`` time units, reduction against ``baseline``, C_L rms,
    mean |u| and the controller latency beside the CFD interval time."""
    k = int(round(last / QOI_DT))
    cd = float(res.cd[-k:].mean())
    row = {"cd_mean": cd, "cl_rms": float(np.sqrt(np.mean(res.cl[-k:] ** 2))),
           "u_abs": float(np.abs(res.u[-k:]).mean()),
           "controller_p50_ms": float(np.median(res.controller_ms)),
           "controller_p99_ms": float(np.percentile(res.controller_ms, 99)),
           "cfd_interval_ms": float(np.median(res.cfd_ms))}
    row["latency_ratio"] = row["controller_p50_ms"] / row["cfd_interval_ms"]
    if baseline is not None:
        row["drag_reduction_pct"] = 100.0 * (1.0 - cd / float(baseline.cd[-k:].mean()))
    return row


def plot_type1(results: dict, path) -> None:
    """The paper's fig. 7 for every run in ``results`` ({name: LoopResult})."""
    plot_control_runs({n: (r.t, r.cd, r.cl, r.u, n) for n, r in results.items()}, path)
