"""PPO on the FML surrogate: train, save (orbax + JSON), reload, compare with MPC."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from jaxfml.cfd.config import ConfigError
from jaxfml.control import mpc as mpc_lib
from jaxfml.control.cost import W_LIFT, WINDOW
from jaxfml.control.env import SurrogateParams, make_surrogate_env
from jaxfml.control.evaluate import surrogate_comparison
from jaxfml.control.mpc import MPCConfig
from jaxfml.control.ppo import ActorCritic, PPOConfig, make_policy, make_train, observation_scaling
from jaxfml.fml.checkpoint import load_fml
from jaxfml.io import atomic_write_json, read_tagged_json
from jaxfml.plotting import plot_control_runs

FORMAT = "jaxfml.ppo.v1"


def reward_map(histories: np.ndarray) -> tuple[float, float]:
    """(j_ref, j_scale): mean uncontrolled cost and the C_D standard deviation of the
    developed histories [H, L, 2], so that PPO sees rewards of order one around zero."""
    h = np.asarray(histories, np.float64)
    windows = np.stack([h[:, k:k + WINDOW] for k in range(h.shape[1] - WINDOW + 1)], 1)
    j = windows[..., 0].mean(-1) + W_LIFT * np.abs(windows[..., 1].mean(-1))
    return float(j.mean()), float(max(h[..., 0].std(), 1e-3))


def train_ppo(fml_dir, histories: np.ndarray, cfg: PPOConfig, out_dir, seed: int = 0,
              mpc_cfg: MPCConfig | None = mpc_lib.DEFAULT) -> dict:
    """Trains a policy on the surrogate in ``fml_dir`` and writes ``out_dir``.

    ``cfg.j_ref`` / ``cfg.j_scale`` left at 0 / 1 are replaced by :func:`reward_map`.
    """
    if cfg.j_ref == 0.0 and cfg.j_scale == 1.0:
        j_ref, j_scale = reward_map(histories)
        cfg = dataclasses.replace(cfg, j_ref=j_ref, j_scale=j_scale)
    out = Path(out_dir).absolute()
    model, params, norm, _ = load_fml(fml_dir)
    env = make_surrogate_env(model)
    shift, scale = observation_scaling(norm, model.config.n_m)
    train, net = make_train(env, cfg, shift, scale)
    env_params = SurrogateParams(params, norm, jnp.asarray(histories))
    t0 = time.perf_counter()
    result = jax.block_until_ready(jax.jit(train)(jax.random.PRNGKey(seed), env_params))
    wall = time.perf_counter() - t0
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(out / "policy", result.params, force=True)
    ckptr.wait_until_finished()
    info = {"format": FORMAT, "ppo": cfg.to_dict(), "n_m": model.config.n_m,
            "obs_shift": shift.tolist(), "obs_scale": scale.tolist(),
            "fml_dir": str(fml_dir), "seed": seed, "wall_s_including_compile": wall,
            "samples": cfg.episodes * 200}
    atomic_write_json(out / "policy.json", info)
    curve = np.asarray(result.returns).tolist()
    atomic_write_json(out / "learning_curve.json", {"episodes_per_update": cfg.n_envs,
                                                    "mean_return": curve})
    _plot_curve(curve, cfg.n_envs, out / "learning_curve.png")
    policy = make_policy(net, shift, scale)
    comp = surrogate_comparison(model, params, norm, histories, env, policy, result.params,
                                mpc_cfg)
    atomic_write_json(out / "surrogate_eval.json", comp)
    _plot_comparison(comp, out / "surrogate_eval.png")
    return {"wall_s": wall, **{k: {m: v[m] for m in ("cd_mean", "cl_rms", "u_abs")}
                               for k, v in comp.items()}}


def load_policy(policy_dir, n_m: int | None = None):
    """Returns (policy(params, obs) -> a, params, info); refuses an n_M mismatch."""
    d = Path(policy_dir).absolute()
    info, cfg = read_tagged_json(d / "policy.json", FORMAT,
                                 lambda i: PPOConfig.from_dict(i["ppo"]), ConfigError)
    if n_m is not None and info["n_m"] != n_m:
        raise ConfigError(f"policy {d} was trained for n_M = {info['n_m']}, the FML model "
                          f"has n_M = {n_m}")
    net = ActorCritic(cfg.hidden, cfg.log_std_init)
    like = net.init(jax.random.PRNGKey(0), jnp.zeros(3 * info["n_m"] + 2))
    params = ocp.StandardCheckpointer().restore(
        d / "policy", jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, like))
    shift, scale = np.asarray(info["obs_shift"]), np.asarray(info["obs_scale"])
    return make_policy(net, shift.astype(np.float32), scale.astype(np.float32)), params, info


def _plot_curve(curve, per_update: int, path) -> None:
    from jaxfml.plotting import plt, save

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(per_update * (1 + np.arange(len(curve))), np.asarray(curve) / 200, "b-")
    ax.set_xlabel("episodes")
    ax.set_ylabel("mean reward per step (-J)")
    save(fig, path)


def _plot_comparison(comp: dict, path) -> None:
    """C_D, control and C_L over one surrogate episode for each controller."""
    runs = {}
    for name, r in comp.items():
        t = 0.1 * (1 + np.arange(len(r["cd"])))
        runs[name] = (t, r["cd"], r["cl"], r["u"], f"{name}: mean C_D {r['cd_mean']:.3f}")
    plot_control_runs(runs, path, cd_label="$C_D$ (surrogate)")
