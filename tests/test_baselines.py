import jax.numpy as jnp
import numpy as np
import pytest

from jaxfml.cfd import ConfigError
from jaxfml.control import baselines
from jaxfml.control.controllers import make_set
from jaxfml.control.env import EnvState, make_surrogate_env
from jaxfml.control.evaluate import (
    episode_starts,
    make_episode,
    pick_baselines,
    run_episodes,
    zero_cd,
)


def _state(cl_prev, cl, u_prev):
    v = jnp.zeros((50, 2)).at[-2, 1].set(cl_prev).at[-1, 1].set(cl)
    return EnvState(v, jnp.asarray([0.0, u_prev], jnp.float32), jnp.int32(0))


def test_lift_feedback_hand_values():
    ctrl, plan = baselines.lift_feedback_controller()
    # a = -1 * 0.4 + 0.5 * (0.4 - 0.3) / 0.1 = 0.1;  u = 0.5 * 0.2 + 0.5 * 0.1 = 0.15
    u, plan2 = ctrl(jnp.asarray([-1.0, 0.5]), _state(0.3, 0.4, 0.2), plan)
    assert float(u) == pytest.approx(0.15, abs=1e-6) and plan2 is plan
    # a = -3 * 0.8 = -2.4 is clipped to -1 before the smoothing: u = 0.5 * 0.6 - 0.5 = -0.2
    u, _ = ctrl(jnp.asarray([-3.0, 0.0]), _state(0.8, 0.8, 0.6), plan)
    assert float(u) == pytest.approx(-0.2, abs=1e-6)


def test_constant_and_zero_controllers():
    ctrl, plan = baselines.constant_controller()
    assert float(ctrl(jnp.float32(0.4), _state(0.0, 0.5, 0.9), plan)[0]) == pytest.approx(0.4)
    assert float(ctrl(jnp.float32(1.7), _state(0.0, 0.5, 0.9), plan)[0]) == 1.0
    zero, plan = baselines.zero_controller()
    assert float(zero(None, _state(0.0, 0.5, 0.9), plan)[0]) == 0.0


def test_sweep_grids():
    assert baselines.grid("constant").shape == (21,)
    p = baselines.grid("lift_p")
    assert p.shape == (25, 2) and np.all(p[:, 1] == 0.0)
    pd = baselines.grid("lift_pd")
    assert pd.shape == (625, 2) and {0.0, -1.5, 1.5} <= set(pd[:, 1].tolist())


def test_sweep_picks_the_setting_with_the_largest_predicted_reduction(surrogate):
    model, p = surrogate
    env = make_surrogate_env(model)
    states = episode_starts(p.histories, model.config.n_m)
    zero = zero_cd(env, p, states)
    res = baselines.sweep(lambda c: make_episode(env, c), p, states, zero)
    assert set(res) == set(baselines.FAMILIES)
    for fam, r in res.items():
        red, sat = np.asarray(r["reduction_pct"]), np.asarray(r["saturated"])
        ok = sat <= baselines.MAX_SATURATED
        assert r["admissible"] == ok.any()
        best = int(np.argmax(np.where(ok, red, -np.inf))) if ok.any() else int(np.argmax(red))
        assert r["best"] == r["settings"][best]
        assert r["best_pct"] == pytest.approx(red[best])
        # The vmapped sweep scores a setting exactly as a single run of it does.
        ctrl, plan0 = baselines.make(fam)
        cd = run_episodes(env, p, states, ctrl, plan0, jnp.asarray(r["best"], jnp.float32))[0]
        assert 100 * (1 - cd.mean() / zero) == pytest.approx(r["best_pct"], abs=1e-3)
    # PD includes every P setting (k_d = 0), so its best is at least P's.
    assert res["lift_pd"]["best_pct"] >= res["lift_p"]["best_pct"] - 1e-6
    # Constant blowing at |c| = 1 is saturated on every step, so it is never picked while
    # an unsaturated level is there.
    c = np.asarray(res["constant"]["settings"])
    assert np.all(np.asarray(res["constant"]["saturated"])[np.abs(c) == 1.0] == 1.0)
    assert abs(res["constant"]["best"]) < 1.0


def test_pick_baselines_scores_the_closing_window_of_a_long_episode(surrogate):
    model, p = surrogate
    env = make_surrogate_env(model)
    states = episode_starts(p.histories, model.config.n_m)
    res = pick_baselines(env, p, states, length=60, last=20)
    zero = run_episodes(env, p, states, *baselines.zero_controller(), None, 60)[0][:, -20:]
    assert zero_cd(env, p, states, 60, 20) == pytest.approx(zero.mean(), rel=1e-6)
    for fam in ("constant", "lift_pd"):
        ctrl, plan0 = baselines.make(fam)
        best = jnp.asarray(res[fam]["best"], jnp.float32)
        cd = run_episodes(env, p, states, ctrl, plan0, best, 60)[0]
        # The pick is scored over its last 20 steps only, against zero control's same steps.
        assert 100 * (1 - cd[:, -20:].mean() / zero.mean()) == pytest.approx(
            res[fam]["best_pct"], abs=1e-3)


def test_sweep_skips_saturating_settings_unless_nothing_else_is_left(surrogate):
    model, p = surrogate
    env = make_surrogate_env(model)
    states = episode_starts(p.histories, model.config.n_m)
    zero = zero_cd(env, p, states)
    free = baselines.sweep(lambda c: make_episode(env, c), p, states, zero, max_saturated=1.0)
    # With every setting admissible the pick is the plain arg-max of the prediction.
    for r in free.values():
        assert r["best_pct"] == pytest.approx(max(r["reduction_pct"])) and r["admissible"]
    none = baselines.sweep(lambda c: make_episode(env, c), p, states, zero, max_saturated=-1.0)
    assert not none["constant"]["admissible"]
    assert none["constant"]["best_pct"] == pytest.approx(max(none["constant"]["reduction_pct"]))


def test_make_set_refuses_unknown_or_incomplete_controllers():
    with pytest.raises(ConfigError, match="unknown controller"):
        make_set(["pid"])
    with pytest.raises(ConfigError, match="setting from the sweep"):
        make_set(["lift_p"], baseline_settings={"constant": 1.0})
    with pytest.raises(ConfigError, match="trained policy"):
        make_set(["ppo"])
    ctrls = make_set(["zero", "constant"], baseline_settings={"constant": -0.3})
    assert float(ctrls["constant"][2]) == pytest.approx(-0.3)
