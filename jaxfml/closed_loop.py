"""On-the-fly closed-loop control on the CFD (paper section 5.1).

The solver advances the flow one 0.1 interval at a time; after each interval the
controller receives only the QoI history (an :class:`~jaxfml.control.env.EnvState` of
recent (C_D, C_L) and u) and answers with u_n, which sets the jets for the next interval.
No CFD runs inside the controller. Both the CFD interval and the controller are jitted;
the loop is on the host so that each controller call is timed beside the CFD interval.

:func:`controlled_runs` is the offline twin for data collection: a batch of runs, each
with its own Re, start phase and exploration noise, with the controller inside one
vmapped, jitted ``lax.scan`` (nothing is timed per call there).
"""

from __future__ import annotations

import functools
import json
import logging
import time
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxfml.cfd.batching import vmap_members
from jaxfml.cfd.config import QOI_DT, CylinderConfig, check_re
from jaxfml.cfd.developed import check_health, developed_state, developed_states
from jaxfml.cfd.diagnostics import vorticity_window
from jaxfml.cfd.solver import make_interval
from jaxfml.control.baselines import zero_controller
from jaxfml.control.env import initial_state, push, window_length
from jaxfml.data.generate import SEGMENT, from_start, healthy_intervals
from jaxfml.errors import ConfigError, RunFileError
from jaxfml.io import atomic_save_npz, atomic_write_json

log = logging.getLogger(__name__)


class LoopResult(NamedTuple):
    """Histories every 0.1, timings and vorticity snapshots of one closed-loop run.

    Attributes:
      t: [N] times after each interval (from the developed state).
      cd, cl, u: [N] coefficients after each interval and the control applied in it.
      controller_ms, cfd_ms: [N] wall time of each controller call and CFD interval.
      snap_t: [S] snapshot times; snap_x [X], snap_y [Y]: cell-corner coordinates of the
        near-wake window; snap_w: [S, X, Y] vorticity there.
    """

    t: np.ndarray
    cd: np.ndarray
    cl: np.ndarray
    u: np.ndarray
    controller_ms: np.ndarray
    cfd_ms: np.ndarray
    snap_t: np.ndarray
    snap_x: np.ndarray
    snap_y: np.ndarray
    snap_w: np.ndarray


def run_closed_loop(cfd: CylinderConfig, re: float, controller: Callable, ctrl_params,
                    n_m: int, t_end: float = 200.0, plan0=None, snapshot_times=(),
                    cache_dir="runs/cache", progress: bool = True,
                    spin_up: dict | None = None, phase: float = 0.0) -> LoopResult:
    """Runs the CFD for ``t_end`` from the developed state at ``re`` with ``controller``.

    Args:
      controller: ``controller(ctrl_params, qoi: EnvState, plan) -> (u_n, plan)``; it is
        jitted here and sees the QoI history only.
      n_m: memory of the controller's model (length of the control history it needs).
      plan0: initial controller carry (MPC warm start), or None.
      snapshot_times: times (from the developed state) at which vorticity is kept.
      spin_up: keyword arguments of the spin-up to the developed state (``t_min``, ...).
      phase: time the flow runs on uncontrolled from the developed state before control
        starts (another shedding phase to start from); times and histories count from the
        start of control, and the controller's QoI history covers the uncontrolled part.

    Raises:
      DivergenceError: naming the interval where the flow broke.
      ConfigError: the controller answered NaN or |u| > 1 (the jets are never set to it).
    """
    check_re(re, cfd)
    if not (np.isfinite(phase) and phase >= 0):
        raise ConfigError(f"phase must be finite and >= 0, got {phase}")
    flow, hist = developed_state(cfd, re, cache_dir=cache_dir, progress=progress,
                                 **(spin_up or {}))
    qoi = initial_state(jnp.asarray(hist), n_m)
    re_j = jnp.float32(re)
    plan = jnp.zeros(1) if plan0 is None else jnp.asarray(plan0)
    # Compiled ahead of the timed loop; a compiled executable refuses (rather than silently
    # recompiles for) an argument of another shape or dtype, so every call below is warm.
    ctrl = jax.jit(controller).lower(ctrl_params, qoi, plan).compile()
    u_spec = jax.eval_shape(controller, ctrl_params, qoi, plan)[0]
    interval = jax.jit(make_interval(cfd)).lower(flow, u_spec, re_j).compile()
    for _ in range(int(round(phase / QOI_DT))):
        flow, sample = interval(flow, jnp.zeros((), u_spec.dtype), re_j)
        check_health(jax.tree_util.tree_map(lambda x: np.asarray(x)[None], sample),
                     float(flow.time) - QOI_DT)
        qoi = push(qoi, jnp.stack([sample.cd, sample.cl]), jnp.zeros((), u_spec.dtype))
    qoi = qoi._replace(t=jnp.zeros_like(qoi.t))
    n = int(round(t_end / QOI_DT))
    out = {k: np.zeros(n) for k in ("cd", "cl", "u", "controller_ms", "cfd_ms")}
    snaps, want = [], {int(round(s / QOI_DT)) for s in snapshot_times}
    t0 = float(flow.time)
    for k in tqdm(range(n), desc=f"closed loop Re={re:g}", disable=not progress, unit="dt"):
        tic = time.perf_counter()
        u, plan = ctrl(ctrl_params, qoi, plan)
        u_now = float(u)  # waits for the controller
        toc = time.perf_counter()
        if not (np.isfinite(u_now) and abs(u_now) <= 1.0 + 1e-6):
            raise ConfigError(f"controller answered u = {u_now} at t = {(k * QOI_DT):.1f} "
                              "after the developed state; need a finite |u| <= 1")
        flow, sample = interval(flow, u, re_j)
        cd = float(sample.cd)  # blocks until the interval is done
        out["cfd_ms"][k] = 1e3 * (time.perf_counter() - toc)
        out["controller_ms"][k] = 1e3 * (toc - tic)
        check_health(jax.tree_util.tree_map(lambda x: np.asarray(x)[None], sample),
                     t0 + k * QOI_DT)
        qoi = push(qoi, jnp.stack([sample.cd, sample.cl]), u)
        out["cd"][k], out["cl"][k], out["u"][k] = cd, float(sample.cl), u_now
        if k + 1 in want:
            snaps.append(((k + 1) * QOI_DT, *vorticity_window(cfd, flow)))
    x, y = (snaps[0][1], snaps[0][2]) if snaps else (np.zeros(0), np.zeros(0))
    w = np.stack([s[3] for s in snaps]) if snaps else np.zeros((0, x.size, y.size))
    return LoopResult(QOI_DT * (1 + np.arange(n)), out["cd"], out["cl"], out["u"],
                      out["controller_ms"], out["cfd_ms"],
                      np.asarray([s[0] for s in snaps]), x, y, w.astype(np.float32))


def summarize(res: LoopResult, baseline: LoopResult | None, last: float = 100.0) -> dict:
    """Mean C_D over the last ``last`` time units, reduction against ``baseline``, C_L rms,
    mean |u| and the controller latency beside the CFD interval time."""
    k = int(round(last / QOI_DT))
    cd = float(res.cd[-k:].mean())
    row = {"cd_mean": cd, "cl_rms": float(np.sqrt(np.mean(res.cl[-k:] ** 2))),
           "u_abs": float(np.abs(res.u[-k:]).mean()),
           "u_saturated": float(np.mean(np.abs(res.u[-k:]) > 0.95)),
           "controller_p50_ms": float(np.median(res.controller_ms)),
           "controller_p99_ms": float(np.percentile(res.controller_ms, 99)),
           "cfd_interval_ms": float(np.median(res.cfd_ms)), "last": last}
    row["latency_ratio"] = row["controller_p50_ms"] / row["cfd_interval_ms"]
    if baseline is not None:
        row["drag_reduction_pct"] = 100.0 * (1.0 - cd / float(baseline.cd[-k:].mean()))
    return row


def save_run(path, res: LoopResult, setup: dict) -> Path:
    """Writes one run (arrays + its ``setup`` as JSON) atomically."""
    return atomic_save_npz(path, setup=np.asarray(json.dumps(setup, sort_keys=True)),
                           **res._asdict())


_LOCATION_OF = {"fml_dir": "fml_digest", "ppo_dir": "ppo_digest",
                "ppo_residual_dir": "ppo_residual_digest"}
"""Setup entries that say where a model lived, and the entry that says what it was."""


def _moved(key: str, stored: dict, want: dict) -> bool:
    """Whether ``key`` differs only because the same model (same content digest) was read
    from another folder: a run is keyed by what its models are, not where they live."""
    what = _LOCATION_OF.get(key)
    return what is not None and what in want and stored.get(what) == want[what]


def load_run(path, setup: dict | None = None) -> LoopResult:
    """Reads a run written by :func:`save_run`.

    Raises:
      RunFileError: unreadable file, or ``setup`` given and different from the stored one
        (a model or policy of the same content read from another folder is the same).
    """
    try:
        with np.load(path) as z:
            stored = json.loads(str(z["setup"]))
            res = LoopResult(*(np.asarray(z[f]) for f in LoopResult._fields))
    except Exception as exc:
        raise RunFileError(f"cannot read closed-loop run {path}: {exc}") from exc
    if setup is None:
        return res
    want = json.loads(json.dumps(setup, sort_keys=True))
    diff = sorted(k for k in set(stored) | set(want)
                  if stored.get(k) != want.get(k) and not _moved(k, stored, want))
    if diff:
        raise RunFileError(f"{path} was made with another setup (differs in {', '.join(diff)}): "
                          "delete it to rerun, or write to another --out folder")
    return res


def _set_aside(path: Path, why: Exception) -> Path:
    """Renames the run ``path`` to ``<name>.stale-<k>.npz``, the first free k, and says so."""
    k = 1
    while (dest := path.with_name(f"{path.stem}.stale-{k}.npz")).exists():
        k += 1
    path.rename(dest)
    log.warning("set aside %s as %s: %s", path.name, dest.name, why)
    return dest


def score_window(t_end: float) -> float:
    """Time units at the end of a closed-loop run that its scores average over: the last
    100, or the second half of a shorter run (the first is the transient)."""
    return min(100.0, t_end / 2)


def run_comparison(cfd: CylinderConfig, re: float, controllers: dict, n_m: int, out,
                   t_end: float = 200.0, cache_dir="runs/cache", progress: bool = True,
                   spin_up: dict | None = None, info: dict | None = None,
                   surrogate: dict | Callable[[], dict] | None = None, phase: float = 0.0,
                   run_info: dict | None = None, set_aside_stale: bool = False,
                   anchored: Callable[[dict], tuple[float, dict]] | None = None) -> dict:
    """The uncontrolled baseline and each controller from the same developed state.

    Args:
      controllers: {name: (controller, plan0, ctrl_params)}; "baseline" is added first.
      out: folder of ``<name>.npz`` per run and ``results.json``; a run already there with
        the same setup is loaded instead of rerun, so an interrupted comparison resumes.
      info: extra metadata for ``results.json`` and every run's setup (model folders,
        preset, ...).
      surrogate: {name: drag reduction in percent the controller's own surrogate predicts}
        (``"zero"`` for the baseline), kept in ``results.json`` beside the CFD's; or a
        function returning it, called once the runs are done.
      phase: uncontrolled time after the developed state before every run starts
        (:func:`run_closed_loop`); part of each run's setup when it is not 0.
      run_info: {name: metadata of that run only} (the folder and digest of a policy only
        it uses), added to its setup and to ``results.json``.
      anchored: ``anchored(results) -> (window_t, {name: reduction in percent})`` from the
        finished runs ({name: LoopResult}): the surrogate re-anchored on each run's own
        states every ``window_t`` (:func:`jaxfml.control.evaluate.make_anchored_prediction`),
        kept in ``results.json`` as ``anchored_window_t`` and ``anchored_reduction_pct``.
      set_aside_stale: a stored run made with another setup, or unreadable, is renamed to
        ``<name>.stale-<k>.npz`` (the first free k) and redone; by default it stops the
        comparison (:class:`RunFileError`).

    Returns:
      {name: summary row} (see :func:`summarize`, over :func:`score_window`).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    zero, zero_plan = zero_controller()
    runs = {"baseline": (zero, zero_plan, None), **controllers}
    last = score_window(t_end)
    results, table = {}, {}
    for name, (ctrl, plan0, cp) in runs.items():
        setup = {"re": float(re), "t_end": float(t_end), "cfd": cfd.key(), "run": name,
                 "n_m": int(n_m), **({"phase": float(phase)} if phase else {}),
                 **(info or {}), **(run_info or {}).get(name, {})}
        path = out / f"{name}.npz"
        if path.exists():
            try:
                results[name] = load_run(path, setup)
            except RunFileError as exc:
                if not set_aside_stale:
                    raise
                _set_aside(path, exc)
        if name not in results:
            results[name] = run_closed_loop(cfd, re, ctrl, cp, n_m, t_end=t_end, plan0=plan0,
                                            snapshot_times=(t_end / 2, t_end),
                                            cache_dir=cache_dir, progress=progress,
                                            spin_up=spin_up, phase=phase)
            save_run(path, results[name], setup)
        table[name] = summarize(results[name], results["baseline"], last=last)
    if callable(surrogate):
        surrogate = surrogate()
    anchor = {}
    if anchored is not None:
        window_t, pct = anchored(results)
        anchor = {"anchored_window_t": float(window_t), "anchored_reduction_pct": pct}
    atomic_write_json(out / "results.json", {"re": float(re), "t_end": float(t_end),
                                             "phase": float(phase),
                                             "cfd": cfd.to_dict(), "runs": table,
                                             "surrogate_reduction_pct": surrogate or {},
                                             **anchor,
                                             **({"run_info": run_info} if run_info else {}),
                                             **(info or {})})
    return table


@functools.lru_cache(maxsize=16)
def make_batched_loop(cfd: CylinderConfig, controller: Callable) -> Callable:
    """Returns ``run(flow, qoi, plan, seg, ctrl_params, re) -> (flow, qoi, plan, samples,
    u)``, jitted and vmapped over a batch (``ctrl_params`` shared by every member; in
    chunks on a CPU, :func:`jaxfml.cfd.batching.vmap_members`).

    Each interval: u_c = controller(ctrl_params, qoi, plan), u = active * clip(u_c + eps,
    -1, 1), the CFD advances 0.1 with u and (C_D, C_L, u) are pushed onto ``qoi``, so the
    controller's history holds the applied control, noise included. ``seg = (eps [B, S],
    active [B, S])``; ``active = 0`` runs the flow uncontrolled (a start phase). Cached
    per (config, controller): a worker running one member after another reuses the
    compiled loop.
    """
    interval = make_interval(cfd)

    def run(flow, qoi, plan, seg, cp, re):
        def body(c, x):
            fl, q, p = c
            eps, active = x
            u_c, p = controller(cp, q, p)
            u = active * jnp.clip(u_c + eps, -1.0, 1.0)
            fl, sample = interval(fl, u, re)
            q = push(q, jnp.stack([sample.cd, sample.cl]), u)
            return (fl, q, p), (sample, u)

        (flow, qoi, plan), (samples, u) = jax.lax.scan(body, (flow, qoi, plan), seg)
        return flow, qoi, plan, samples, u

    return jax.jit(vmap_members(run, cfd.cells, in_axes=(0, 0, 0, 0, None, 0)))


def controlled_runs(cfd: CylinderConfig, controller: Callable, plan0, ctrl_params, n_m: int,
                    res, k_phase, noise, cache_dir="runs/cache", spin_up: dict | None = None,
                    progress: bool = False, total: int | None = None) -> dict:
    """A batch of closed-loop CFD runs from the developed states at ``res``.

    Member i runs ``k_phase[i]`` uncontrolled intervals, then ``N`` controlled ones with
    u_n = clip(controller + noise[i, n], -1, 1).

    Args:
      res: [B] Reynolds numbers; k_phase: [B] uncontrolled intervals before control;
      noise: [B, N] exploration noise added to each controlled interval's u.
      total: intervals the batch runs (at least max(k_phase) + N, the default): one length
        for batches of different phases keeps them on one compiled segment loop.

    Returns:
      {"V": [B', N + 1, 2] (C_D, C_L) from the start of control, "u": [B', N] applied
      controls, "keep": [B'] members kept, "failed": members that diverged (reported and
      left out), "wall_s": CFD and controller time including compilation}.
    """
    res, k_phase = np.asarray(res, np.float64), np.asarray(k_phase, int)
    noise = np.asarray(noise, np.float32)
    b, n = noise.shape
    tic = time.perf_counter()
    flow, hist, _ = developed_states(cfd, res, cache_dir=cache_dir, progress=progress,
                                     **(spin_up or {}))
    w = window_length(n_m)
    qoi = jax.tree_util.tree_map(lambda *x: jnp.stack(x),
                                 *[initial_state(jnp.asarray(h[-w:], jnp.float32), n_m)
                                   for h in hist])
    plan = jnp.broadcast_to(jnp.asarray(plan0), (b, *np.shape(plan0)))
    total = int(k_phase.max()) + n if total is None else int(total)
    if total < int(k_phase.max()) + n:
        raise ConfigError(f"total = {total} intervals is shorter than max(k_phase) + N = "
                          f"{int(k_phase.max()) + n}")
    ends = k_phase + n
    eps, active = np.zeros((b, total), np.float32), np.zeros((b, total), np.float32)
    for i, k in enumerate(k_phase):
        eps[i, k:k + n], active[i, k:k + n] = noise[i], 1.0
    run = make_batched_loop(cfd, controller)
    re_j = jnp.asarray(res, jnp.float32)
    rec = [np.stack([h[-1] for h in hist])[:, None, :]]
    applied, bad = [], np.zeros(b, bool)
    for s0 in tqdm(range(0, total, SEGMENT), desc="controlled runs", disable=not progress):
        seg = (jnp.asarray(eps[:, s0:s0 + SEGMENT]), jnp.asarray(active[:, s0:s0 + SEGMENT]))
        flow, qoi, plan, samples, u = run(flow, qoi, plan, seg, ctrl_params, re_j)
        # A member's health counts up to the end of its own record only: the intervals a
        # batch runs past it (to max(k) + N, or a padded total) are never kept.
        t = s0 + np.arange(np.shape(samples.cd)[1])
        bad |= np.any(~healthy_intervals(samples) & (t < ends[:, None]), axis=1)
        rec.append(np.stack([np.asarray(samples.cd), np.asarray(samples.cl)], axis=-1))
        applied.append(np.asarray(u))
    for i in np.nonzero(bad)[0]:
        log.warning("controlled run %d (Re = %.2f) diverged; left out", i, res[i])
    keep = np.nonzero(~bad)[0]
    V, u = from_start(np.concatenate(rec, axis=1), np.concatenate(applied, axis=1), k_phase,
                      n, keep)
    return {"V": V, "u": u, "keep": keep, "failed": np.nonzero(bad)[0],
            "wall_s": time.perf_counter() - tic}
