"""Model predictive control by gradient descent through the FML rollout (paper section 4.2).

At t_n, minimise J(t_n + T_P) (eq. 4.12) over (u_n..u_{n+n_P-1}) in [-1, 1]^{n_P}: the
last 50 samples of (C_D, C_L) at t_n + T_P are the known V_{n-49+n_P}..V_n followed by the
n_P predicted ones. The box is handled by the reparametrisation u = tanh(z) (smooth,
unconstrained in z); Adam (optax) runs a fixed number of iterations inside one jitted
``lax.while_loop`` that may stop early when the cost stops improving. The plan is warm
started from the previous one shifted by a step. Only u_n* is applied.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

from jaxfml.cfd.config import ConfigError
from jaxfml.control.cost import W_LIFT, WINDOW, cost
from jaxfml.fml.model import Model
from jaxfml.fml.rollout import make_rollout

Z_MAX = 3.0
"""|z| bound of the tanh parametrisation (u up to 0.995); keeps gradients alive."""


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """Attributes:
      horizon: n_P (20, T_P = 2.0).
      iters: maximum Adam iterations per decision.
      lr: Adam learning rate on z.
      tol: stop early when an iteration improves J by less than this (0: never).
      w_lift: w_L in J.
    """

    horizon: int = 20
    iters: int = 40
    lr: float = 0.1
    tol: float = 0.0
    w_lift: float = W_LIFT

    def __post_init__(self):
        if not (1 <= self.horizon <= WINDOW):
            raise ConfigError(f"horizon must be in [1, {WINDOW}], got {self.horizon}")
        if self.iters < 1 or self.lr <= 0 or self.tol < 0:
            raise ConfigError("need iters >= 1, lr > 0, tol >= 0")


class MPCInfo(NamedTuple):
    cost_before: jnp.ndarray
    cost_after: jnp.ndarray
    iterations: jnp.ndarray


DEFAULT = MPCConfig()


def make_mpc(model: Model, cfg: MPCConfig = DEFAULT) -> Callable:
    """Returns ``mpc(fml_params, norm, v_window, u_window, plan) -> (u_n, plan, MPCInfo)``.

    Args (of the returned function):
      v_window: [>= 50, 2] recent (C_D, C_L), oldest first, V_n last.
      u_window: [n_M] u_{n-n_M}..u_{n-1}.
      plan: [n_P] previous plan in z (zeros to start); the returned plan is shifted.
    """
    n_m = model.config.n_m
    rollout = make_rollout(model)
    opt = optax.adam(cfg.lr)
    keep = WINDOW - cfg.horizon

    def predicted_cost(z, fml_params, norm, v_window, u_window):
        pred = rollout(fml_params, norm, v_window[-(n_m + 1):], u_window, jnp.tanh(z))
        tail = jnp.concatenate([v_window[v_window.shape[0] - keep:], pred]) if keep else pred
        return cost(tail, cfg.w_lift)

    def mpc(fml_params, norm, v_window, u_window, plan):
        f = lambda z: predicted_cost(z, fml_params, norm, v_window, u_window)
        grad = jax.value_and_grad(f)
        j0 = f(plan)

        def cond(c):
            _, _, k, j_prev, j_now = c
            return (k < cfg.iters) & ((k == 0) | (j_prev - j_now >= cfg.tol))

        def body(c):
            z, s, k, _, j_now = c
            _, g = grad(z)
            up, s = opt.update(g, s, z)
            z = jnp.clip(optax.apply_updates(z, up), -Z_MAX, Z_MAX)
            return z, s, k + 1, j_now, f(z)

        z, _, k, _, j1 = jax.lax.while_loop(cond, body, (plan, opt.init(plan), 0, j0, j0))
        u_now = jnp.tanh(z[0])
        shifted = jnp.concatenate([z[1:], z[-1:]])
        return u_now, shifted, MPCInfo(j0, j1, k)

    return mpc
