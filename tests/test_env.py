import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfml.control.env import make_surrogate_env, pool_state, start_pool, window_length
from jaxfml.errors import ConfigError


def _record(n_traj: int = 2, steps: int = 60):
    """Trajectories whose samples and controls are their own indices, by hand."""
    j = np.arange(steps + 1, dtype=np.float32)
    V = np.stack([np.stack([100 * k + j, -j], -1) for k in range(n_traj)])
    u = np.stack([0.01 * np.arange(steps, dtype=np.float32) + k for k in range(n_traj)])
    return V, u


def test_start_pool_windows_hold_each_sample_with_the_control_that_made_it():
    V, u = _record()
    n_m = 3
    w = window_length(n_m)
    pool = start_pool(V, u, n_m, every=10)
    ends = np.arange(w - 1, 61, 10)  # 49, 59
    assert pool.shape == (2 * len(ends), w, 3)
    first = pool[0]  # trajectory 0, newest sample 49
    np.testing.assert_array_equal(first[:, :2], V[0, :w])
    assert first[0, 2] == 0.0  # the first sample has no control before it
    np.testing.assert_allclose(first[1:, 2], u[0, :w - 1])
    state = pool_state(jnp.asarray(pool[0]), n_m)
    # u_{n-1} took V_{n-1} to V_n: for V_49 the controls u[46..48].
    np.testing.assert_allclose(np.asarray(state.u_window), u[0, 46:49])
    np.testing.assert_array_equal(np.asarray(state.v_window[-1]), V[0, 49])
    assert float(pool[1, -1, 0]) == 100 + 49  # every trajectory at one end, then the next
    assert float(pool[2, -1, 0]) == 59


def test_start_pool_refuses_short_or_bad_trajectories():
    V, u = _record(steps=30)
    with pytest.raises(ConfigError, match="shorter than a window"):
        start_pool(V, u, 3)
    V, u = _record()
    with pytest.raises(ConfigError, match="must be"):
        start_pool(V, u[:, :-1], 3)
    u[0, 5] = np.nan
    with pytest.raises(ConfigError, match="NaN"):
        start_pool(V, u, 3)


def test_reset_restarts_from_the_pool_when_given_one(surrogate):
    model, params = surrogate
    n_m = model.config.n_m
    env = make_surrogate_env(model)
    V, u = _record()
    pool = jnp.asarray(start_pool(V, u, n_m, every=10))
    keys = jax.random.split(jax.random.PRNGKey(3), 16)
    states = jax.vmap(env.reset, in_axes=(None, 0))(params._replace(starts=pool), keys)
    newest = np.asarray(states.v_window[:, -1, 0])
    assert set(newest) <= set(np.asarray(pool[:, -1, 0])) and len(set(newest)) > 1
    for k in range(16):
        i = int(np.nonzero(np.asarray(pool[:, -1, 0]) == newest[k])[0][0])
        np.testing.assert_allclose(np.asarray(states.u_window[k]), np.asarray(pool[i, -n_m:, 2]))
    # Without a pool: developed histories, no control before the start.
    plain = jax.vmap(env.reset, in_axes=(None, 0))(params, keys)
    assert float(jnp.abs(plain.u_window).max()) == 0.0
