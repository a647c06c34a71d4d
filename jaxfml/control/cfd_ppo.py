"""Model-free PPO on the CFD: the route the paper's flow map replaces, for comparison.

The project's PPO (:func:`jaxfml.control.ppo.make_updates`, the same updates that train
on the surrogate) drives a batch of CFD environments (:mod:`jaxfml.control.cfd_env`,
``n_envs`` episodes of 200 steps per update, vmapped). A run is cut into chunks of
updates; after each chunk the PPO carry (networks, Adam state, PRNG key) and the learning
curve are checkpointed with orbax, so an interrupted run resumes where it stopped and
ends bit for bit where an uninterrupted one would. The policy is written in the format of
:func:`jaxfml.control.train_ppo.train_ppo`, so ``jaxfml control --ppo-dir`` runs it.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
from tqdm.auto import tqdm

import jaxfml
from jaxfml.cfd.config import CylinderConfig
from jaxfml.control.cfd_env import cfd_env_params, make_cfd_env, qoi_scaling
from jaxfml.control.env import EPISODE
from jaxfml.control.ppo import PPOConfig, make_updates
from jaxfml.control.train_ppo import FORMAT, plot_curve, reward_map
from jaxfml.errors import CheckpointError
from jaxfml.io import atomic_write_json


def _abstract(tree):
    return jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, tree)


def train_ppo_cfd(cfd: CylinderConfig, reynolds, cfg: PPOConfig, out, *, n_m: int,
                  phases=(0.0,), chunk: int = 1, seed: int = 0, cache_dir="runs/cache",
                  spin_up: dict | None = None, progress: bool = True) -> dict:
    """Trains (or resumes) PPO on CFD environments at ``reynolds`` into ``out``.

    Args:
      cfg: PPO settings (``cfg.seeds`` is not used: one seed, the CFD is the cost).
      n_m: memory of the QoI observation (that of the FML model it is compared with).
      phases: start phases of the episodes at each Re.
      chunk: updates per jitted call between checkpoints.

    Returns:
      the run summary (also in ``policy.json``).

    Raises:
      CheckpointError: ``out`` holds a run made with other settings.
    """
    out = Path(out).absolute()
    params = cfd_env_params(cfd, reynolds, phases, cache_dir=cache_dir, spin_up=spin_up)
    if cfg.j_ref == 0.0 and cfg.j_scale == 1.0:
        j_ref, j_scale = reward_map(np.asarray(params.histories))
        cfg = dataclasses.replace(cfg, j_ref=j_ref, j_scale=j_scale)
    env = make_cfd_env(cfd, n_m)
    shift, scale = qoi_scaling(params.histories, n_m)
    init, updates, net = make_updates(env, cfg, shift, scale)
    run = jax.jit(updates, static_argnums=2)
    meta = {"format": FORMAT, "trained_on": "cfd", "cfd": cfd.key(), "ppo": cfg.to_dict(),
            "n_m": n_m, "reynolds": [float(r) for r in np.atleast_1d(reynolds)],
            "phases": [float(p) for p in phases], "seed": seed}
    carry = init(jax.random.PRNGKey(seed), params)
    history = {"update": [], "mean_return": [], "wall_s": [], "metrics": {}}
    mgr = ocp.CheckpointManager(out / "ckpt", options=ocp.CheckpointManagerOptions(
        max_to_keep=2))
    step = mgr.latest_step()
    if step is not None:
        try:
            got = mgr.restore(step, args=ocp.args.Composite(
                carry=ocp.args.StandardRestore(_abstract(carry)), meta=ocp.args.JsonRestore(),
                history=ocp.args.JsonRestore()))
        except Exception as exc:
            raise CheckpointError(f"cannot restore {mgr.directory} step {step}: {exc}") from exc
        if got["meta"] != json.loads(json.dumps(meta)):
            raise CheckpointError(f"{out} holds a CFD-PPO run with other settings; use "
                                  "another --out folder")
        carry = type(carry)(*jax.tree_util.tree_unflatten(
            jax.tree_util.tree_structure(carry), jax.tree_util.tree_leaves(got["carry"])))
        history = got["history"]
    done = len(history["update"])
    bar = tqdm(total=cfg.updates, initial=done, desc="PPO on the CFD", unit="update",
               disable=not progress)
    while done < cfg.updates:
        n = min(chunk, cfg.updates - done)
        tic = time.perf_counter()
        carry, returns, metrics = jax.block_until_ready(run(carry, params, n))
        wall = time.perf_counter() - tic
        for k in range(n):
            history["update"].append(done + k + 1)
            history["mean_return"].append(float(returns[k]))
            history["wall_s"].append(wall / n)
            for name, v in metrics.items():
                history["metrics"].setdefault(name, []).append(float(v[k]))
        done += n
        mgr.save(done, args=ocp.args.Composite(carry=ocp.args.StandardSave(carry),
                                               meta=ocp.args.JsonSave(meta),
                                               history=ocp.args.JsonSave(history)))
        mgr.wait_until_finished()
        bar.update(n)
        bar.set_postfix(ret=f"{history['mean_return'][-1]:.1f}")
    bar.close()
    ck = ocp.StandardCheckpointer()
    ck.save(out / "policy", carry.params, force=True)
    ck.wait_until_finished()
    summary = {**meta, "version": jaxfml.__version__, "obs_shift": shift.tolist(),
               "obs_scale": scale.tolist(), "updates": cfg.updates,
               "cfd_steps": cfg.updates * cfg.n_envs * EPISODE,
               "cfd_wall_s": float(np.sum(history["wall_s"])),
               "final_mean_return": history["mean_return"][-1]}
    atomic_write_json(out / "policy.json", summary)
    atomic_write_json(out / "learning_curve.json", {
        "episodes_per_update": cfg.n_envs, "mean_return": history["mean_return"],
        "wall_s": history["wall_s"], "metrics_per_seed": {
            k: [v] for k, v in history["metrics"].items()}})
    plot_curve(np.asarray([history["mean_return"]]),
                {k: np.asarray([v]) for k, v in history["metrics"].items()}, 0, cfg.n_envs,
                out / "learning_curve.png")
    return summary


def compare_curves(runs: dict, path) -> Path:
    """One figure of PPO learning curves from ``runs`` (label -> a policy folder of
    :func:`train_ppo_cfd` or :func:`jaxfml.control.train_ppo.train_ppo`): the mean cost J
    per step of the training episodes (the environments' reward is -J) against the
    episodes trained, with each run's wall time in its label.

    Raises:
      CheckpointError: a folder without its ``learning_curve.json`` / ``policy.json``.
    """
    from jaxfml.plotting import plt, save

    fig, ax = plt.subplots(figsize=(7, 3.6))
    for label, folder in runs.items():
        folder = Path(folder)
        try:
            curve = json.loads((folder / "learning_curve.json").read_text())
            policy = json.loads((folder / "policy.json").read_text())
        except (OSError, ValueError) as exc:
            raise CheckpointError(f"{folder} is not a finished PPO run: {exc}") from exc
        ret = np.asarray(curve["mean_return"], np.float64)
        episodes = curve["episodes_per_update"] * (1 + np.arange(len(ret)))
        wall = policy.get("cfd_wall_s", policy.get("wall_s_including_compile", np.nan))
        ax.plot(episodes, -ret / EPISODE, lw=1.2, label=f"{label} ({wall / 60:.0f} min)")
    ax.set_xscale("log")
    ax.set_xlabel("training episodes (200 steps of 0.1)")
    ax.set_ylabel("mean J per step")
    ax.legend(fontsize=8)
    return save(fig, path)
