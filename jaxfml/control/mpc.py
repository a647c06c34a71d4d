"""Model predictive control by gradient descent through the FML rollout (paper section 4.2).

At t_n, minimise a cost of the predicted (C_D, C_L) over (u_n..u_{n+n_P-1}) in
[-1, 1]^{n_P} and apply u_n* only. Two costs:

* ``"terminal"`` (the paper's eq. 4.12): J(t_n + T_P), the moving average of the last 50
  samples at the end of the horizon, i.e. the known V_{n-49+n_P}..V_n followed by the n_P
  predicted ones.
* ``"summed"``: the mean of J(t_{n+k}) over k = 1..n_P, which weighs every step of the
  horizon instead of its last window only.

Either may add ``rate`` * mean((u_{k} - u_{k-1})^2) over the plan (u_{n-1} known), a
control-rate penalty.

Beyond the paper, the plan may be a residual one (``residual`` = rho > 0): it holds
corrections d_k = rho tanh(z_k) to the PD lift law closed around the model's own
predictions inside the horizon, u_k = 0.5 u_{k-1} + 0.5 clip(a_PD(V_k, V_{k-1}) + d_k)
(the smoothing of :func:`jaxfml.control.env.smooth`). The zero plan is then the PD law
itself, so the search starts from the classical controller and keeps a bounded distance
from it, where the model has seen data. A residual plan may look ``tail`` steps further
than it plans: the PD law alone runs on after the n_P corrections, and the cost is taken
at the end of that run (the base policy as the cost-to-go beyond the horizon, as in
Bertsekas's rollout algorithm), so a correction is judged by the drag it leaves behind.

The box is handled by the reparametrisation u = tanh(z); Adam (optax) runs inside one
jitted ``lax.while_loop``. Each iteration evaluates the rollout once (``value_and_grad``),
keeps the best plan seen so far and applies that one, not the last iterate. ``tol = 0``
runs every iteration; ``tol > 0`` stops once an iteration improves on the best cost by
less than ``tol``. The plan is warm started from the previous best one, shifted by a step.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxfml.control.baselines import lift_action
from jaxfml.control.cost import W_LIFT, WINDOW, cost
from jaxfml.control.env import smooth
from jaxfml.errors import ConfigError
from jaxfml.fml.model import Model
from jaxfml.fml.rollout import make_rollout

Z_MAX = 3.0
"""|z| bound of the tanh parametrisation (u up to 0.995); keeps gradients alive."""

MODES = ("terminal", "summed")


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """Attributes:
      horizon: n_P steps of 0.1 (paper: 20, T_P = 2.0).
      iters: Adam iterations per decision (the most, with ``tol > 0``).
      lr: Adam learning rate on z.
      tol: stop once an iteration improves the best J by less than this (0: never stop).
      w_lift: w_L in J.
      mode: ``"terminal"`` (the paper's J(t_n + T_P)) or ``"summed"`` (mean J over the
        horizon).
      rate: weight of the control-rate penalty mean((u_k - u_{k-1})^2) (0: none, as in
        the paper).
      residual: rho of a residual plan around the PD lift law (0: the plan is u itself,
        as in the paper); the law's gains are then an argument of each decision.
      tail: steps the PD law runs on, uncorrected, after a residual plan before the cost
        is taken (0: none); the terminal cost is then J at the end of the tail, and the
        summed cost and the rate penalty cover the plan and the tail together.
    """

    horizon: int = 20
    iters: int = 40
    lr: float = 0.1
    tol: float = 0.0
    w_lift: float = W_LIFT
    mode: str = "terminal"
    rate: float = 0.05
    residual: float = 0.0
    tail: int = 0

    def __post_init__(self):
        if not (1 <= self.horizon <= 200):
            raise ConfigError(f"horizon must be in [1, 200] steps, got {self.horizon}")
        if not (np.isfinite(self.residual) and 0.0 <= self.residual <= 2.0):
            raise ConfigError(f"residual must be in [0, 2], got {self.residual}")
        if self.iters < 1 or not self.lr > 0 or not self.tol >= 0 or not self.rate >= 0:
            raise ConfigError("need iters >= 1, lr > 0, tol >= 0, rate >= 0")
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {MODES}, got {self.mode!r}")
        if not 0 <= self.tail <= 200 or (self.tail and not self.residual):
            raise ConfigError(f"tail must be in [0, 200] steps and needs a residual plan, got "
                              f"tail = {self.tail}, residual = {self.residual}")

    def to_dict(self) -> dict:
        """The settings as stored with closed-loop runs; a plain plan (residual 0) leaves
        ``residual`` and ``tail`` out, so runs stored before residual plans existed keep
        their key."""
        d = dataclasses.asdict(self)
        if not self.residual:
            d.pop("residual")
            d.pop("tail")
        return d


class MPCInfo(NamedTuple):
    """cost_before: the objective (J plus the rate penalty) of the warm-start plan;
    cost_after: that of the applied (best) plan; iterations: Adam steps taken."""

    cost_before: jnp.ndarray
    cost_after: jnp.ndarray
    iterations: jnp.ndarray


PAPER = MPCConfig(rate=0.0)
"""The paper's formulation: terminal cost J(t_n + 2.0), no control penalty."""
DEFAULT = MPCConfig()
"""The best formulation measured by ``jaxfml mpc-study`` (docs/results_history.md, "What
limits MPC"): the paper's terminal cost with a control-rate penalty of 0.05, on a flow
map trained without input noise."""
SUMMED = MPCConfig(mode="summed", rate=0.1)
"""The best formulation ``jaxfml mpc-study`` measured on an FML-1 trained with input noise
0.03 and refined with the PD law (docs/results_history.md, "Noise on the flow map's
inputs"): the mean J over the horizon with a control-rate penalty of 0.1."""
PD_TAIL = MPCConfig(residual=0.1, tail=80, mode="terminal", rate=0.1, iters=10)
"""The ``quick`` preset's MPC: corrections of at most 0.1 to the PD lift law over the
paper's horizon of 2.0, then the law alone for 8.0 more, J taken at the end, a rate
penalty of 0.1 and 10 Adam iterations. Through the n_M = 50 FML-1 the bound 0.3 gave
28.6% at Re 300 over four starts where ``SUMMED`` gave 19.2% (docs/results_history.md,
"The flow map's error along controlled runs"); 10 iterations did better than 40 (28.1%)
at a quarter of the cost. On the models shipped from commit 3f256a9 the bound 0.1 gave
28.5% against 26.8% for 0.3 over the same four starts, and kept the model's C_D error
along the runs at 1.1-1.5% against 1.8-2.5% (docs/results_history.md)."""


def horizon_cost(v_window, pred, mode: str, w_lift: float = W_LIFT):
    """Cost of predictions ``pred`` [n_P, 2] after the known samples ``v_window`` [>= 50, 2].

    ``"terminal"``: J over the last 50 samples of [v_window, pred]. ``"summed"``: the mean of
    J over the windows ending at each predicted sample (running sums, so O(n_P))."""
    seq = jnp.concatenate([v_window[-WINDOW:], pred])
    if mode == "terminal":
        return cost(seq[-WINDOW:], w_lift)
    csum = jnp.cumsum(jnp.concatenate([jnp.zeros((1, 2), seq.dtype), seq]), axis=0)
    means = (csum[WINDOW + 1:] - csum[1:-WINDOW]) / WINDOW  # windows ending at n+1..n+n_P
    return jnp.mean(means[:, 0] + w_lift * jnp.abs(means[:, 1]))


def pd_control(gains, v_hist, u_prev, d):
    """u_k = smooth(u_{k-1}, a_PD(V_k, V_{k-1}) + d_k): the PD lift law with ``gains``
    [k_p, k_d] on the last two samples of ``v_hist`` [>= 2, 2], corrected by ``d``."""
    return smooth(u_prev, lift_action(gains, v_hist[-1, 1], v_hist[-2, 1]) + d)


def make_pd_rollout(model: Model) -> Callable:
    """Returns ``rollout(params, norm, v_hist, u_past, d, gains) -> (u [T], V [T, 2])``:
    G driven by the PD lift law with ``gains`` [k_p, k_d] on its own predictions plus the
    corrections ``d`` [T], u_k = smooth(u_{k-1}, a_PD(V_k, V_{k-1}) + d_k); ``v_hist``
    [n_M + 1, 2] and ``u_past`` [n_M] as in :func:`jaxfml.fml.rollout.make_rollout`.

    Raises:
      ConfigError: n_M = 0 (the law needs C_L(t_{k-1})).
    """
    if model.config.n_m < 1:
        raise ConfigError("the PD law inside the horizon needs n_M >= 1")

    def rollout(params, norm, v_hist, u_past, d, gains):
        def step(carry, d_k):
            vh, uh = carry
            u_k = pd_control(gains, vh, uh[-1], d_k)
            u_win = jnp.concatenate([uh, u_k[None]])
            v_next = model.apply(params, norm, vh, u_win)
            return (jnp.concatenate([vh[1:], v_next[None]]), u_win[1:]), (u_k, v_next)

        _, (u, v) = jax.lax.scan(step, (v_hist, u_past), d)
        return u, v

    return rollout


def make_mpc(model: Model, cfg: MPCConfig = DEFAULT) -> Callable:
    """Returns ``mpc(fml_params, norm, v_window, u_window, plan, gains=None) -> (u_n,
    plan, MPCInfo)``.

    Args (of the returned function):
      v_window: [>= 50, 2] recent (C_D, C_L), oldest first, V_n last.
      u_window: [n_M] u_{n-n_M}..u_{n-1}.
      plan: [n_P] previous plan in z (zeros to start); the returned plan is the best one
        found, shifted by one step.
      gains: [k_p, k_d] of the PD law a residual plan corrects (only then).

    Raises:
      ConfigError: a residual ``cfg`` called without gains, or gains without one.
    """
    n_m = model.config.n_m
    rollout = make_rollout(model)
    pd_rollout = make_pd_rollout(model) if cfg.residual else None
    opt = optax.adam(cfg.lr)

    def plan_controls(z, fml_params, norm, v_window, u_window, gains):
        """(u [n_P], predicted V [n_P, 2]) of the plan z."""
        v_hist = v_window[-(n_m + 1):]
        if pd_rollout is None:
            u = jnp.tanh(z)
            return u, rollout(fml_params, norm, v_hist, u_window, u)
        d = jnp.concatenate([cfg.residual * jnp.tanh(z), jnp.zeros(cfg.tail, z.dtype)])
        return pd_rollout(fml_params, norm, v_hist, u_window, d, gains)

    def objective(z, fml_params, norm, v_window, u_window, gains):
        u, pred = plan_controls(z, fml_params, norm, v_window, u_window, gains)
        j = horizon_cost(v_window, pred, cfg.mode, cfg.w_lift)
        if cfg.rate:
            du = jnp.diff(jnp.concatenate([u_window[-1:], u]))
            j = j + cfg.rate * jnp.mean(du**2)
        return j

    def mpc(fml_params, norm, v_window, u_window, plan, gains=None):
        if (gains is None) != (pd_rollout is None):
            raise ConfigError("a residual MPC needs the PD gains it corrects, and only it")
        value_grad = jax.value_and_grad(objective)
        args = (fml_params, norm, v_window, u_window, gains)
        inf = jnp.asarray(jnp.inf, v_window.dtype)

        def cond(c):
            k, gain = c[2], c[-1]
            return (k < cfg.iters) & ((cfg.tol == 0) | (gain >= cfg.tol))

        def body(c):
            z, s, k, best_j, best_z, j0, _ = c
            j, g = value_grad(z, *args)  # J(z_k): one rollout per iteration
            better = j < best_j
            # The first iteration has no earlier best to gain on: never stop after it.
            gain = jnp.where(k == 0, inf, jnp.where(better, best_j - j, 0.0))
            best_z = jnp.where(better, z, best_z)
            best_j = jnp.minimum(j, best_j)
            up, s = opt.update(g, s, z)
            z = jnp.clip(optax.apply_updates(z, up), -Z_MAX, Z_MAX)
            return z, s, k + 1, best_j, best_z, jnp.where(k == 0, j, j0), gain

        z, _, k, best_j, best_z, j0, _ = jax.lax.while_loop(
            cond, body, (plan, opt.init(plan), 0, inf, plan, inf, inf))
        j_last = objective(z, *args)  # the last Adam step's plan is not evaluated in the loop
        best_z = jnp.where(j_last < best_j, z, best_z)
        best_j = jnp.minimum(j_last, best_j)
        if pd_rollout is None:
            u_now = jnp.tanh(best_z[0])
        else:  # the plan's first step, which needs no prediction
            u_now = pd_control(gains, v_window, u_window[-1],
                               cfg.residual * jnp.tanh(best_z[0]))
        shifted = jnp.concatenate([best_z[1:], best_z[-1:]])
        return u_now, shifted, MPCInfo(j0, best_j, k)

    return mpc
