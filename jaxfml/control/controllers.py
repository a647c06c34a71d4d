"""Controllers with one signature, ``controller(ctrl_params, qoi: EnvState, plan) ->
(u_n, plan)``: they read only the QoI history, so the surrogate episodes and the CFD
closed loop drive them alike."""

from __future__ import annotations

from typing import Callable

import jax.numpy as jnp

from jaxfml.control.env import EnvState, observe, smooth
from jaxfml.control.mpc import MPCConfig, make_mpc


def zero_controller() -> tuple[Callable, jnp.ndarray]:
    """The uncontrolled baseline."""
    return (lambda cp, q, plan: (jnp.zeros((), q.v_window.dtype), plan)), jnp.zeros(1)


def ppo_controller(policy: Callable, n_m: int) -> tuple[Callable, jnp.ndarray]:
    """Deterministic PPO policy with the action smoothing u_n = 0.5 u_{n-1} + 0.5 a_n;
    ``ctrl_params`` are the policy parameters."""

    def controller(cp, q: EnvState, plan):
        return smooth(q.u_window[-1], policy(cp, observe(q, n_m))), plan

    return controller, jnp.zeros(1)


def mpc_controller(model, cfg: MPCConfig) -> tuple[Callable, jnp.ndarray]:
    """MPC through the FML rollout; ``ctrl_params`` = (fml_params, norm); the plan is the
    warm start carried between decisions."""
    mpc = make_mpc(model, cfg)

    def controller(cp, q: EnvState, plan):
        u, plan, _ = mpc(cp[0], cp[1], q.v_window, q.u_window, plan)
        return u, plan

    return controller, jnp.zeros(cfg.horizon)
