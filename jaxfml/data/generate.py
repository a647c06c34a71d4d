"""Training-data generation (paper section 3.2), resumable chunk by chunk.

For trajectory j: Re_j (fixed, ~ U(lo, hi), or tilted by ``re_tilt``), a phase offset
k_j ~ U{0..n_phase} and its control signal (a family of the config's excitation mixture,
:mod:`jaxfml.data.excitation`; the paper's u_j ~ U[-1, 1]^N by default) are drawn from
jax.random keys derived from fold_in(seed, j). The flow starts from the developed
uncontrolled state at Re_j, runs k_j uncontrolled intervals, then N controlled ones; we
keep V_0..V_N and the applied u_0..u_{N-1} from the start of control. Chunks whose
signals are all open loop run the controls as given; a chunk with a feedback member runs
every member through the closed-loop law of :class:`jaxfml.data.excitation.Signal`.
Chunks of trajectories run as one vmapped batch (sharded over the batch axis when several
devices exist) and are written whole, atomically; a rerun skips finished chunks, and a
trajectory that diverges is reported and left out, never written as NaN. On a CPU the
chunks may be shared among worker processes pinned to one core each
(:mod:`jaxfml.workers`).
"""

from __future__ import annotations

import collections
import functools
import json
import logging
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

import jaxfml
from jaxfml.cfd.batching import vmap_members
from jaxfml.cfd.config import CylinderConfig
from jaxfml.cfd.developed import developed_states
from jaxfml.cfd.solver import jitted_trajectory, make_interval
from jaxfml.data import excitation
from jaxfml.data.config import DataConfig
from jaxfml.data.dataset import (
    FORMAT,
    DatasetError,
    chunk_members,
    chunk_meta,
    read_chunk,
    read_config,
)
from jaxfml.io import atomic_save_npz, atomic_write_json
from jaxfml.workers import pinned_map, worker_count

log = logging.getLogger(__name__)

SEGMENT = 100
"""Intervals per jitted call (health is checked between calls)."""


def _draw_re(cfg: DataConfig, key) -> float:
    """Trajectory Re from ``key``: U(lo, hi) drawn as it always was when ``re_tilt`` is 0
    (data sets keep their trajectories), else the tilted density's inverse CDF."""
    lo, hi = cfg.re_range
    if cfg.re_tilt == 0:
        return float(jax.random.uniform(key, (), minval=lo, maxval=hi))
    return cfg.draw_re(float(jax.random.uniform(key, ())))


def plan(cfg: DataConfig, j: int):
    """Re, phase offset and control signal of trajectory ``j``.

    Returns:
      (re: float, k_phase: int, signal: :class:`jaxfml.data.excitation.Signal` whose
      ``offset`` [N_step] is the control itself for open-loop families).
    """
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), j)
    re_key, phase_key, control_key = jax.random.split(key, 3)
    lo, hi = cfg.re_range
    re = _draw_re(cfg, re_key) if hi > lo else lo
    if cfg.re_quantum > 0 and hi > lo:
        re = float(np.clip(np.round(re / cfg.re_quantum) * cfg.re_quantum, lo, hi))
    k = int(jax.random.randint(phase_key, (), 0, cfg.n_phase + 1))
    _, signal = excitation.draw(cfg.excitation, control_key, cfg.n_step)
    return re, k, signal


@functools.lru_cache(maxsize=None)
def jitted_law_trajectory(cfd: CylinderConfig, n_delay: int):
    """Cached jit of the batched closed-loop run ``run(state, carry, seg, law, re) ->
    (state, carry, samples, u)`` over one segment of intervals.

    ``carry = (u_prev [B], cl_hist [B, n_delay + 1])`` (the newest C_L first) passes
    between segments; ``seg = (offset [B, S], active [B, S])`` (u = 0 where not active,
    the uncontrolled phase offset); ``law = (gain [B], delay [B], smooth [B])``.
    """
    interval = make_interval(cfd)

    def run(state, carry, seg, law, re):
        gain, delay, smooth = law

        def body(c, x):
            st, u_prev, hist = c
            offset, active = x
            target = jnp.clip(offset - gain * hist[delay], -1.0, 1.0)
            u = active * (smooth * u_prev + (1.0 - smooth) * target)
            st, sample = interval(st, u, re)
            hist = jnp.concatenate([sample.cl[None], hist[:-1]])
            return (st, u, hist), (sample, u)

        (state, u_prev, hist), (samples, u) = jax.lax.scan(
            body, (state, *carry), (seg[0], seg[1]))
        return state, (u_prev, hist), samples, u

    return jax.jit(vmap_members(run, cfd.cells))


def _shard(tree, batch: int):
    """Places a batched pytree across devices along its leading axis, when possible."""
    devices = jax.devices()
    if len(devices) < 2 or batch % len(devices):
        return tree
    sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), tree)


def healthy_intervals(samples) -> np.ndarray:
    """[B, S] whether each interval of each member in ``samples`` (Sample fields [B, S])
    was finite and inside the CFL bound."""
    return (np.asarray(samples.finite) & np.isfinite(np.asarray(samples.cd))
            & (np.asarray(samples.cfl) <= 1.0))


def healthy(samples) -> np.ndarray:
    """[B] whether every interval of each member in ``samples`` was healthy
    (:func:`healthy_intervals`)."""
    return np.all(healthy_intervals(samples), axis=1)


def from_start(rec: np.ndarray, applied: np.ndarray, starts, n: int, keep):
    """The kept members' records from their start of control: (V [B', n + 1, 2] float32
    from ``rec`` [B, T + 1, 2], u [B', n] float32 from ``applied`` [B, T]), member i
    starting at ``starts[i]``."""
    if len(keep) == 0:
        return np.zeros((0, n + 1, 2), np.float32), np.zeros((0, n), np.float32)
    V = np.stack([rec[i, starts[i]:starts[i] + n + 1] for i in keep]).reshape(-1, n + 1, 2)
    u = np.stack([applied[i, starts[i]:starts[i] + n] for i in keep]).reshape(-1, n)
    return V.astype(np.float32), u.astype(np.float32)


def run_chunk(cfg: DataConfig, members: list[int], cache_dir, progress: bool = False) -> dict:
    """Simulates trajectories ``members`` together; returns the chunk's arrays."""
    plans = [plan(cfg, j) for j in members]
    res = np.array([p[0] for p in plans])
    state, hist, _ = developed_states(cfg.cfd, res, cache_dir=cache_dir, progress=progress,
                                      t_min=cfg.spin_up_t_min, t_max=cfg.spin_up_t_max)
    b, n, kmax = len(members), cfg.n_step, cfg.n_phase
    controls = np.zeros((b, kmax + n), np.float32)
    active = np.zeros((b, kmax + n), np.float32)
    for i, (_, k, sig) in enumerate(plans):
        controls[i, k:k + n] = sig.offset
        active[i, k:k + n] = 1.0
    open_loop = all(p[2].open_loop for p in plans)
    state = _shard(state, b)
    re_j = _shard(jnp.asarray(res, jnp.float32), b)
    if open_loop:
        traj = jitted_trajectory(cfg.cfd, batched=True)
    else:
        n_delay = excitation.max_delay(cfg.excitation)
        law_run = jitted_law_trajectory(cfg.cfd, n_delay)
        law = tuple(_shard(jnp.asarray([getattr(p[2], f) for p in plans], dt), b)
                    for f, dt in (("gain", jnp.float32), ("delay", jnp.int32),
                                  ("smooth", jnp.float32)))
        newest_first = [np.pad(h[::-1, 1], (0, max(0, n_delay + 1 - len(h))), mode="edge")
                        for h in hist]
        cl0 = np.stack([c[:n_delay + 1] for c in newest_first]).astype(np.float32)
        carry = (_shard(jnp.zeros(b, jnp.float32), b), _shard(jnp.asarray(cl0), b))
    rec = [np.stack([h[-1] for h in hist])[:, None, :]]
    applied = []
    bad = np.zeros(b, bool)
    for s0 in range(0, kmax + n, SEGMENT):
        seg = _shard(jnp.asarray(controls[:, s0:s0 + SEGMENT]), b)
        if open_loop:
            state, samples = traj(state, seg, re_j)
            applied.append(controls[:, s0:s0 + SEGMENT])
        else:
            act = _shard(jnp.asarray(active[:, s0:s0 + SEGMENT]), b)
            state, carry, samples, u_seg = law_run(state, carry, (seg, act), law, re_j)
            applied.append(np.asarray(u_seg))
        bad |= ~healthy(samples)
        rec.append(np.stack([np.asarray(samples.cd), np.asarray(samples.cl)], axis=-1))
    rec = np.concatenate(rec, axis=1)
    keep = np.nonzero(~bad)[0]
    for i in np.nonzero(bad)[0]:
        log.warning("trajectory %d (Re = %.2f) diverged; left out of the data set",
                    members[i], res[i])
    V, u = from_start(rec, np.concatenate(applied, axis=1), [p[1] for p in plans], n, keep)
    return {"V": V, "u": u, "re": res[keep],
            "index": np.asarray(members, np.int64)[keep],
            "failed": np.asarray(members, np.int64)[bad]}


def _chunk_state(cfg: DataConfig, out: Path, cache_dir) -> tuple:
    return cfg, out, cache_dir


def _write_chunk(state: tuple, c: int) -> int:
    """Simulates chunk ``c`` and writes it atomically; returns ``c``."""
    cfg, out, cache_dir = state
    arrays = run_chunk(cfg, chunk_members(cfg, c), cache_dir)
    atomic_save_npz(out / f"chunk_{c:05d}.npz", meta=np.array(json.dumps(chunk_meta(cfg))),
                    **arrays)
    return c


def _spin_up_shared(cfg: DataConfig, chunks: list[int], cache_dir, progress: bool) -> None:
    """The developed states of every chunk that shares a Re with another one (FML-1's
    single Re), made here in chunk order before the workers start, so that no two workers
    spin up one Re and each chunk's spin-up batch is the one a run in one process makes
    (a batched spin-up's end depends on the Re spun up together)."""
    res = {c: np.array([plan(cfg, j)[0] for j in chunk_members(cfg, c)]) for c in chunks}
    count = collections.Counter(re for c in chunks for re in set(res[c].tolist()))
    for c in chunks:
        if any(count[re] > 1 for re in res[c].tolist()):
            developed_states(cfg.cfd, res[c], cache_dir=cache_dir, progress=progress,
                             t_min=cfg.spin_up_t_min, t_max=cfg.spin_up_t_max)


def generate(cfg: DataConfig, out_dir, cache_dir="runs/cache", progress: bool = True,
             workers: int = 1) -> Path:
    """Generates (or finishes) the data set in ``out_dir``; returns the folder.

    Args:
      workers: processes the missing chunks are shared among, each pinned to one CPU core
        (:func:`jaxfml.workers.pinned_map`); 1 runs them here.

    Raises:
      DatasetError: ``out_dir`` already holds a data set made with another config.
    """
    out = Path(out_dir)
    if (out / "config.json").exists():
        old = read_config(out)
        if old.family_key() != cfg.family_key():
            raise DatasetError(f"{out} holds a data set with another config; choose "
                               "another folder")
    if not (out / "config.json").exists() or old.n_sim != cfg.n_sim:
        atomic_write_json(out / "config.json", {"format": FORMAT, "config": cfg.to_dict(),
                                                "version": jaxfml.__version__})
    todo = []
    for c in range(cfg.n_chunks):
        path = out / f"chunk_{c:05d}.npz"
        if path.exists():
            read_chunk(path, cfg, chunk_members(cfg, c))
        else:
            todo.append(c)
    state = (cfg, out, cache_dir)
    workers = worker_count(workers, len(todo))
    with tqdm(total=cfg.n_chunks, initial=cfg.n_chunks - len(todo), unit="chunk",
              desc=f"generate {out.name}" + (f", {workers} workers" if workers > 1 else ""),
              disable=not progress) as bar:
        if workers > 1:
            _spin_up_shared(cfg, todo, cache_dir, progress)
            for _ in pinned_map(_write_chunk, todo, _chunk_state, state, workers):
                bar.update()
        else:
            for c in todo:
                _write_chunk(state, c)
                bar.update()
    return out
