"""One environment protocol for the surrogate (here) and the CFD (closed loop).

``reset(env_params, key) -> EnvState`` and ``step(env_params, state, action) -> (EnvState,
reward, done)``; ``observe(state) -> s_n``. A controller sees only ``s_n`` (or the
``EnvState``'s QoI history, for MPC), never a flow field, so it cannot tell which
environment it drives.

State (paper eq. 4.8): s_n = (V_n..V_{n-n_M}; u_{n-1}..u_{n-n_M}), 3 n_M + 2 numbers.
Action smoothing (eq. 4.9): u_n = 0.5 u_{n-1} + 0.5 a_n, clipped to [-1, 1].
Reward (eq. 4.10): -J(t_{n+1}), J over the last 50 samples.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxfml.control.cost import WINDOW, cost
from jaxfml.errors import ConfigError
from jaxfml.fml.model import Model

SMOOTHING = 0.5
EPISODE = 200


class EnvState(NamedTuple):
    """QoI history of an episode.

    Attributes:
      v_window: [max(WINDOW, n_M + 1), 2] last (C_D, C_L) samples, oldest first.
      u_window: [n_M] last controls u_{n-n_M}..u_{n-1}.
      t: steps taken in this episode.
    """

    v_window: jnp.ndarray
    u_window: jnp.ndarray
    t: jnp.ndarray


class SurrogateParams(NamedTuple):
    """Arguments of the surrogate environment (never closed over).

    Attributes:
      fml_params, norm: the learned flow map.
      histories: [H, L, 2] developed uncontrolled (C_D, C_L) histories (u = 0).
      starts: None, or [P, W, 3] recorded states (:func:`start_pool`) that ``reset``
        restarts from instead of the developed histories: each a window of (C_D, C_L) and
        the control that produced each sample, W = :func:`window_length`.
    """

    fml_params: dict
    norm: tuple
    histories: jnp.ndarray
    starts: jnp.ndarray | None = None


class Env(NamedTuple):
    """``step`` takes the raw action a_n and applies the smoothing; ``step_control`` applies
    a control u_n as it is (MPC); both return (state, reward, done)."""

    reset: Callable
    step: Callable
    observe: Callable
    n_m: int
    obs_size: int
    step_control: Callable | None = None


def window_length(n_m: int) -> int:
    return max(WINDOW, n_m + 1)


def observe(state: EnvState, n_m: int) -> jnp.ndarray:
    """s_n = (V_n..V_{n-n_M}; u_{n-1}..u_{n-n_M}) flattened newest first, [3 n_M + 2]: the
    newest n_M steps of a history that may be longer (a controller that sees less than
    the model it runs on)."""
    v = state.v_window[-(n_m + 1):][::-1]
    u = state.u_window[state.u_window.shape[0] - n_m:][::-1]
    return jnp.concatenate([v.reshape(-1), u])


def with_memory(env: Env, memory: int) -> Env:
    """``env`` observed over the newest ``memory`` steps of its history: a controller's
    state s_n shorter than the model's n_M (the model still steps on all of it).

    Raises:
      ConfigError: ``memory`` outside [0, env.n_m].
    """
    if not 0 <= memory <= env.n_m:
        raise ConfigError(f"a controller can observe 0 to n_M = {env.n_m} steps of the "
                          f"history, not {memory}")
    return env._replace(observe=lambda s: observe(s, memory), obs_size=3 * memory + 2)


def smooth(u_prev, action):
    """u_n = (1 - alpha) u_{n-1} + alpha a_n, alpha = 0.5, clipped to [-1, 1]."""
    return jnp.clip((1 - SMOOTHING) * u_prev + SMOOTHING * jnp.clip(action, -1.0, 1.0),
                    -1.0, 1.0)


def initial_state(history: jnp.ndarray, n_m: int) -> EnvState:
    """An episode start from the last samples of an uncontrolled history [L, 2].

    Raises:
      ConfigError: the history is shorter than the controller's window.
    """
    w = window_length(n_m)
    if history.shape[0] < w:
        raise ConfigError(f"an episode needs a history of >= {w} samples (the cost window "
                          f"and n_M = {n_m}), got {history.shape[0]}")
    return EnvState(history[-w:], jnp.zeros((n_m,), history.dtype), jnp.int32(0))


def controls_by_sample(u: np.ndarray) -> np.ndarray:
    """Controls [..., S] in a data set's layout (u[..., j] takes V[..., j] to V[..., j + 1])
    as a closed-loop record holds them, [..., S + 1]: the control that produced each
    sample, 0 before the first."""
    u = np.asarray(u, np.float32)
    return np.concatenate([np.zeros_like(u[..., :1]), u], axis=-1)


def start_pool(V: np.ndarray, u: np.ndarray, n_m: int, every: int = 10) -> np.ndarray:
    """Recorded states to restart episodes from: windows of trajectories every ``every``
    samples.

    Args:
      V: [N, S + 1, 2] recorded (C_D, C_L); u: [N, S] controls, u[:, j] takes V[:, j] to
        V[:, j + 1] (a data set's layout, :class:`jaxfml.data.dataset.Dataset`).

    Returns:
      [P, W, 3]: (C_D, C_L, the control that produced that sample) over W =
      :func:`window_length` samples, newest last; P = N x the windows that fit.

    Raises:
      ConfigError: trajectories shorter than a window, or non-finite values.
    """
    V, u = np.asarray(V, np.float32), np.asarray(u, np.float32)
    w = window_length(n_m)
    if V.ndim != 3 or V.shape[2] != 2 or u.shape != (V.shape[0], V.shape[1] - 1):
        raise ConfigError(f"start pool: V must be [N, S + 1, 2] and u [N, S], got {V.shape} "
                          f"and {u.shape}")
    if V.shape[1] < w:
        raise ConfigError(f"start pool: trajectories of {V.shape[1]} samples are shorter than "
                          f"a window of {w}")
    if not (np.all(np.isfinite(V)) and np.all(np.isfinite(u))):
        raise ConfigError("start pool: trajectories contain NaN or inf")
    rec = np.concatenate([V, controls_by_sample(u)[..., None]], axis=-1)
    ends = np.arange(w - 1, V.shape[1], every)
    return np.concatenate([rec[:, e - w + 1:e + 1] for e in ends]).astype(np.float32)


def pool_state(window: jnp.ndarray, n_m: int) -> EnvState:
    """The episode start a window [W, 3] of :func:`start_pool` holds."""
    return EnvState(window[:, :2], window[window.shape[0] - n_m:, 2], jnp.int32(0))


def push(state: EnvState, v_next, u_now) -> EnvState:
    """Appends V_{n+1} and u_n to the QoI history (shared by the surrogate and the CFD)."""
    return EnvState(jnp.concatenate([state.v_window[1:], v_next[None]]),
                    jnp.concatenate([state.u_window[1:], jnp.reshape(u_now, (1,))]),
                    state.t + 1)


def check_history(v_window, u_window, n_m: int) -> None:
    """Host-side validation of a QoI history handed to a controller."""
    v, u = np.asarray(v_window), np.asarray(u_window)
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < n_m + 1:
        raise ConfigError(f"QoI history must be [>= {n_m + 1}, 2], got {v.shape}")
    if u.shape != (n_m,):
        raise ConfigError(f"control history must have n_M = {n_m} entries, got {u.shape}")
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(u))):
        raise ConfigError("QoI or control history contains NaN or inf")


def make_surrogate_env(model: Model) -> Env:
    """The FML surrogate as an environment (paper section 4.1)."""
    n_m = model.config.n_m
    w = window_length(n_m)

    def reset(p: SurrogateParams, key) -> EnvState:
        if p.starts is not None:  # recorded states (train_ppo's restart pool)
            return pool_state(p.starts[jax.random.randint(key, (), 0, p.starts.shape[0])],
                              n_m)
        pick, offset = jax.random.split(key)
        h = p.histories[jax.random.randint(pick, (), 0, p.histories.shape[0])]
        start = jax.random.randint(offset, (), 0, h.shape[0] - w + 1)
        return initial_state(jax.lax.dynamic_slice_in_dim(h, start, w), n_m)

    def step_control(p: SurrogateParams, state: EnvState, u_now):
        u_now = jnp.clip(u_now, -1.0, 1.0)
        u_in = jnp.concatenate([state.u_window, u_now[None]])
        v_next = model.apply(p.fml_params, p.norm, state.v_window[-(n_m + 1):], u_in)
        new = push(state, v_next, u_now)
        return new, -cost(new.v_window[-WINDOW:]), new.t >= EPISODE

    def step(p: SurrogateParams, state: EnvState, action):
        return step_control(p, state, smooth(state.u_window[-1], action))

    return Env(reset, step, lambda s: observe(s, n_m), n_m, 3 * n_m + 2, step_control)
