"""The CFD itself as an environment of the protocol of :mod:`jaxfml.control.env`.

``reset(params, key) -> CFDState`` picks one of the start states in ``params`` (developed
flows at given Re and shedding phases, with the QoI histories that led to them);
``step(params, state, action)`` applies the action smoothing of eq. 4.9 and advances the
solver 0.1 with the jets held; ``step_control`` takes u as it is. Both are pure and
jittable and ``vmap`` over a batch of states (each carries its own Re), so one PPO
``make_train`` drives the surrogate and the CFD alike. The reward is the surrogate env's
-J(t_{n+1}) over the last 50 samples.

Observations: ``"qoi"`` (default) is the paper's s_n, the (C_D, C_L, u) history;
``"probes"`` is the pressure at the 151 probes of Rabault et al. (2019, J. Fluid Mech.
865) scaled to D = 1 (:data:`RABAULT_PROBES`), minus the pressure at the inflow centre
(the solver's pressure is defined up to a constant), for probe-based controllers.

The state is a pytree of arrays: :func:`save_state` / :func:`load_state` write it with
orbax, so an episode restored from disk continues exactly.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from jaxfml.cfd.config import QOI_DT, CylinderConfig
from jaxfml.cfd.developed import developed_states
from jaxfml.cfd.solver import FlowState, jitted_trajectory, make_interval
from jaxfml.control.cost import WINDOW, cost
from jaxfml.control.env import (
    EPISODE,
    Env,
    EnvState,
    initial_state,
    observe,
    push,
    smooth,
    window_length,
)
from jaxfml.errors import CheckpointError, ConfigError

OBSERVATIONS = ("qoi", "probes")


def _rabault_probes() -> np.ndarray:
    """[151, 2] probe positions of Rabault et al. (2019) in units of D (their D = 0.1):
    a 9 x 7 grid in the near wake, 4 x 4 beside the cylinder and two rings of 36 at
    r = 0.7 and 1.0 D."""
    wake = [(x, y) for x in (0.75, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5)
            for y in (-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5)]
    side = [(x, y) for x in (-0.25, 0.0, 0.25, 0.5) for y in (-1.5, -1.0, 1.0, 1.5)]
    ang = np.deg2rad(np.arange(0, 360, 10))
    rings = [(r * np.cos(a), r * np.sin(a)) for r in (0.7, 1.0) for a in ang]
    return np.asarray(wake + side + rings, np.float64)


RABAULT_PROBES = _rabault_probes()


class CFDParams(NamedTuple):
    """Arguments of the CFD environment (never closed over).

    Attributes:
      flows: FlowState batched over H start states.
      histories: [H, L, 2] the (C_D, C_L) samples (u = 0) that led to each start.
      re: [H] Reynolds number of each start.
    """

    flows: FlowState
    histories: jnp.ndarray
    re: jnp.ndarray


class CFDState(NamedTuple):
    """Flow, QoI history and Re of one episode."""

    flow: FlowState
    qoi: EnvState
    re: jnp.ndarray


def _probe_weights(cfd: CylinderConfig, points: np.ndarray):
    """Bilinear interpolation of cell-centred data at ``points`` [P, 2]: indices [P, 4]
    into the flattened field and weights [P, 4]."""
    m = cfd.mesh()
    xc, yc = m.xc, m.yc
    pts = np.asarray(points, np.float64)
    inside = ((pts[:, 0] >= xc[0]) & (pts[:, 0] <= xc[-1]) & (pts[:, 1] >= yc[0])
              & (pts[:, 1] <= yc[-1]))
    if not inside.all():
        raise ConfigError(f"probes {pts[~inside].tolist()} lie outside the domain")
    i = np.clip(np.searchsorted(xc, pts[:, 0]) - 1, 0, len(xc) - 2)
    j = np.clip(np.searchsorted(yc, pts[:, 1]) - 1, 0, len(yc) - 2)
    tx = (pts[:, 0] - xc[i]) / (xc[i + 1] - xc[i])
    ty = (pts[:, 1] - yc[j]) / (yc[j + 1] - yc[j])
    ny = len(yc)
    idx = np.stack([i * ny + j, (i + 1) * ny + j, i * ny + j + 1, (i + 1) * ny + j + 1], 1)
    w = np.stack([(1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty], 1)
    return jnp.asarray(idx), jnp.asarray(w, jnp.float32)


def make_cfd_env(cfd: CylinderConfig, n_m: int, observation: str = "qoi",
                 probes: np.ndarray = RABAULT_PROBES) -> Env:
    """The CFD on ``cfd`` as an :class:`~jaxfml.control.env.Env` with memory ``n_m``.

    Raises:
      ConfigError: an unknown observation, or probes outside the domain.
    """
    if observation not in OBSERVATIONS:
        raise ConfigError(f"unknown observation {observation!r}; choose from {OBSERVATIONS}")
    interval = make_interval(cfd)
    w = window_length(n_m)
    idx, wts = _probe_weights(cfd, np.vstack([probes, [[cfd.x_range[0] + 0.5, 0.0]]]))

    def reset(p: CFDParams, key) -> CFDState:
        i = jax.random.randint(key, (), 0, p.re.shape[0])
        flow = jax.tree_util.tree_map(lambda x: x[i], p.flows)
        return CFDState(flow, initial_state(p.histories[i, -w:], n_m), p.re[i])

    def step_control(p: CFDParams, s: CFDState, u_now):
        u_now = jnp.clip(u_now, -1.0, 1.0)
        flow, sample = interval(s.flow, u_now, s.re)
        qoi = push(s.qoi, jnp.stack([sample.cd, sample.cl]), u_now)
        return CFDState(flow, qoi, s.re), -cost(qoi.v_window[-WINDOW:]), qoi.t >= EPISODE

    def step(p: CFDParams, s: CFDState, action):
        return step_control(p, s, smooth(s.qoi.u_window[-1], action))

    def observe_probes(s: CFDState):
        vals = jnp.sum(s.flow.p.data.reshape(-1)[idx] * wts, axis=1)
        return vals[:-1] - vals[-1]

    if observation == "qoi":
        obs, size = (lambda s: observe(s.qoi, n_m)), 3 * n_m + 2
    else:
        obs, size = observe_probes, len(probes)
    return Env(reset, step, obs, n_m, size, step_control)


def cfd_env_params(cfd: CylinderConfig, reynolds, phases=(0.0,), cache_dir="runs/cache",
                   spin_up: dict | None = None, progress: bool = False) -> CFDParams:
    """Start states at every Re and shedding phase: the developed state (cached), run on
    uncontrolled for each ``phase`` (time units), with the history that led there.

    Returns:
      CFDParams with H = len(reynolds) * len(phases) starts, Re-major.
    """
    res = np.asarray(reynolds, np.float64).reshape(-1)
    flows, hist, _ = developed_states(cfd, res, cache_dir=cache_dir, progress=progress,
                                      **(spin_up or {}))
    n_hist = min(h.shape[0] for h in hist)
    steps = [int(round(ph / QOI_DT)) for ph in phases]
    if min(steps) < 0:
        raise ConfigError(f"phases must be >= 0, got {phases}")
    traj = jitted_trajectory(cfd)
    out_f, out_h, out_re = [], [], []
    for b, re in enumerate(res):
        flow = jax.tree_util.tree_map(lambda x, b=b: x[b], flows)
        h = np.asarray(hist[b][-n_hist:], np.float32)
        for k in steps:
            f, hh = flow, h
            if k:
                f, s = traj(flow, jnp.zeros(k, jnp.float32), jnp.float32(re))
                new = np.stack([np.asarray(s.cd), np.asarray(s.cl)], -1)
                hh = np.concatenate([h, new])[-n_hist:]
            out_f.append(f)
            out_h.append(hh)
            out_re.append(re)
    return CFDParams(jax.tree_util.tree_map(lambda *x: jnp.stack(x), *out_f),
                     jnp.asarray(np.stack(out_h)), jnp.asarray(out_re, jnp.float32))


def qoi_scaling(histories, n_m: int, u_std: float = 1 / np.sqrt(3)):
    """Shift and scale [3 n_M + 2] of the ``"qoi"`` observation for a policy trained on the
    CFD without a flow map: the mean and standard deviation of (C_D, C_L) over the start
    histories [H, L, 2], and u ~ U[-1, 1] (mean 0, std 1/sqrt(3)) for the controls."""
    h = np.asarray(histories, np.float64).reshape(-1, 2)
    vm, vs = h.mean(0), np.maximum(h.std(0), 1e-3)
    shift = np.concatenate([np.tile(vm, n_m + 1), np.zeros(n_m)])
    scale = np.concatenate([np.tile(vs, n_m + 1), np.full(n_m, u_std)])
    return shift.astype(np.float32), scale.astype(np.float32)


def save_state(path, state: CFDState) -> Path:
    """Writes an episode's state with orbax (``path`` is a folder, replaced)."""
    path = Path(path).absolute()
    ck = ocp.StandardCheckpointer()
    ck.save(path, state, force=True)
    ck.wait_until_finished()
    return path


def load_state(path, like: CFDState) -> CFDState:
    """Reads a state written by :func:`save_state`; ``like`` (any state of the same env,
    e.g. a fresh ``reset``) gives its structure.

    Raises:
      CheckpointError: missing, corrupted, or of another grid or memory.
    """
    try:
        tree = ocp.StandardCheckpointer().restore(
            Path(path).absolute(), jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, like))
    except Exception as exc:
        raise CheckpointError(f"cannot restore the CFD env state {path}: {exc}") from exc
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like),
                                        jax.tree_util.tree_leaves(tree))
