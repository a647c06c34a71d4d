"""Controllers on the surrogate: episodes under zero control, PPO and MPC."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxfml.control.controllers import mpc_controller, ppo_controller, zero_controller
from jaxfml.control.env import EPISODE, Env, SurrogateParams, initial_state


def make_episode(env: Env, controller: Callable) -> Callable:
    """Returns ``episode(env_params, state0, ctrl_params, plan0) -> (cd, cl, u)``, each
    [200]; ``controller(ctrl_params, state, plan) -> (u_n, plan)`` gives the control applied
    as it is (``step_control``), the plan is carried (MPC's warm start)."""

    def episode(env_params, state0, ctrl_params, plan0):
        def body(c, _):
            st, plan = c
            u, plan = controller(ctrl_params, st, plan)
            st, _, _ = env.step_control(env_params, st, u)
            return (st, plan), (st.v_window[-1], u)

        _, (v, u) = jax.lax.scan(body, (state0, plan0), None, length=EPISODE)
        return v[:, 0], v[:, 1], u

    return episode


def surrogate_comparison(model, fml_params, norm, histories, env: Env, policy=None,
                         policy_params=None, mpc_cfg=None, starts: int = 4) -> dict:
    """Mean C_D over 200-step surrogate episodes from ``starts`` developed histories.

    Returns:
      {"zero": ..., "ppo": ..., "mpc": ...} each with cd_mean, cl_rms, u_abs, and the
      per-episode curves of the first start.
    """
    p = SurrogateParams(fml_params, norm, jnp.asarray(histories))
    n_m = model.config.n_m
    w = env.reset(p, jax.random.PRNGKey(0)).v_window.shape[0]
    h = np.asarray(histories)
    offsets = np.linspace(0, h.shape[1] - w, starts).astype(int)
    states = [initial_state(jnp.asarray(h[i % len(h), o:o + w]), n_m)
              for i, o in enumerate(offsets)]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)
    ctrls = {"zero": (*zero_controller(), None)}
    if policy is not None:
        ctrls["ppo"] = (*ppo_controller(policy, n_m), policy_params)
    if mpc_cfg is not None:
        ctrls["mpc"] = (*mpc_controller(model, mpc_cfg), (fml_params, norm))
    out = {}
    for name, (ctrl, plan0, cp) in ctrls.items():
        ep = jax.jit(jax.vmap(make_episode(env, ctrl), in_axes=(None, 0, None, None)))
        cd, cl, u = (np.asarray(x) for x in ep(p, batch, cp, plan0))
        out[name] = {"cd_mean": float(cd.mean()), "cl_rms": float(np.sqrt((cl**2).mean())),
                     "u_abs": float(np.abs(u).mean()), "cd": cd[0].tolist(),
                     "cl": cl[0].tolist(), "u": u[0].tolist()}
    return out
