"""Open-loop optimal forcing on the CFD itself: what the two jets can reach at best.

From a developed state, Adam (optax) minimises over a whole control sequence the
controllers' cost on the true solver, differentiated through it
(:mod:`jaxfml.cfd.adjoint`, rematerialised per interval):

    J(a) = <C_D> + w_L |<C_L>| over the N intervals of the horizon,
    u_n = 0.5 u_{n-1} + 0.5 a_n (u_{-1} = 0),  a_n = tanh(z_n),

the same action smoothing (eq. 4.9) and bounds as PPO and the lift laws, so the optimum
is one any of the feedback controllers could in principle produce from that start. It
knows the future of the flow, which no feedback controller does: it is a reference, an
upper bound for the controllers over the same horizon from the same start, not a
controller.

The optimisation resumes: after every iteration the iterate, Adam's state and the
history are written atomically.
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
import optax
from tqdm.auto import tqdm

from jaxfml.cfd import adjoint
from jaxfml.cfd.config import QOI_DT, CylinderConfig
from jaxfml.cfd.solver import jitted_trajectory
from jaxfml.control.cost import W_LIFT
from jaxfml.control.env import SMOOTHING
from jaxfml.errors import ConfigError, RunFileError
from jaxfml.io import atomic_save_npz, atomic_write_json, atomic_write_text

FORMAT = "jaxfml.optimal.v1"


@dataclasses.dataclass(frozen=True)
class OptimalConfig:
    """Attributes:
      horizon: time units optimised over (N = horizon / 0.1 controls).
      iters: Adam iterations.
      lr: Adam learning rate on z.
      w_lift: w_L in J.
      remat: rematerialisation of the gradient (:data:`jaxfml.cfd.adjoint.REMAT`).
    """

    horizon: float = 20.0
    iters: int = 40
    lr: float = 0.1
    w_lift: float = W_LIFT
    remat: str = adjoint.DEFAULT

    def __post_init__(self):
        n = self.horizon / QOI_DT
        if not (np.isfinite(n) and n >= 1 and abs(n - round(n)) < 1e-6):
            raise ConfigError(f"horizon must be a positive multiple of {QOI_DT}, got "
                              f"{self.horizon}")
        if self.iters < 1 or not (np.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"need iters >= 1 and lr > 0: {self}")
        if self.remat not in adjoint.REMAT:
            raise ConfigError(f"unknown remat {self.remat!r}")

    @property
    def n(self) -> int:
        return int(round(self.horizon / QOI_DT))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def smoothed(z: jnp.ndarray, u_prev=0.0) -> jnp.ndarray:
    """u [N] from the unconstrained z [N]: a = tanh(z), u_n = (1 - alpha) u_{n-1} +
    alpha a_n with alpha = 0.5 from u_{-1} = ``u_prev`` (inside [-1, 1] when it is)."""
    a = jnp.tanh(z)
    _, u = jax.lax.scan(lambda prev, an: ((1 - SMOOTHING) * prev + SMOOTHING * an,) * 2,
                        jnp.asarray(u_prev, z.dtype), a)
    return u


def make_problem(cfd: CylinderConfig, cfg: OptimalConfig):
    """Returns ``(step(z, opt_state, state, re, u_prev=0) -> (z, opt_state, J, |grad|),
    init(z))``, one jitted Adam iteration on J(smoothed(z, u_prev)) from ``state``
    (compiled once per grid and setting: ``iters`` does not enter it; the receding-horizon
    MPC of :mod:`jaxfml.control.cfd_mpc` iterates the same step)."""
    return adam_step(cfd, cfg.lr, cfg.w_lift, cfg.remat)


@functools.lru_cache(maxsize=None)
def adam_step(cfd: CylinderConfig, lr: float, w_lift: float, remat: str):
    """``(step, init)`` of :func:`make_problem` for these settings (cached)."""
    objective = adjoint.make_objective(cfd, w_lift, remat)
    opt = optax.adam(lr)

    def loss(z, state, re, u_prev):
        return objective(smoothed(z, u_prev), state, re)

    @jax.jit
    def step(z, opt_state, state, re, u_prev=0.0):
        j, g = jax.value_and_grad(loss)(z, state, re, u_prev)
        up, opt_state = opt.update(g, opt_state, z)
        return optax.apply_updates(z, up), opt_state, j, jnp.linalg.norm(g)

    return step, opt.init


def _save(path, z, opt_state, hist, setup) -> None:
    leaves = jax.tree_util.tree_leaves(opt_state)
    atomic_save_npz(path, z=np.asarray(z), setup=np.asarray(json.dumps(setup, sort_keys=True)),
                    **{f"opt{i}": np.asarray(x) for i, x in enumerate(leaves)},
                    **{k: np.asarray(v) for k, v in hist.items()})


def _load(path, like_opt, setup):
    try:
        with np.load(path) as f:
            stored = json.loads(str(f["setup"]))
            z = jnp.asarray(f["z"])
            treedef = jax.tree_util.tree_structure(like_opt)
            n = treedef.num_leaves
            opt_state = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(f[f"opt{i}"])
                                                                for i in range(n)])
            hist = {k: f[k].tolist() for k in ("j", "grad_norm", "best_z_iter", "wall_s")}
            best_z = jnp.asarray(f["best_z"])
    except Exception as exc:
        raise RunFileError(f"cannot read optimisation state {path}: {exc}; delete it") from exc
    if stored != json.loads(json.dumps(setup, sort_keys=True)):
        raise RunFileError(f"{path} was made with another setup; delete it or use another "
                           "--out folder")
    return z, opt_state, hist, best_z


def optimise(cfd: CylinderConfig, state, re: float, cfg: OptimalConfig, out,
             setup: dict | None = None, progress: bool = True) -> dict:
    """Runs (or resumes) the optimisation from ``state`` at ``re``; writes
    ``out/optimal.npz`` (iterate, Adam state, history, best z), then ``out/optimal.json``
    with the best run's (C_D, C_L, u), the uncontrolled run over the same horizon and the
    drag reduction, and ``out/convergence.png``.

    Returns:
      the ``optimal.json`` record.
    """
    out = Path(out)
    setup = {"format": FORMAT, "re": float(re), "cfd": cfd.key(),
             **{k: v for k, v in cfg.to_dict().items() if k != "iters"}, **(setup or {})}
    step, init = make_problem(cfd, cfg)
    re_j = jnp.float32(re)
    z = jnp.zeros(cfg.n, jnp.float32)
    opt_state = init(z)
    hist = {"j": [], "grad_norm": [], "best_z_iter": [], "wall_s": []}
    best_z = z
    path = out / "optimal.npz"
    if path.exists():
        z, opt_state, hist, best_z = _load(path, opt_state, setup)
    bar = tqdm(total=cfg.iters, initial=len(hist["j"]), desc=f"optimal forcing Re={re:g}",
               disable=not progress, unit="iter")
    while len(hist["j"]) < cfg.iters:
        tic = time.perf_counter()
        z_new, opt_state, j, gn = step(z, opt_state, state, re_j)
        j = float(j)
        if not np.isfinite(j):
            raise ConfigError(f"J is {j} at iteration {len(hist['j'])}; lower lr")
        if not hist["j"] or j < min(hist["j"]):
            best_z = z  # J was evaluated at z, before the update
            hist["best_z_iter"] = [len(hist["j"])]
        hist["j"].append(j)
        hist["grad_norm"].append(float(gn))
        hist["wall_s"].append(time.perf_counter() - tic)
        z = z_new
        _save(path, z, opt_state, {**hist, "best_z": np.asarray(best_z)}, setup)
        bar.update(1)
        bar.set_postfix(J=f"{j:.4f}")
    bar.close()
    traj = jitted_trajectory(cfd)
    u_best = smoothed(best_z)
    _, s_opt = traj(state, u_best, re_j)
    _, s_zero = traj(state, jnp.zeros(cfg.n, jnp.float32), re_j)
    cd_opt, cd_zero = float(np.mean(s_opt.cd)), float(np.mean(s_zero.cd))
    j_zero = cd_zero + cfg.w_lift * abs(float(np.mean(s_zero.cl)))
    rec = {**setup, "iters_done": len(hist["j"]), "j": hist["j"], "j_uncontrolled": j_zero,
           "j_best": min(hist["j"]),
           "grad_norm": hist["grad_norm"], "wall_s_per_iter": float(np.median(hist["wall_s"])),
           "best_iter": int(hist["best_z_iter"][0]), "cd_mean": cd_opt,
           "cd_mean_uncontrolled": cd_zero, "drag_reduction_pct": 100 * (1 - cd_opt / cd_zero),
           "cd": np.asarray(s_opt.cd).tolist(), "cl": np.asarray(s_opt.cl).tolist(),
           "u": np.asarray(u_best).tolist(), "cd_uncontrolled": np.asarray(s_zero.cd).tolist(),
           "cl_uncontrolled": np.asarray(s_zero.cl).tolist()}
    atomic_write_json(out / "optimal.json", rec)
    _figure(rec, out / "convergence.png")
    return rec


def read_forcing(path) -> np.ndarray:
    """The optimal forcing u* [N] float32 of an ``optimal.json`` written by :func:`optimise`
    (or of the folder holding it), for the data stage's ``optimal`` excitation.

    Raises:
      RunFileError: the file is missing, unreadable or holds no finite forcing in [-1, 1].
    """
    path = Path(path)
    path = path / "optimal.json" if path.is_dir() else path
    try:
        u = np.asarray(json.loads(path.read_text())["u"], np.float32)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise RunFileError(f"cannot read an optimal forcing from {path}: {exc}") from exc
    if u.ndim != 1 or not len(u) or not np.all(np.isfinite(u)) or np.abs(u).max() > 1.0:
        raise RunFileError(f"{path}: the forcing u must be a non-empty list of finite "
                           "values in [-1, 1]")
    return u


def _figure(rec: dict, path) -> None:
    """J against iteration; the optimal u(t), C_D(t) and C_L(t) beside the uncontrolled."""
    from jaxfml.plotting import plt, save

    t = QOI_DT * (1 + np.arange(len(rec["cd"])))
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.4))
    ax[0].plot(np.arange(len(rec["j"])), rec["j"], "o-", ms=3)
    ax[0].set_xlabel("Adam iteration")
    ax[0].set_ylabel("J on the CFD")
    ax[1].plot(t, rec["cd_uncontrolled"], color="0.5", label="uncontrolled")
    ax[1].plot(t, rec["cd"], label=f"optimal ({rec['drag_reduction_pct']:.1f}%)")
    ax[1].set_xlabel("t")
    ax[1].set_ylabel("$C_D$")
    ax[1].legend(fontsize=7)
    ax[2].plot(t, rec["cl_uncontrolled"], color="0.5", label="$C_L$ uncontrolled")
    ax[2].plot(t, rec["cl"], label="$C_L$ optimal")
    ax[2].plot(t, rec["u"], "k", lw=0.8, label="u optimal")
    ax[2].set_xlabel("t")
    ax[2].legend(fontsize=7)
    fig.suptitle(f"open-loop optimal forcing, Re = {rec['re']:g}, T = {rec['horizon']:g}")
    save(fig, path)


def _j(run, n: int, w_lift: float) -> float:
    """J = <C_D> + w_L |<C_L>| over the first ``n`` intervals of a closed-loop run."""
    return float(run.cd[:n].mean()) + w_lift * abs(float(run.cl[:n].mean()))


def compare_table(recs: list[dict], control_dir, path) -> str:
    """Markdown table of each optimum beside the runs of a ``jaxfml control`` folder from
    the same developed state (phase 0, same grid), scored the same way: mean C_D over the
    first N intervals against the uncontrolled run's; written to ``path``.

    A control run made on another grid, or shorter than the horizon, is left out.
    """
    from jaxfml.closed_loop import load_run
    from jaxfml.report import case_folder

    head = ("| Re | T | run | J reduction over T | gap to the optimum | drag reduction over T |")
    lines = [head, "|---|---|---|---|---|---|"]
    for rec in recs:
        opt = 100 * (1 - rec["j_best"] / rec["j_uncontrolled"])
        lines.append(f"| {rec['re']:g} | {rec['horizon']:g} | open-loop optimum (CFD "
                     f"gradients, {rec['iters_done']} iterations) | **{opt:.1f}%** | - | "
                     f"{rec['drag_reduction_pct']:.1f}% |")
        folder = None if control_dir is None else case_folder(control_dir, rec["re"])
        if folder is None or not (folder / "baseline.npz").exists():
            continue
        n = int(round(rec["horizon"] / QOI_DT))
        runs = {p.stem: load_run(p) for p in sorted(folder.glob("*.npz"))}
        setups = {p.stem: json.loads(str(np.load(p)["setup"])) for p in folder.glob("*.npz")}
        base = runs.pop("baseline")
        if len(base.cd) < n or setups["baseline"]["cfd"] != rec["cfd"]:
            continue
        for name, run in runs.items():
            if len(run.cd) < n or setups[name]["cfd"] != rec["cfd"]:
                continue
            red_j = 100 * (1 - _j(run, n, rec["w_lift"]) / _j(base, n, rec["w_lift"]))
            red = 100 * (1 - float(run.cd[:n].mean()) / float(base.cd[:n].mean()))
            lines.append(f"| {rec['re']:g} | {rec['horizon']:g} | {name} | {red_j:.1f}% | "
                         f"{red_j - opt:+.1f} pts | {red:.1f}% |")
    text = "\n".join(lines) + "\n"
    atomic_write_text(path, text)
    return text
