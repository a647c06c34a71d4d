"""Controllers on the surrogate: episodes, the baseline sweep and the comparison table.

Every controller is scored the same way: ``starts`` episodes of 200 steps (T_RL = 20,
the horizon over which FML-1 is validated) from developed uncontrolled histories, applied
as it answers (``step_control``), scored by the mean predicted C_D over the episodes and
its reduction against zero control from the same starts. The baseline sweep on FML-1 runs
longer episodes scored over their closing steps (:data:`SWEEP_LENGTH`).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxfml.control import baselines
from jaxfml.control.baselines import zero_controller
from jaxfml.control.env import EPISODE, Env, EnvState, initial_state, window_length
from jaxfml.errors import ConfigError

LEARNED = ("ppo", "ppo_residual", "mpc", "gain_mpc")
"""Controllers made from the surrogate, each measured by its margin over the best baseline."""
STARTS = 4
"""Episode starts of a surrogate score (spread evenly over the developed histories)."""
ANCHOR_T = 10.0
"""Time units of each window of an anchored prediction (:func:`make_anchored_prediction`):
the whole lookahead of the residual MPC (2 of corrections and 8 of the law after them),
several shedding periods, and short enough that a Re-blind model still carries the Re of
the state it starts from."""
SWEEP_LENGTH, SWEEP_LAST = 2000, 1000
"""Episode of the baseline sweep and the steps it scores: the T = 200 of a closed-loop CFD
run scored over its last 100, as the CFD evaluation is. A 200-step episode scored whole
ranks laws by their transient: it ranked a PD law that falls into a saturated limit cycle
on the CFD (10% reduction, 26% predicted over T = 200) above one that holds 28%
(docs/design.md, section 11)."""


def make_episode(env: Env, controller: Callable, length: int = EPISODE) -> Callable:
    """Returns ``episode(env_params, state0, ctrl_params, plan0) -> (cd, cl, u)``, each
    [length]; ``controller(ctrl_params, state, plan) -> (u_n, plan)`` gives the control
    applied as it is (``step_control``), the plan is carried (MPC's warm start)."""

    def episode(env_params, state0, ctrl_params, plan0):
        def body(c, _):
            st, plan = c
            u, plan = controller(ctrl_params, st, plan)
            st, _, _ = env.step_control(env_params, st, u)
            return (st, plan), (st.v_window[-1], u)

        _, (v, u) = jax.lax.scan(body, (state0, plan0), None, length=length)
        return v[:, 0], v[:, 1], u

    return episode


def episode_starts(histories, n_m: int, starts: int = STARTS) -> EnvState:
    """``starts`` episode starts spread over developed histories [H, L, 2], cycling through
    the H histories; a batched EnvState (leading axis ``starts``)."""
    h = np.asarray(histories)
    w = window_length(n_m)
    offsets = np.linspace(0, h.shape[1] - w, starts).astype(int)
    states = [initial_state(jnp.asarray(h[i % len(h), o:o + w]), n_m)
              for i, o in enumerate(offsets)]
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)


def batched_episode(env: Env, controller: Callable, length: int = EPISODE) -> Callable:
    """:func:`make_episode` vmapped over a batch of starts and jitted:
    ``episode(env_params, states, ctrl_params, plan0) -> (cd, cl, u)``, each
    [starts, length]."""
    return jax.jit(jax.vmap(make_episode(env, controller, length),
                            in_axes=(None, 0, None, None)))


def run_episodes(env: Env, env_params, states: EnvState, controller: Callable, plan0,
                 ctrl_params, length: int = EPISODE) -> tuple[np.ndarray, np.ndarray,
                                                           np.ndarray]:
    """(cd, cl, u), each [starts, length], of one controller from every start."""
    ep = batched_episode(env, controller, length)
    return tuple(np.asarray(x) for x in ep(env_params, states, ctrl_params, plan0))


def zero_cd(env: Env, env_params, states: EnvState, length: int = EPISODE,
            last: int | None = None) -> float:
    """Mean predicted C_D under zero control from ``states`` over the ``last`` steps of
    episodes of ``length`` (default: all of a 200-step episode), the reference of a score."""
    zero, plan0 = zero_controller()
    cd = run_episodes(env, env_params, states, zero, plan0, None, length)[0]
    return float(cd[:, -(last or length):].mean())


def pick_baselines(env: Env, env_params, states: EnvState, length: int = SWEEP_LENGTH,
                   last: int | None = SWEEP_LAST) -> dict:
    """The baseline sweep (:func:`jaxfml.control.baselines.sweep`) from ``states``, each
    setting scored by the mean C_D over the ``last`` steps of an episode of ``length``
    (default: FML-1's window; ``jaxfml.presets.sweep_window`` gives each model's).

    Raises:
      ConfigError: ``last`` outside 1..``length``; the surrogate's uncontrolled episodes
        are not finite (no setting can be scored against them).
    """
    if last is not None and not 1 <= last <= length:
        raise ConfigError(f"sweep window of {last} steps outside an episode of {length}")
    zero = zero_cd(env, env_params, states, length, last)
    if not np.isfinite(zero):
        raise ConfigError(f"the surrogate's uncontrolled episodes of {length} steps are not "
                          f"finite (mean C_D {zero}); no baseline can be scored against them")
    return baselines.sweep(lambda c: make_episode(env, c, length), env_params, states, zero,
                           last)


def make_comparison(env: Env, controllers: dict, length: int = EPISODE,
                    last: int | None = None) -> Callable:
    """Returns ``compare(env_params, states) -> rows``, scoring zero control and each of
    ``controllers`` ({name: (controller, plan0, ctrl_params)}) from the same starts. Each
    controller's batched episode is jitted once, so calls with other starts of the same
    shape (another Re's histories) do not recompile.

    Args:
      length: steps of each episode (default: the 200 of a PPO episode).
      last: score the last ``last`` steps only (default: all). A prediction of a CFD run
        takes the run's length and scoring window, so the two compare like for like.

    A row has cd_mean, reduction_pct, cl_rms, u_abs, u_saturated (share of |u| > 0.95),
    all over the scored steps, and the whole curves of the first start (cd, cl, u); the
    first row is ``"zero"``.

    Raises:
      ConfigError: ``last`` outside 1..``length``.
    """
    if last is not None and not 1 <= last <= length:
        raise ConfigError(f"score window of {last} steps outside an episode of {length}")
    runs = {"zero": (*zero_controller(), None), **controllers}
    eps = {name: batched_episode(env, c, length) for name, (c, _, _) in runs.items()}
    scored = slice(-(last or length), None)

    def compare(env_params, states: EnvState) -> dict:
        out = {}
        for name, (_, plan0, cp) in runs.items():
            curves = [np.asarray(x) for x in eps[name](env_params, states, cp, plan0)]
            cd, cl, u = (x[:, scored] for x in curves)
            out[name] = {"cd_mean": float(cd.mean()), "cl_rms": float(np.sqrt((cl**2).mean())),
                         "u_abs": float(np.abs(u).mean()),
                         "u_saturated": float(np.mean(np.abs(u) > baselines.SATURATED_U)),
                         **{k: x[0].tolist() for k, x in zip(("cd", "cl", "u"), curves,
                                                              strict=True)}}
        for row in out.values():
            row["reduction_pct"] = 100.0 * (1.0 - row["cd_mean"] / out["zero"]["cd_mean"])
        return out

    return compare


def surrogate_comparison(env: Env, env_params, states: EnvState, controllers: dict,
                         length: int = EPISODE, last: int | None = None) -> dict:
    """Zero control and each controller scored once from ``states``
    (:func:`make_comparison`, episodes of ``length`` steps scored over the ``last``)."""
    return make_comparison(env, controllers, length, last)(env_params, states)


def margins(rows: dict, learned=LEARNED) -> dict:
    """The best classical baseline in ``rows`` ({name: {"reduction_pct": ...}}) and each
    learned controller's margin over it in percentage points.

    Returns:
      {"baseline_best": name, "baseline_best_pct": x, "<learned>_pct": y,
      "<learned>_margin_pts": y - x} for the learned controllers present.
    """
    classical = {n: r["reduction_pct"] for n, r in rows.items()
                 if n in baselines.FAMILIES and r.get("reduction_pct") is not None}
    out = {}
    if classical:
        best = max(classical, key=classical.get)
        out = {"baseline_best": best, "baseline_best_pct": classical[best]}
    for n in learned:
        if n in rows and rows[n].get("reduction_pct") is not None:
            out[f"{n}_pct"] = rows[n]["reduction_pct"]
            if classical:
                out[f"{n}_margin_pts"] = rows[n]["reduction_pct"] - out["baseline_best_pct"]
    return out


def recorded_state(v: np.ndarray, u: np.ndarray, n_m: int, end: int) -> EnvState:
    """The controller's state at sample ``end`` of a recorded closed-loop run.

    Args:
      v: [N, 2] recorded (C_D, C_L), v[i] after interval i; u: [N] the control applied
        in interval i (so u[i] took v[i - 1] to v[i]).
      end: index of the newest sample the state holds.

    Returns:
      EnvState holding v[end - w + 1 .. end] and the n_M controls u[end - n_M + 1 .. end]
      that produced its newest samples (w = :func:`window_length`).

    Raises:
      ConfigError: ``end`` leaves less than a window of record before it.
    """
    w = window_length(n_m)
    if len(u) != len(v):
        raise ConfigError(f"a closed-loop record holds one control per sample (the one that "
                          f"produced it): got {len(u)} controls for {len(v)} samples")
    if not w - 1 <= end < len(v):
        raise ConfigError(f"a state at sample {end} needs {w} samples of record before it "
                          f"(record of {len(v)})")
    return EnvState(jnp.asarray(v[end - w + 1:end + 1], jnp.float32),
                    jnp.asarray(u[end - n_m + 1:end + 1], jnp.float32), jnp.int32(0))


def anchor_window(last: int, longest: int) -> int:
    """Steps of the re-anchored windows over a scored window of ``last`` samples: the
    longest up to ``longest`` that tiles it exactly, so that the prediction covers every
    sample the CFD's figure does."""
    return max(d for d in range(1, max(1, min(longest, last)) + 1) if last % d == 0)


def anchor_starts(n: int, last: int, window: int, n_m: int | None = None) -> np.ndarray:
    """Newest-sample indices of the windows that tile the last ``last`` of ``n`` samples:
    each window of ``window`` steps predicts the samples after its start. Given ``n_m``,
    none when the first start has less than a controller's window of record before it
    (:func:`recorded_state`), so that the prediction covers the whole scored window or
    nothing.

    Raises:
      ConfigError: ``window`` does not divide ``last`` (:func:`anchor_window` picks one).
    """
    if window < 1 or last % window:
        raise ConfigError(f"windows of {window} steps do not tile {last} scored samples")
    starts = np.arange(n - last - 1, n - window, window)
    if n_m is not None and starts.size and starts[0] < window_length(n_m) - 1:
        return starts[:0]
    return starts


def make_anchored_prediction(env: Env, controllers: dict, window: int) -> Callable:
    """Returns ``predict(env_params, records, starts) -> rows``: each controller run on the
    surrogate for ``window`` steps from its own CFD run's state at every start
    (:func:`recorded_state`), and zero control likewise from the uncontrolled run.

    A long free-running prediction of a Re-blind surrogate forgets the Re it starts from;
    this one re-anchors the surrogate on the states the CFD run actually visited, so the
    model only has to be right where and for as long as the controller relies on it. At
    each restart the controller's own carried state starts afresh from ``plan0`` (MPC's
    warm plan, gain_mpc's held law), which the record does not hold.

    Args:
      controllers: {name: (controller, plan0, ctrl_params)}, as for :func:`make_comparison`.
      window: steps of each window.

    ``records`` is {name: (v [N, 2], u [N])} with ``"zero"`` the uncontrolled run; names
    without a controller are skipped. A row has cd_mean (the predicted mean C_D over every
    window and step) and reduction_pct against the zero row; the zero row comes first.
    """
    runs = {"zero": (*zero_controller(), None), **controllers}
    eps = {name: batched_episode(env, c, window) for name, (c, _, _) in runs.items()}

    def predict(env_params, records: dict, starts) -> dict:
        out = {}
        for name in [n for n in runs if n in records]:
            _, plan0, cp = runs[name]
            v, u = records[name]
            states = jax.tree_util.tree_map(
                lambda *x: jnp.stack(x), *[recorded_state(v, u, env.n_m, int(s))
                                           for s in starts])
            cd = np.asarray(eps[name](env_params, states, cp, plan0)[0])
            out[name] = {"cd_mean": float(cd.mean())}
        if "zero" in out:
            for row in out.values():
                row["reduction_pct"] = 100.0 * (1.0 - row["cd_mean"] / out["zero"]["cd_mean"])
        return out

    return predict
