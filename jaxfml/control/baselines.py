"""Classical baseline controllers and the surrogate sweep that picks their settings.

Every learned controller is compared with these, on the surrogate and on the CFD:

* zero control (the uncontrolled flow);
* constant blowing u = c;
* lift feedback (opposition control), proportional (``lift_p``, k_d = 0) and
  proportional-derivative (``lift_pd``), with the PPO action smoothing of eq. 4.9:

      a_n = k_p C_L(t_n) + k_d (C_L(t_n) - C_L(t_{n-1})) / dt,
      u_n = 0.5 u_{n-1} + 0.5 clip(a_n, -1, 1).

Their settings (c; [k_p, k_d]) are controller parameters, not closure constants,
so one jitted episode is vmapped over a whole grid of them. :func:`sweep` scores the grid on
the surrogate and picks the setting with the largest predicted drag reduction among those
that do not hold the jets saturated (:data:`MAX_SATURATED`); the CFD then runs the picked
ones (never tuned on the CFD).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxfml.cfd.config import QOI_DT
from jaxfml.control.env import EnvState, smooth
from jaxfml.errors import ConfigError

FAMILIES = ("constant", "lift_p", "lift_pd")
"""The classical families a learned controller must beat (zero control is the reference)."""
CONSTANTS = tuple(np.round(np.linspace(-1.0, 1.0, 21), 3))
"""Constant blowing levels c of the sweep (steps of 0.1)."""
GAINS_P = tuple(np.round(np.linspace(-3.0, 3.0, 25), 3))
GAINS_D = tuple(np.round(np.linspace(-1.5, 1.5, 25), 3))
"""Proportional (per unit C_L, steps of 0.25) and derivative (per unit dC_L/dt, steps of
0.125) gains of the sweep; the C_L amplitude at Re 300 is about 0.85 and its rate about 1.1
per time unit, so |a| reaches 1 well inside both ranges."""


SATURATED_U = 0.95
"""|u| above which the jets count as saturated."""
MAX_SATURATED = 0.2
"""Largest share of saturated steps a swept setting may have in its scored window and
still be picked. A law that holds the jets at full strength drives the loop where the
data are thin, and there the surrogate's drag means little: the refined FML-1 of the quick
reproduce at ``477a4e8`` predicts 30.5% for k_p = -0.75, k_d = -0.5 (96% saturated on the
surrogate; 10% on the CFD) and 28.8% for c = -1 (2% on the CFD), against 28.7% for
k_p = -0.5, k_d = -0.375 (unsaturated; 28% on the CFD)."""


def zero_controller() -> tuple[Callable, jnp.ndarray]:
    """The uncontrolled reference, u_n = 0."""
    return (lambda cp, q, plan: (jnp.zeros((), q.v_window.dtype), plan)), jnp.zeros(1)


def constant_controller() -> tuple[Callable, jnp.ndarray]:
    """u_n = clip(c, -1, 1); ``ctrl_params`` is c (a scalar)."""

    def controller(c, q: EnvState, plan):
        return jnp.clip(jnp.asarray(c, q.v_window.dtype), -1.0, 1.0), plan

    return controller, jnp.zeros(1)


def lift_action(gains, cl, cl_prev):
    """The PD lift law before smoothing, a_n = k_p C_L(t_n) + k_d (C_L(t_n) - C_L(t_{n-1}))
    / dt, for ``gains`` [k_p, k_d] (broadcast over the leading axes of ``cl``)."""
    return gains[0] * cl + gains[1] * (cl - cl_prev) / QOI_DT


def lift_feedback_controller() -> tuple[Callable, jnp.ndarray]:
    """PD lift feedback with action smoothing; ``ctrl_params`` is [k_p, k_d]."""

    def controller(gains, q: EnvState, plan):
        a = lift_action(gains, q.v_window[-1, 1], q.v_window[-2, 1])
        return smooth(q.u_window[-1], a), plan

    return controller, jnp.zeros(1)


def make(name: str) -> tuple[Callable, jnp.ndarray]:
    """(controller, plan0) of a family in :data:`FAMILIES` (or ``"zero"``)."""
    return {"zero": zero_controller, "constant": constant_controller,
            "lift_p": lift_feedback_controller, "lift_pd": lift_feedback_controller}[name]()


def grid(name: str) -> np.ndarray:
    """Settings of a family's sweep: [21] levels c, or [P, 2] / [P * D, 2] (k_p, k_d)."""
    if name == "constant":
        return np.asarray(CONSTANTS, np.float32)
    kd = (0.0,) if name == "lift_p" else GAINS_D
    kp, kd = np.meshgrid(GAINS_P, kd, indexing="ij")
    return np.stack([kp.ravel(), kd.ravel()], -1).astype(np.float32)


def sweep(episode_for: Callable, env_params, states, zero_cd: float,
          last: int | None = None, max_saturated: float = MAX_SATURATED) -> dict:
    """Scores every baseline setting on the surrogate and picks the best of each family.

    Args:
      episode_for: ``episode_for(controller) -> episode(env_params, state0, ctrl_params,
        plan0) -> (cd, cl, u)`` (:func:`jaxfml.control.evaluate.make_episode` bound to an
        environment and an episode length).
      env_params: the surrogate's parameters.
      states: a batch of episode starts (leading axis).
      zero_cd: mean C_D of the uncontrolled episodes from the same starts, over the same
        scored steps.
      last: score the mean C_D of the last ``last`` steps of each episode (default: all).
      max_saturated: the largest share of scored steps with |u| > :data:`SATURATED_U` a
        picked setting may have (:data:`MAX_SATURATED`); a family with no such setting
        falls back to its best overall.

    Returns:
      {family: {...}} for each of :data:`FAMILIES`, each with the grid of settings
      (``settings``), their predicted drag reduction in percent (``reduction_pct``), their
      share of saturated steps (``saturated``) and the best admissible one (``best``: c,
      or [k_p, k_d]; ``best_pct``; ``admissible``: False when it is the fallback).
    """
    scored = slice(-last, None) if last else slice(None)
    out = {}
    for name in FAMILIES:
        ctrl, plan0 = make(name)
        settings = grid(name)
        ep = jax.vmap(episode_for(ctrl), in_axes=(None, 0, None, None))

        def score(cp, ep=ep, plan0=plan0):
            cd, _, u = ep(env_params, states, cp, plan0)
            return cd[..., scored].mean(), jnp.mean(jnp.abs(u[..., scored]) > SATURATED_U)

        cd, sat = (np.asarray(x) for x in jax.jit(jax.vmap(score))(jnp.asarray(settings)))
        red = 100.0 * (1.0 - cd / zero_cd)
        finite = np.where(np.isfinite(red), red, -np.inf)
        admissible = sat <= max_saturated
        ok = bool(admissible.any())
        i = int(np.argmax(np.where(admissible, finite, -np.inf) if ok else finite))
        out[name] = {"settings": settings.tolist(), "reduction_pct": red.tolist(),
                     "saturated": sat.tolist(), "best": settings[i].tolist(),
                     "best_pct": float(red[i]), "admissible": ok}
    return out


def read_settings(path) -> dict:
    """The settings a sweep picked ({family: c or [k_p, k_d]}), from a ``baselines.json``
    of ``jaxfml control`` or a ``surrogate_eval.json`` of ``jaxfml train-ppo``.

    Raises:
      ConfigError: the file is neither.
    """
    try:
        rec = json.loads(Path(path).read_text())
        if "sweep" in rec:
            return {f: v["best"] for f, v in rec["sweep"].items()}
        return dict(rec["summary"]["baseline_settings"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{path}: not a baselines.json or surrogate_eval.json ({exc})") \
            from exc
