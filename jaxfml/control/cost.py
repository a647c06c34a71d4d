"""The drag-reduction cost (paper eq. 2.6) on QoI samples every 0.1."""

from __future__ import annotations

import jax.numpy as jnp

WINDOW = 50
"""Samples in the moving average <.>_T, T = 5.0."""
W_LIFT = 0.2


def cost(v_window: jnp.ndarray, w_lift: float = W_LIFT) -> jnp.ndarray:
    """J = <C_D>_T + w_L |<C_L>_T| over a window [..., WINDOW, 2] of (C_D, C_L) samples
    (the mean of the samples V_{n-49}..V_n stands for (1/T) int_{t-T}^{t})."""
    mean = jnp.mean(v_window, axis=-2)
    return mean[..., 0] + w_lift * jnp.abs(mean[..., 1])
