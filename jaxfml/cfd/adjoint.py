"""Gradients of a CFD cost with respect to the jet controls, over long horizons.

Reverse-mode AD of a ``lax.scan`` keeps every step's residuals for the backward pass, so
memory grows with the number of solver steps: on the ``quick`` grid 20 intervals (240
steps) already need about 1.4 GB. With rematerialisation (``jax.checkpoint``) a region
keeps only its inputs on the forward pass and is recomputed when the backward pass
reaches it (Griewank & Walther, *Evaluating Derivatives*, 2008, ch. 12):

* ``"interval"``: each 0.1 interval is a region, so the forward pass keeps one flow state
  per interval and the backward pass recomputes one interval (its ``substeps`` steps, with
  their residuals) at a time;
* ``"step"``: each solver step is a region (one state per step is kept);
* ``"interval+step"``: both nested, one state per interval kept, one interval's states
  while it is recomputed;
* ``"none"``: plain AD.

``benchmarks/cfd_gradient.py`` measures time and memory of each; :data:`DEFAULT` is the
one chosen by that measurement (docs/design.md, section 17).

The objective is the controllers' J (paper eq. 2.6, :func:`jaxfml.control.cost.cost`,
whose w_L the caller passes) with the averaging window stretched over the whole horizon:
J = <C_D> + w_L |<C_L>| over the N intervals.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from jaxfml.cfd.config import CylinderConfig
from jaxfml.cfd.solver import make_interval
from jaxfml.errors import ConfigError

REMAT = ("none", "interval", "step", "interval+step")
DEFAULT = "interval"


def make_rollout(cfg: CylinderConfig, remat: str = DEFAULT) -> Callable:
    """Returns ``rollout(state, controls [N], re) -> (state, Sample [N])``, the interval
    scan with the rematerialisation ``remat`` (one of :data:`REMAT`); values are those of
    :func:`jaxfml.cfd.solver.make_trajectory`, only the memory and time of AD differ."""
    if remat not in REMAT:
        raise ConfigError(f"unknown remat {remat!r}; choose from {', '.join(REMAT)}")
    interval = make_interval(cfg, remat_steps=remat in ("step", "interval+step"))
    if remat in ("interval", "interval+step"):
        interval = jax.checkpoint(interval)

    def rollout(state, controls, re):
        return jax.lax.scan(lambda s, c: interval(s, c, re), state, controls)

    return rollout


def make_objective(cfg: CylinderConfig, w_lift: float, remat: str = DEFAULT) -> Callable:
    """Returns ``objective(controls [N], state, re) -> J`` with J = <C_D> + w_L |<C_L>|
    over the N intervals from ``state``; differentiate with ``jax.grad``."""
    rollout = make_rollout(cfg, remat)

    def objective(controls, state, re):
        _, s = rollout(state, controls, re)
        return jnp.mean(s.cd) + w_lift * jnp.abs(jnp.mean(s.cl))

    return objective
