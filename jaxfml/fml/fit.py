"""The training driver: data set -> trained, checkpointed, exported G (resumable)."""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from jaxfml.data.dataset import Dataset
from jaxfml.errors import ConfigError
from jaxfml.fml import checkpoint as ck
from jaxfml.fml.model import FMLConfig, make_model
from jaxfml.fml.train import TrainConfig, build_pools, make_trainer, normalizer_from
from jaxfml.io import atomic_write_json, digest


def fit(data: Dataset, model_cfg: FMLConfig, cfg: TrainConfig, run_dir,
        progress: bool = True, init=None) -> dict:
    """Trains G on ``data`` into ``run_dir``, resuming from its latest checkpoint.

    Args:
      init: (params, norm) of an earlier model of ``model_cfg`` to continue from, with its
        normaliser kept (so controllers and policies scaled by it stay valid); the run
        starts a fresh optimizer at ``cfg.lr``. None trains from a random initialisation
        with the normaliser fitted to ``data``.

    Returns:
      the training summary (also in ``run_dir/history.json``).
    """
    if cfg.steps % cfg.steps_per_call:
        raise ConfigError(f"steps ({cfg.steps}) must be a multiple of steps_per_call "
                          f"({cfg.steps_per_call})")
    run_dir = Path(run_dir)
    train, val = data.split(cfg.val_fraction, cfg.seed)
    model = make_model(model_cfg)
    init_key, pool_key, loop_key = jax.random.split(jax.random.PRNGKey(cfg.seed), 3)
    pool, vpool = build_pools(model_cfg, cfg, train, val, pool_key)
    start, run, evaluate = make_trainer(model, cfg)
    meta = ck.model_meta(model_cfg, cfg, data.key())
    if init is None:
        norm = normalizer_from(train)
        state = start(loop_key, model.init(init_key))
    else:
        params0, norm = init
        state = start(loop_key, params0)
        meta["init_digest"] = digest(params0, norm, model_cfg.to_dict())
    mgr = ck.manager(run_dir)
    history = {"step": [], "train_loss": [], "val_loss": [], "wall_s": []}
    restored = ck.restore_train_state(mgr, state, norm, meta)
    if restored is not None:
        state, norm, history = restored
    atomic_write_json(run_dir / "run.json", meta)
    bar = tqdm(total=cfg.steps, initial=int(state.step), unit="step", disable=not progress,
               desc=f"train n_M={model_cfg.n_m}")
    t0 = time.perf_counter()
    while int(state.step) < cfg.steps:
        state, losses = run(state, norm, pool)
        val_loss = float(evaluate(state.params, norm, vpool))
        history["step"].append(int(state.step))
        history["train_loss"].append(float(np.mean(np.asarray(losses))))
        history["val_loss"].append(val_loss)
        history["wall_s"].append(time.perf_counter() - t0)
        ck.save_train_state(mgr, state, norm, meta, history)
        atomic_write_json(run_dir / "history.json", history)
        bar.update(cfg.steps_per_call)
        bar.set_postfix(train=f"{history['train_loss'][-1]:.2e}", val=f"{val_loss:.2e}")
    bar.close()
    atomic_write_json(run_dir / "history.json", history)  # also after a resume at the end
    summary = {"steps": int(state.step), "final_train_loss": history["train_loss"][-1],
               "final_val_loss": history["val_loss"][-1], "n_train": len(train.re),
               "n_val": len(val.re), "val_index": np.asarray(val.index).tolist(),
               "data_key": data.key()}
    ck.export_model(run_dir, model_cfg, state.params, norm, {"train": cfg.to_dict(),
                                                             "summary": summary})
    return summary
