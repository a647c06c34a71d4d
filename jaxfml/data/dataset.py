"""On-disk format of a data set and its loader.

A data set is a folder with ``config.json`` (the :class:`DataConfig`, package version and
format tag) and one ``chunk_XXXXX.npz`` per batch of trajectories, each holding

* ``V`` float32 [b, N_step + 1, 2]: (C_D, C_L) at t_0 .. t_N (t_0 is the start of control),
* ``u`` float32 [b, N_step]: control u_n held over [t_n, t_n + 0.1),
* ``re`` float64 [b]: Reynolds number (metadata only, never a model input),
* ``index`` int64 [b]: trajectory number j (its seed is fold_in(seed, j)),
* ``failed`` int64 [k]: trajectory numbers of this chunk that diverged and were left out,
* ``meta``: JSON string with the format tag, family key (the config less ``n_sim``),
  package version and grid.

Trajectory j depends only on the family and j, so raising ``n_sim`` extends a data set:
finished chunks are kept and only the new ones are simulated.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

import jaxfml
from jaxfml.data.config import DataConfig
from jaxfml.errors import DatasetError

FORMAT = "jaxfml.dataset.v1"


class Dataset(NamedTuple):
    """Trajectories as arrays.

    Attributes:
      V: [N_sim, N_step + 1, 2] (C_D, C_L).
      u: [N_sim, N_step] controls.
      re: [N_sim] Reynolds numbers (metadata).
      index: [N_sim] trajectory numbers.
      config: the DataConfig it was made with (of the base data set, when trajectories
        of other sources were appended).
      sources: content keys of appended trajectory sets (closed-loop records), in order;
        empty for a data set as generated.
    """

    V: np.ndarray
    u: np.ndarray
    re: np.ndarray
    index: np.ndarray
    config: DataConfig
    sources: tuple[str, ...] = ()

    def key(self) -> str:
        """The config's key, or with appended sources a key of the config and them."""
        if not self.sources:
            return self.config.key()
        blob = json.dumps([self.config.key(), *self.sources]).encode()
        return hashlib.sha256(blob).hexdigest()[:12]

    def append(self, V, u, re, index, source: str) -> "Dataset":
        """This data set with trajectories of another source (same length) after it.

        Raises:
          DatasetError: trajectories of another length or non-finite values.
        """
        V, u = np.asarray(V, np.float32), np.asarray(u, np.float32)
        if V.shape[1:] != self.V.shape[1:] or u.shape[1:] != self.u.shape[1:] \
                or len(V) != len(u):
            raise DatasetError(f"appended trajectories have shapes {V.shape}, {u.shape}; "
                               f"the data set's are [n, {self.V.shape[1]}, 2], "
                               f"[n, {self.u.shape[1]}]")
        if not (np.all(np.isfinite(V)) and np.all(np.isfinite(u))):
            raise DatasetError("appended trajectories contain non-finite values")
        return Dataset(np.concatenate([self.V, V]), np.concatenate([self.u, u]),
                       np.concatenate([self.re, re]), np.concatenate([self.index, index]),
                       self.config, (*self.sources, source))

    def split(self, val_fraction: float, seed: int = 0) -> tuple["Dataset", "Dataset"]:
        """Train / validation split by whole trajectories."""
        n = len(self.re)
        n_val = max(1, int(round(val_fraction * n))) if val_fraction > 0 else 0
        if n_val >= n:
            raise DatasetError(f"cannot hold out {n_val} of {n} trajectories")
        order = np.random.default_rng(seed).permutation(n)
        take = lambda idx: Dataset(self.V[idx], self.u[idx], self.re[idx], self.index[idx],
                                   self.config, self.sources)
        return take(np.sort(order[n_val:])), take(np.sort(order[:n_val]))


def chunk_members(cfg: DataConfig, c: int) -> list[int]:
    """Trajectory numbers of chunk ``c``."""
    return list(range(c * cfg.chunk, min((c + 1) * cfg.chunk, cfg.n_sim)))


def chunk_meta(cfg: DataConfig) -> dict:
    return {"format": FORMAT, "family_key": cfg.family_key(), "version": jaxfml.__version__,
            "grid": list(cfg.cfd.shape), "cells_per_d": cfg.cfd.cells_per_d}


def read_config(folder) -> DataConfig:
    path = Path(folder) / "config.json"
    try:
        blob = json.loads(path.read_text())
        if blob.get("format") != FORMAT:
            raise DatasetError(f"{path}: not a {FORMAT} data set")
        return DataConfig.from_dict(blob["config"])
    except DatasetError:
        raise
    except Exception as exc:
        raise DatasetError(f"cannot read data set config {path}: {exc}") from exc


def read_chunk(path, cfg: DataConfig, members: list[int] | None = None) -> dict:
    """Loads one chunk file, checking its format, config family, members and shapes."""
    try:
        with np.load(path, allow_pickle=False) as f:
            out = {k: f[k] for k in ("V", "u", "re", "index", "failed")}
            meta = json.loads(str(f["meta"]))
    except Exception as exc:
        raise DatasetError(f"corrupted data chunk {path}: {exc}") from exc
    if meta.get("format") != FORMAT or meta.get("family_key") != cfg.family_key():
        raise DatasetError(f"{path} was made with another data config "
                           f"(key {meta.get('family_key')}, expected {cfg.family_key()})")
    if members is not None and sorted(np.concatenate([out["index"], out["failed"]]).tolist()) \
            != sorted(members):
        raise DatasetError(f"{path} holds trajectories {out['index'].tolist()}, expected "
                           f"{members}: it belongs to a data set of another size; delete it")
    b = len(out["re"])
    if out["V"].shape != (b, cfg.n_step + 1, 2) or out["u"].shape != (b, cfg.n_step):
        raise DatasetError(f"{path}: arrays have the wrong shape for this config")
    if not (np.all(np.isfinite(out["V"])) and np.all(np.isfinite(out["u"]))):
        raise DatasetError(f"{path}: contains non-finite values")
    return out


def load_dataset(folder, expect: DataConfig | None = None) -> Dataset:
    """Loads every chunk of a complete data set.

    Raises:
      DatasetError: missing or partial data set, another config, corrupted files.
    """
    folder = Path(folder)
    cfg = read_config(folder)
    if expect is not None and expect.key() != cfg.key():
        raise DatasetError(f"{folder} holds a data set with another config")
    parts = []
    for i in range(cfg.n_chunks):
        path = folder / f"chunk_{i:05d}.npz"
        if not path.exists():
            raise DatasetError(f"{folder} is incomplete: {path.name} missing "
                               "(rerun the generate command to finish it)")
        parts.append(read_chunk(path, cfg, chunk_members(cfg, i)))
    cat = lambda k: np.concatenate([p[k] for p in parts])
    if sum(len(p["re"]) for p in parts) == 0:
        raise DatasetError(f"{folder}: every trajectory diverged")
    return Dataset(cat("V").astype(np.float32), cat("u").astype(np.float32), cat("re"),
                   cat("index"), cfg)
