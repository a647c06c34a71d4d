"""A Gymnasium-style wrapper of the surrogate environment for outside RL libraries.

``SurrogateGymEnv`` follows the Gymnasium API (``reset(seed=None) -> (obs, info)``,
``step(action) -> (obs, reward, terminated, truncated, info)``, ``observation_space``,
``action_space``). It subclasses ``gymnasium.Env`` and uses ``gymnasium.spaces.Box`` when
``gymnasium`` is installed (``pip install jaxfml[gym]``) and works without it otherwise.
Each call runs the jitted JAX step on the host, one environment at a time.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxfml.control.env import EPISODE, SurrogateParams, make_surrogate_env, window_length

try:
    import gymnasium
    from gymnasium import spaces

    _Base = gymnasium.Env
except ImportError:  # gymnasium is optional
    gymnasium, spaces, _Base = None, None, object


class _Box:
    """Minimal stand-in for ``gymnasium.spaces.Box`` when gymnasium is absent."""

    def __init__(self, low, high, shape, dtype):
        self.low, self.high, self.shape, self.dtype = low, high, shape, dtype
        self._rng = np.random.default_rng(0)

    def sample(self):
        return self._rng.uniform(self.low, self.high, self.shape).astype(self.dtype)


class SurrogateGymEnv(_Base):
    """The FML surrogate: observation s_n (3 n_M + 2), action a_n in [-1, 1]."""

    metadata = {"render_modes": []}

    def __init__(self, model, fml_params, norm, histories):
        h = np.asarray(histories)
        need = window_length(model.config.n_m)
        if h.ndim != 3 or h.shape[2] != 2 or h.shape[0] < 1 or h.shape[1] < need:
            raise ValueError(f"histories must be [H >= 1, L >= {need}, 2] developed (C_D, C_L) "
                             f"samples, got shape {h.shape}")
        if not np.all(np.isfinite(h)):
            raise ValueError("histories contain NaN or inf")
        self._env = make_surrogate_env(model)
        self._p = SurrogateParams(fml_params, norm, jnp.asarray(histories))
        self._reset = jax.jit(self._env.reset)
        self._step = jax.jit(self._env.step)
        self._observe = jax.jit(self._env.observe)
        box = spaces.Box if spaces is not None else _Box
        self.observation_space = box(-np.inf, np.inf, (self._env.obs_size,), np.float32)
        self.action_space = box(-1.0, 1.0, (1,), np.float32)
        self._rng = None
        self._state = None

    def reset(self, *, seed: int | None = None, options=None):
        if gymnasium is not None:
            super().reset(seed=seed)  # seeds self.np_random as gymnasium expects
            rng = self.np_random
        else:
            if seed is not None or self._rng is None:
                self._rng = np.random.default_rng(seed)
            rng = self._rng
        reset_key = jax.random.PRNGKey(int(rng.integers(2**31 - 1)))
        self._state = self._reset(self._p, reset_key)
        return np.asarray(self._observe(self._state)), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if int(self._state.t) >= EPISODE:
            raise RuntimeError(f"the episode ended after {EPISODE} steps; call reset()")
        a = np.asarray(action)
        if a.shape not in ((), (1,)) or a.dtype.kind not in "fiu" or a.dtype == np.bool_:
            raise ValueError(f"action must be one number (shape (1,)), got {action!r}")
        a = a.astype(np.float32).reshape(-1)
        if not np.isfinite(a[0]):
            raise ValueError(f"action must be one finite number, got {action!r}")
        self._state, reward, _ = self._step(self._p, self._state, jnp.float32(a[0]))
        obs = np.asarray(self._observe(self._state))
        info = {"cd": float(self._state.v_window[-1, 0]), "cl": float(self._state.v_window[-1, 1]),
                "u": float(self._state.u_window[-1])}
        truncated = int(self._state.t) >= EPISODE
        return obs, float(reward), False, truncated, info
