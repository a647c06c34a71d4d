"""Developed shedding states: sudden start, run until stationary, save, reuse.

A developed state is keyed by the solver config, the spin-up settings
(:class:`SpinUpConfig`) and the Reynolds number, and stored as an
``.npz`` (flow arrays plus a JSON ``meta`` record with the config, Re, the package version
and the C_D / C_L history of the spin-up). Spin-up runs in chunks; after each healthy
chunk the batch is checkpointed atomically, so an interrupted run resumes where it stopped
and a diverging run keeps the last good state on disk.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

import jaxfml
from jaxfml.cfd import diagnostics
from jaxfml.cfd.config import QOI_DT, CylinderConfig, check_re
from jaxfml.cfd.solver import FlowState, Sample, initial_state, jitted_trajectory
from jaxfml.errors import ConfigError, DivergenceError, StateFileError
from jaxfml.io import atomic_save_npz

PERTURBATION = 0.3
"""Amplitude of the v-blob that triggers shedding (see :func:`initial_state`)."""


@dataclasses.dataclass(frozen=True)
class SpinUpConfig:
    """How a sudden start is run to developed shedding (part of the cache key, so two
    callers with different settings never share, or depend on the order of, a state).

    Attributes:
      t_min: never stop before this time.
      t_max: stop here even if not developed.
      chunk_time: simulated time per jitted call between checks and checkpoints (the last
        chunk is shortened so that no run goes past ``t_max``).
      n_periods, tol: the developed test (:func:`diagnostics.is_developed`).
    """

    t_min: float = 60.0
    t_max: float = 400.0
    chunk_time: float = 10.0
    n_periods: int = 5
    tol: float = 0.01

    def __post_init__(self):
        times = (self.t_min, self.t_max, self.chunk_time, self.tol)
        if not all(math.isfinite(x) for x in times) or min(times) < 0:
            raise ConfigError(f"spin-up times and tolerance must be finite and >= 0: {self}")
        if self.t_min > self.t_max or self.chunk_time < QOI_DT - 1e-9 or self.n_periods < 1:
            raise ConfigError(f"need t_min <= t_max, chunk_time >= {QOI_DT}, n_periods >= 1: "
                              f"{self}")

    def key(self) -> str:
        blob = json.dumps(dataclasses.asdict(self), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:8]


def check_health(samples: Sample, t_start, cfl_max: float = 1.0) -> None:
    """Raises :class:`DivergenceError` naming the first bad 0.1 interval.

    Args:
      samples: Sample with fields [T] or [B, T] for the intervals just run.
      t_start: time at the start of the first interval (scalar or [B]).
      cfl_max: Courant number regarded as a breach.
    """
    finite = np.asarray(samples.finite) & np.isfinite(np.asarray(samples.cd))
    cfl = np.nan_to_num(np.asarray(samples.cfl), nan=np.inf)
    bad = ~finite | (cfl > cfl_max)
    if not bad.any():
        return
    bad2 = bad.reshape(-1, bad.shape[-1])
    member = int(np.nonzero(bad2.any(axis=1))[0][0])
    k = int(np.argmax(bad2[member]))
    t0 = float(np.ravel(np.asarray(t_start))[member if np.ndim(t_start) else 0])
    t = t0 + k * QOI_DT
    why = "non-finite flow" if not finite.reshape(bad2.shape)[member, k] else (
        f"CFL {cfl.reshape(bad2.shape)[member, k]:.2f} > {cfl_max}")
    raise DivergenceError(f"simulation diverged ({why}) in the interval starting at "
                          f"t = {t:.1f} (batch member {member})", t)


def _meta(cfg: CylinderConfig, re: np.ndarray, history: np.ndarray, developed) -> str:
    return json.dumps({"kind": "jaxfml.flow_state", "version": jaxfml.__version__,
                       "config": cfg.to_dict(), "config_key": cfg.key(),
                       "re": np.asarray(re, float).tolist(), "qoi_dt": QOI_DT,
                       "developed": np.asarray(developed).tolist(),
                       "history_shape": list(history.shape)})


def save_state(path, cfg: CylinderConfig, state: FlowState, re, history: np.ndarray,
               developed) -> Path:
    """Atomically writes a (batched) state with its config, Re and QoI history [B, T, 2]."""
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]
    arrays = {f"leaf{i}": x for i, x in enumerate(leaves)}
    return atomic_save_npz(path, meta=np.array(_meta(cfg, re, history, developed)),
                           history=np.asarray(history, np.float32), **arrays)


def load_state(path, cfg: CylinderConfig, re=None):
    """Loads a state saved by :func:`save_state`, checking config and Re.

    Returns:
      (state, re [B], history [B, T, 2], developed [B]).

    Raises:
      StateFileError: unreadable file, or config / Re mismatch.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            history = f["history"]
            leaves = [f[f"leaf{i}"] for i in range(len(jax.tree_util.tree_leaves(
                initial_state(cfg))))]
    except Exception as exc:  # zipfile, KeyError, JSON and shape errors alike
        raise StateFileError(f"cannot read flow state {path}: {exc}") from exc
    if meta.get("kind") != "jaxfml.flow_state":
        raise StateFileError(f"{path} is not a jaxfml flow state")
    if meta["config"] != json.loads(json.dumps(cfg.to_dict())):
        raise StateFileError(f"{path} was made with another solver config "
                             f"(key {meta.get('config_key')}, expected {cfg.key()})")
    saved_re = np.asarray(meta["re"], float)
    if re is not None and not np.allclose(saved_re, np.atleast_1d(np.asarray(re, float))):
        raise StateFileError(f"{path} holds Re = {saved_re}, asked for {re}")
    expect = [x.shape for x in jax.tree_util.tree_leaves(initial_state(cfg))]
    if [x.shape[1:] for x in leaves] != expect:
        raise StateFileError(f"{path}: array shapes do not match the config grid")
    treedef = jax.tree_util.tree_structure(initial_state(cfg))
    state = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in leaves])
    return state, saved_re, history, np.asarray(meta["developed"], bool)


def _batched_initial(cfg: CylinderConfig, b: int) -> FlowState:
    s = initial_state(cfg, perturb=PERTURBATION)
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), s)


def spin_up(cfg: CylinderConfig, re, *, t_min: float = 60.0, t_max: float = 400.0,
            chunk_time: float = 10.0, n_periods: int = 5, tol: float = 0.01,
            checkpoint=None, progress: bool = True, return_extremes: bool = False):
    """Sudden start to developed shedding for a batch of Reynolds numbers (vmapped).

    Args:
      cfg: solver config.
      re: [B] Reynolds numbers (or a scalar).
      t_min: never stop before this time.
      t_max: stop here even if not developed (``developed`` then says False).
      chunk_time: simulated time per jitted call between checks and checkpoints.
      n_periods, tol: the developed test (:func:`diagnostics.is_developed`).
      checkpoint: optional path; written after every healthy chunk and resumed from.
      progress: show a progress bar.
      return_extremes: also return ([B] max Courant number, [B] max divergence) seen in
        the chunks run by this call.

    Returns:
      (state [B, ...], history [B, T, 2] of (C_D, C_L) every 0.1, developed [B]) and, if
      asked, the extremes.

    Raises:
      DivergenceError: naming the interval where the run broke; the checkpoint keeps the
        last good chunk.
    """
    SpinUpConfig(t_min, t_max, chunk_time, n_periods, tol)  # validates the settings
    re = np.atleast_1d(np.asarray(re, float))
    check_re(re, cfg)
    traj = jitted_trajectory(cfg, batched=True)
    n_chunk = int(round(chunk_time / QOI_DT))
    n_max = int(round(t_max / QOI_DT))
    state, history = None, np.zeros((len(re), 0, 2), np.float32)
    if checkpoint is not None and Path(checkpoint).exists():
        state, _, history, _ = load_state(checkpoint, cfg, re)
    if state is None:
        state = _batched_initial(cfg, len(re))
    re_j = jnp.asarray(re, jnp.float32)
    developed = np.zeros(len(re), bool)
    max_cfl, max_div = np.zeros(len(re)), np.zeros(len(re))
    bar = tqdm(total=t_max, initial=history.shape[1] * QOI_DT, unit="t", disable=not progress,
               desc=f"spin-up Re={np.array2string(re, precision=1)}")
    while history.shape[1] < n_max:
        t0 = np.asarray(state.time)
        n = min(n_chunk, n_max - history.shape[1])
        new_state, samples = traj(state, jnp.zeros((len(re), n), jnp.float32), re_j)
        try:
            check_health(samples, t0)
        except DivergenceError as err:
            raise DivergenceError(str(err), err.time,
                                  Path(checkpoint) if checkpoint and Path(checkpoint).exists()
                                  else None) from None
        state = new_state
        max_cfl = np.maximum(max_cfl, np.asarray(samples.cfl).max(axis=1))
        max_div = np.maximum(max_div, np.asarray(samples.max_div).max(axis=1))
        history = np.concatenate(
            [history, np.stack([np.asarray(samples.cd), np.asarray(samples.cl)], -1)], axis=1)
        bar.update(n * QOI_DT)
        developed = np.array([diagnostics.is_developed(h[:, 0], h[:, 1], QOI_DT, n_periods, tol)
                              for h in history])
        if checkpoint is not None:
            save_state(checkpoint, cfg, state, re, history, developed)
        if developed.all() and history.shape[1] * QOI_DT >= t_min - 1e-6:
            break
    bar.close()
    if return_extremes:
        return state, history, developed, (max_cfl, max_div)
    return state, history, developed


def cache_path(cache_dir, cfg: CylinderConfig, re: float,
               spin: SpinUpConfig = SpinUpConfig()) -> Path:
    return Path(cache_dir) / f"developed_{cfg.key()}_{spin.key()}_re{float(re):.3f}.npz"


def developed_states(cfg: CylinderConfig, re, cache_dir="runs/cache", progress=True, **kw):
    """Developed states for [B] Reynolds numbers, loaded from ``cache_dir`` or spun up
    (the missing ones together, vmapped) and saved there.

    Args:
      kw: spin-up settings (the fields of :class:`SpinUpConfig`); they are part of the
        cache key.

    Returns:
      (state [B, ...], history list of [T_b, 2] arrays, developed [B]).
    """
    spin = SpinUpConfig(**kw)
    kw = dataclasses.asdict(spin)
    re = np.atleast_1d(np.asarray(re, float))
    check_re(re, cfg)
    paths = [cache_path(cache_dir, cfg, r, spin) for r in re]
    missing = list({p: i for i, p in reversed(list(enumerate(paths))) if not p.exists()}
                   .values())  # one spin-up per distinct Re
    if missing:
        tag = hashlib.sha256(np.asarray(re[missing], np.float64).tobytes()).hexdigest()[:8]
        partial = Path(cache_dir) / f"spinup_{cfg.key()}_{spin.key()}_{tag}.npz"
        st, hist, dev = spin_up(cfg, re[missing], checkpoint=partial, progress=progress, **kw)
        for j, i in enumerate(missing):
            one = jax.tree_util.tree_map(lambda x, j=j: x[j:j + 1], st)
            save_state(paths[i], cfg, one, re[i:i + 1], hist[j:j + 1], dev[j:j + 1])
        partial.unlink(missing_ok=True)
    loaded = [load_state(p, cfg, r) for p, r in zip(paths, re, strict=True)]
    state = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *[x[0] for x in loaded])
    return state, [x[2][0] for x in loaded], np.concatenate([x[3] for x in loaded])


def developed_state(cfg: CylinderConfig, re: float, cache_dir="runs/cache", progress=True,
                    **kw):
    """The developed state at one ``re`` (:func:`developed_states` without the batch axis).

    Returns:
      (state, history [T, 2] of the spin-up).
    """
    state, hist, _ = developed_states(cfg, [re], cache_dir=cache_dir, progress=progress, **kw)
    return jax.tree_util.tree_map(lambda x: x[0], state), hist[0]
