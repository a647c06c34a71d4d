import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfml.cfd import ConfigError
from jaxfml.control.cost import WINDOW, cost
from jaxfml.control.env import (
    EPISODE,
    check_history,
    make_surrogate_env,
    observe,
    smooth,
)
from jaxfml.control.mpc import MPCConfig, make_mpc


def test_cost_matches_numpy():
    rng = np.random.default_rng(0)
    v = rng.normal([1.4, 0.1], [0.05, 0.6], size=(WINDOW, 2))
    want = v[:, 0].mean() + 0.2 * abs(v[:, 1].mean())
    np.testing.assert_allclose(float(cost(jnp.asarray(v))), want, rtol=1e-6)


def test_smoothing_and_state_layout():
    assert float(smooth(0.4, 1.0)) == pytest.approx(0.7)
    assert float(smooth(-0.8, -3.0)) == pytest.approx(-0.9)  # a_n is clipped to [-1, 1]
    from jaxfml.control.env import EnvState

    v = jnp.arange(2 * 60, dtype=jnp.float32).reshape(60, 2)  # V_k = (2k, 2k + 1), k = n - 59..n
    u = jnp.asarray([10.0, 11.0, 12.0])  # u_{n-3}, u_{n-2}, u_{n-1}
    s = observe(EnvState(v, u, jnp.int32(0)), n_m=3)
    # s_n = (V_n, V_{n-1}, V_{n-2}, V_{n-3}; u_{n-1}, u_{n-2}, u_{n-3}): 3 n_M + 2 numbers.
    np.testing.assert_array_equal(np.asarray(s), [118, 119, 116, 117, 114, 115, 112, 113,
                                                  12, 11, 10])
    # A shorter memory is the newest part of the same state.
    s1 = observe(EnvState(v, u, jnp.int32(0)), n_m=1)
    np.testing.assert_array_equal(np.asarray(s1), [118, 119, 116, 117, 12])


def test_a_controller_observes_at_most_the_models_memory(surrogate):
    from jaxfml.control.env import with_memory

    model, p = surrogate
    env = make_surrogate_env(model)
    short = with_memory(env, 1)
    state = env.reset(p, jax.random.PRNGKey(0))
    assert short.obs_size == 5 and short.observe(state).shape == (5,)
    np.testing.assert_array_equal(np.asarray(short.observe(state)),
                                  np.asarray(env.observe(state))[[0, 1, 2, 3, 8]])
    with pytest.raises(ConfigError, match="0 to n_M = 3 steps"):
        with_memory(env, 4)


def test_surrogate_env_step_reward_and_episode(surrogate):
    model, p = surrogate
    env = make_surrogate_env(model)
    state = env.reset(p, jax.random.PRNGKey(3))
    assert state.v_window.shape == (WINDOW, 2) and state.u_window.shape == (3,)
    step = jax.jit(env.step)
    new, reward, done = step(p, state, jnp.float32(0.6))
    assert float(new.u_window[-1]) == pytest.approx(0.3)  # 0.5 * 0 + 0.5 * 0.6
    v_next = model.apply(p.fml_params, p.norm, state.v_window[-4:],
                         jnp.concatenate([state.u_window, jnp.asarray([0.3])]))
    np.testing.assert_allclose(np.asarray(new.v_window[-1]), np.asarray(v_next), rtol=1e-6)
    w = np.asarray(new.v_window[-WINDOW:], np.float64)
    np.testing.assert_allclose(float(reward), -(w[:, 0].mean() + 0.2 * abs(w[:, 1].mean())),
                               rtol=1e-5)
    assert not bool(done)
    s = state
    for _ in range(EPISODE):
        s, _, done = step(p, s, jnp.float32(0.0))
    assert bool(done) and int(s.t) == EPISODE


def test_mpc_lowers_predicted_cost_within_bounds_and_compiles_once(surrogate):
    model, p = surrogate
    mpc = jax.jit(make_mpc(model, MPCConfig(iters=30, lr=0.2)))
    v = p.histories[0, -WINDOW:]
    u_past = jnp.zeros(3)
    plan = jnp.zeros(20)
    u, plan2, info = mpc(p.fml_params, p.norm, v, u_past, plan)
    assert float(info.cost_after) < float(info.cost_before) - 1e-4
    assert -1.0 <= float(u) <= 1.0 and plan2.shape == (20,)
    assert int(info.iterations) == 30
    size = mpc._cache_size()
    mpc(p.fml_params, p.norm, v + 0.01, u_past + 0.1, plan2)
    assert mpc._cache_size() == size


def _small_mpc_problem(surrogate):
    """The ``surrogate`` fixture's G and the last 50 samples of its sine wake (J is not
    convex in z there)."""
    model, p = surrogate
    return model, p.fml_params, p.norm, p.histories[0, -WINDOW:], jnp.zeros(3)


def test_mpc_early_stop(surrogate):
    model, params, norm, v, u_past = _small_mpc_problem(surrogate)
    mpc = jax.jit(make_mpc(model, MPCConfig(iters=200, lr=0.05, tol=1e-3)))
    *_, info = mpc(params, norm, v, u_past, jnp.zeros(20))
    assert 1 <= int(info.iterations) < 200


def _reference_iterates(model, params, norm, v, u_past, cfg, plan):
    """J at every iterate of a plain Python Adam loop on the same objective."""
    import optax

    from jaxfml.control.mpc import Z_MAX, horizon_cost
    from jaxfml.fml.rollout import make_rollout

    roll = make_rollout(model)
    n = model.config.n_m + 1
    f = lambda z: horizon_cost(v, roll(params, norm, v[-n:], u_past, jnp.tanh(z)), cfg.mode)
    opt = optax.adam(cfg.lr)
    z, s, out = plan, opt.init(plan), []
    for _ in range(cfg.iters):
        j, g = jax.value_and_grad(f)(z)
        out.append((float(j), z))
        up, s = opt.update(g, s, z)
        z = jnp.clip(optax.apply_updates(z, up), -Z_MAX, Z_MAX)
    out.append((float(f(z)), z))
    return out


def test_mpc_without_tolerance_runs_every_iteration_and_applies_the_best_plan(surrogate):
    # A step size this large makes J go up and down; tol = 0 must still run all 25
    # iterations, and the applied control must be the best iterate's, not the last one's.
    model, params, norm, v, u_past = _small_mpc_problem(surrogate)
    cfg = MPCConfig(iters=25, lr=1.0, rate=0.0)
    plan = jnp.zeros(20)
    u, shifted, info = jax.jit(make_mpc(model, cfg))(params, norm, v, u_past, plan)
    ref = _reference_iterates(model, params, norm, v, u_past, cfg, plan)
    js = np.asarray([j for j, _ in ref])
    assert np.any(np.diff(js) > 0)  # the cost does rise along the way
    assert int(info.iterations) == 25
    best = int(np.argmin(js))
    assert best != len(js) - 1  # the last iterate is not the best one here
    np.testing.assert_allclose(float(info.cost_after), js[best], rtol=1e-5)
    np.testing.assert_allclose(float(info.cost_before), js[0], rtol=1e-5)
    np.testing.assert_allclose(float(u), np.tanh(float(ref[best][1][0])), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(shifted[:-1]), np.asarray(ref[best][1][1:]),
                               rtol=1e-4, atol=1e-6)
    assert float(info.cost_after) <= float(info.cost_before)


def test_mpc_evaluates_the_rollout_once_per_iteration(surrogate, monkeypatch):
    import jaxfml.control.mpc as mpc_mod

    calls = []
    real = mpc_mod.make_rollout

    def counting(model):
        roll = real(model)

        def rollout(*a):
            calls.append(1)
            return roll(*a)

        return rollout

    monkeypatch.setattr(mpc_mod, "make_rollout", counting)
    model, params, norm, v, u_past = _small_mpc_problem(surrogate)
    jax.make_jaxpr(mpc_mod.make_mpc(model, MPCConfig(iters=10)))(params, norm, v, u_past,
                                                                 jnp.zeros(20))
    # One rollout in the loop body (value and gradient together), one for the last iterate.
    assert len(calls) == 2


def test_summed_cost_is_the_mean_of_the_moving_window_costs():
    from jaxfml.control.mpc import horizon_cost

    rng = np.random.default_rng(2)
    known = rng.normal([1.4, 0.1], [0.05, 0.6], (WINDOW + 7, 2))
    pred = rng.normal([1.3, -0.2], [0.05, 0.6], (12, 2))
    seq = np.concatenate([known[-WINDOW:], pred])
    want = np.mean([seq[k + 1:k + 1 + WINDOW, 0].mean()
                    + 0.2 * abs(seq[k + 1:k + 1 + WINDOW, 1].mean()) for k in range(12)])
    got = horizon_cost(jnp.asarray(known), jnp.asarray(pred), "summed")
    np.testing.assert_allclose(float(got), want, rtol=1e-5)
    term = horizon_cost(jnp.asarray(known), jnp.asarray(pred), "terminal")
    np.testing.assert_allclose(float(term), seq[-WINDOW:, 0].mean()
                               + 0.2 * abs(seq[-WINDOW:, 1].mean()), rtol=1e-6)


def test_mpc_rate_penalty_smooths_the_plan(surrogate):
    model, p = surrogate
    v, u_past = p.histories[0, -WINDOW:], jnp.zeros(3)

    def roughness(rate):
        mpc = make_mpc(model, MPCConfig(iters=60, lr=0.3, rate=rate))
        _, plan, _ = mpc(p.fml_params, p.norm, v, u_past, jnp.zeros(20))
        return float(jnp.mean(jnp.diff(jnp.tanh(plan)) ** 2))

    assert roughness(10.0) < roughness(0.0)


@pytest.mark.parametrize("v_shape, u_shape, bad, match", [
    ((3, 2), (3,), False, "QoI history"),
    ((50, 2), (4,), False, "n_M = 3"),
    ((50, 2), (3,), True, "NaN"),
])
def test_bad_histories_are_refused(v_shape, u_shape, bad, match):
    v, u = np.ones(v_shape), np.zeros(u_shape)
    if bad:
        v[5, 1] = np.nan
    with pytest.raises(ConfigError, match=match):
        check_history(v, u, n_m=3)


def test_mpc_config_validation():
    with pytest.raises(ConfigError):
        MPCConfig(horizon=0)
    with pytest.raises(ConfigError):
        MPCConfig(iters=0)
    with pytest.raises(ConfigError, match="mode"):
        MPCConfig(mode="sum")
    with pytest.raises(ConfigError):
        MPCConfig(rate=float("nan"))


def test_gym_wrapper_follows_the_api(surrogate):
    from jaxfml.control.gym import SurrogateGymEnv

    model, p = surrogate
    env = SurrogateGymEnv(model, p.fml_params, p.norm, p.histories)
    obs, info = env.reset(seed=1)
    assert obs.shape == env.observation_space.shape == (11,) and info == {}
    obs2, reward, terminated, truncated, info = env.step(np.array([0.5], np.float32))
    assert obs2.shape == (11,) and np.isfinite(reward) and not terminated and not truncated
    assert info["u"] == pytest.approx(0.25)
    for _ in range(199):
        *_, truncated, _ = env.step(env.action_space.sample())
    assert truncated
    with pytest.raises(RuntimeError, match="reset"):  # no stepping past truncation
        env.step(np.array([0.0], np.float32))
    obs_again, _ = env.reset(seed=1)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan]))
    for bad in (np.zeros((1, 1)), "0.5", True, np.array([True]), [0.1, 0.2]):
        with pytest.raises(ValueError, match="one number"):
            env.step(bad)
    with pytest.raises(ValueError, match="NaN"):
        SurrogateGymEnv(model, p.fml_params, p.norm, np.full((1, 60, 2), np.nan))
    with pytest.raises(ValueError, match="histories must be"):
        SurrogateGymEnv(model, p.fml_params, p.norm, np.ones((1, 10, 2)))
    np.testing.assert_array_equal(obs_again, obs)


def test_gym_wrapper_passes_gymnasiums_checker(surrogate):
    checker = pytest.importorskip("gymnasium.utils.env_checker")
    from jaxfml.control.gym import SurrogateGymEnv

    model, p = surrogate
    checker.check_env(SurrogateGymEnv(model, p.fml_params, p.norm, p.histories),
                      skip_render_check=True)


def test_episode_start_needs_a_full_cost_window():
    from jaxfml.control.env import initial_state

    with pytest.raises(ConfigError, match=">= 50 samples"):
        initial_state(jnp.ones((40, 2)), n_m=3)
    assert initial_state(jnp.ones((60, 2)), n_m=3).v_window.shape == (50, 2)


def test_pd_rollout_closes_the_lift_law_around_the_models_own_predictions(surrogate):
    from jaxfml.control.baselines import lift_action
    from jaxfml.control.mpc import make_pd_rollout

    model, params, norm, v, u_past = _small_mpc_problem(surrogate)
    gains, d = jnp.asarray([-0.8, -0.3]), jnp.asarray([0.0, 0.2, -0.4, 0.1, 0.0])
    u, pred = make_pd_rollout(model)(params, norm, v[-4:], u_past, d, gains)
    vh, uh = np.asarray(v[-4:]), np.asarray(u_past)
    for k in range(5):  # step by step: the law reads the last two (predicted) samples
        u_k = smooth(uh[-1], lift_action(gains, vh[-1, 1], vh[-2, 1]) + d[k])
        v_next = model.apply(params, norm, jnp.asarray(vh), jnp.append(uh, u_k))
        assert float(u[k]) == pytest.approx(float(u_k), abs=1e-6)
        np.testing.assert_allclose(np.asarray(pred[k]), np.asarray(v_next), atol=1e-6)
        vh, uh = np.vstack([vh[1:], np.asarray(v_next)[None]]), np.append(uh[1:], u_k)


def test_residual_mpc_starts_from_the_pd_law_and_only_improves_on_it(surrogate):
    from jaxfml.control.baselines import lift_action
    from jaxfml.control.mpc import horizon_cost, make_pd_rollout

    model, params, norm, v, u_past = _small_mpc_problem(surrogate)
    cfg = MPCConfig(iters=30, lr=0.2, residual=0.3, rate=0.0)
    gains = jnp.asarray([-0.5, -0.375])
    u, _, info = jax.jit(make_mpc(model, cfg))(params, norm, v, u_past, jnp.zeros(20), gains)
    _, pred = make_pd_rollout(model)(params, norm, v[-4:], u_past, jnp.zeros(20), gains)
    # The zero plan is the PD law: its cost is where the search starts from.
    assert float(info.cost_before) == pytest.approx(float(horizon_cost(v, pred, "terminal")),
                                                    rel=1e-6)
    assert float(info.cost_after) < float(info.cost_before)
    pd_now = smooth(u_past[-1], lift_action(gains, v[-1, 1], v[-2, 1]))
    assert abs(float(u) - float(pd_now)) <= 0.5 * 0.3 + 1e-6  # smoothing halves the bound
    with pytest.raises(ConfigError, match="gains"):
        make_mpc(model, cfg)(params, norm, v, u_past, jnp.zeros(20))
    with pytest.raises(ConfigError, match="residual"):
        MPCConfig(residual=3.0)
    with pytest.raises(ConfigError, match="tail"):
        MPCConfig(tail=5)
    # With a tail the law runs on uncorrected for 10 more steps before the cost is taken.
    tail = MPCConfig(iters=1, residual=0.3, rate=0.0, tail=10)
    *_, info = make_mpc(model, tail)(params, norm, v, u_past, jnp.zeros(20), gains)
    _, pred = make_pd_rollout(model)(params, norm, v[-4:], u_past, jnp.zeros(30), gains)
    assert float(info.cost_before) == pytest.approx(float(horizon_cost(v, pred, "terminal")),
                                                    rel=1e-6)
