"""Recurrent use of G (paper eq. 4.5): one jitted ``lax.scan`` shared by validation, PPO
and MPC, differentiable with respect to the controls."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from jaxfml.fml.model import Model


def make_rollout(model: Model) -> Callable:
    """Returns ``rollout(params, norm, v_hist, u_past, controls) -> V``.

    Args (of the returned function):
      params, norm: network parameters and Normalizer.
      v_hist: [n_M + 1, 2] V_{n-n_M} .. V_n (oldest first).
      u_past: [n_M] u_{n-n_M} .. u_{n-1}.
      controls: [T] u_n .. u_{n+T-1}.

    Returns:
      [T, 2] predictions V_{n+1} .. V_{n+T}.
    """

    def rollout(params, norm, v_hist, u_past, controls):
        def step(carry, u_now):
            vh, uh = carry
            u_win = jnp.concatenate([uh, u_now[None]])
            v_next = model.apply(params, norm, vh, u_win)
            return (jnp.concatenate([vh[1:], v_next[None]]), u_win[1:]), v_next

        _, out = jax.lax.scan(step, (v_hist, u_past), controls)
        return out

    return rollout
