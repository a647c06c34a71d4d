import pytest

from jaxfml.control.evaluate import margins


def test_margins_over_the_best_classical_controller():
    rows = {"zero": {"reduction_pct": 0.0}, "constant": {"reduction_pct": 5.0},
            "lift_p": {"reduction_pct": 18.0}, "lift_pd": {"reduction_pct": 17.0},
            "ppo": {"reduction_pct": 21.0}, "mpc": {"reduction_pct": 14.5}}
    m = margins(rows)
    assert m["baseline_best"] == "lift_p" and m["baseline_best_pct"] == 18.0
    assert m["ppo_margin_pts"] == pytest.approx(3.0)
    assert m["mpc_margin_pts"] == pytest.approx(-3.5)
    assert margins({"ppo": {"reduction_pct": 2.0}}) == {"ppo_pct": 2.0}


def test_comparison_scores_the_closing_window_of_runs_as_long_as_asked(surrogate):
    """A prediction of a CFD run is scored like the run: its length, its closing window."""
    import jax.numpy as jnp
    import numpy as np

    from jaxfml.control.baselines import make
    from jaxfml.control.env import make_surrogate_env
    from jaxfml.control.evaluate import episode_starts, make_comparison, make_episode
    from jaxfml.errors import ConfigError

    model, params = surrogate
    env = make_surrogate_env(model)
    ctrl, plan0 = make("constant")
    starts = episode_starts(params.histories, model.config.n_m, starts=2)
    rows = make_comparison(env, {"constant": (ctrl, plan0, jnp.float32(0.5))}, length=60,
                           last=20)(params, starts)
    cd = np.stack([np.asarray(make_episode(env, ctrl, 60)(
        params, _index(starts, i), jnp.float32(0.5), plan0)[0]) for i in range(2)])
    assert rows["constant"]["cd_mean"] == pytest.approx(float(cd[:, -20:].mean()), rel=1e-6)
    assert rows["constant"]["cd_mean"] != pytest.approx(float(cd.mean()), rel=1e-6)
    assert len(rows["constant"]["cd"]) == 60 and rows["constant"]["u_abs"] == pytest.approx(0.5)
    with pytest.raises(ConfigError, match="score window"):
        make_comparison(env, {}, length=60, last=61)


def _index(tree, i):
    import jax

    return jax.tree_util.tree_map(lambda x: x[i], tree)


def test_anchored_prediction_of_the_surrogates_own_runs_is_exact(surrogate):
    """Re-anchored on records the surrogate made itself under the same controllers, the
    prediction is those records' mean C_D over the closing window (the controller's state
    and the recorded controls line up), and its reduction is the records' ratio."""
    import jax.numpy as jnp
    import numpy as np

    from jaxfml.control.baselines import make, zero_controller
    from jaxfml.control.env import initial_state, make_surrogate_env, window_length
    from jaxfml.control.evaluate import (
        anchor_starts,
        make_anchored_prediction,
        make_episode,
        recorded_state,
    )
    from jaxfml.errors import ConfigError

    model, params = surrogate
    env = make_surrogate_env(model)
    n_m, w = model.config.n_m, window_length(model.config.n_m)
    hist = np.asarray(params.histories[0, :w])
    lift, plan0 = make("lift_p")
    gains = jnp.asarray([-0.5, 0.0], jnp.float32)
    runs = {"zero": (*zero_controller(), None), "lift_p": (lift, plan0, gains)}
    records, n, last = {}, w + 120, 100
    for name, (c, p0, cp) in runs.items():
        cd, cl, u = (np.asarray(x) for x in make_episode(env, c, n - w)(
            params, initial_state(jnp.asarray(hist), n_m), cp, p0))
        v = np.concatenate([hist, np.stack([cd, cl], -1)])
        records[name] = (v, np.concatenate([np.zeros(w), u]))
    assert np.abs(records["lift_p"][1][-last:]).mean() > 0.01  # the law acts
    starts = anchor_starts(n, last, 20)
    assert list(starts) == [n - 101, n - 81, n - 61, n - 41, n - 21]
    rows = make_anchored_prediction(env, {"lift_p": runs["lift_p"]}, 20)(
        params, records, starts)
    for name in runs:
        assert rows[name]["cd_mean"] == pytest.approx(
            float(records[name][0][-last:, 0].mean()), rel=1e-6)
    ratio = records["lift_p"][0][-last:, 0].mean() / records["zero"][0][-last:, 0].mean()
    assert rows["lift_p"]["reduction_pct"] == pytest.approx(100 * (1 - ratio), abs=1e-3)
    assert rows["zero"]["reduction_pct"] == 0.0
    with pytest.raises(ConfigError, match="needs"):
        recorded_state(*records["zero"], n_m, w - 2)


def test_anchored_windows_tile_the_scored_window_and_records_hold_a_control_per_sample():
    import numpy as np

    from jaxfml.control.evaluate import anchor_starts, anchor_window, recorded_state
    from jaxfml.errors import ConfigError

    assert anchor_window(1000, 100) == 100 and anchor_window(1000, 70) == 50
    assert anchor_window(750, 100) == 75 and anchor_window(60, 100) == 60
    starts = anchor_starts(2000, 1000, anchor_window(1000, 70))
    assert len(starts) == 20 and starts[0] == 999 and starts[-1] + 50 == 1999
    with pytest.raises(ConfigError, match="do not tile"):
        anchor_starts(2000, 1000, 70)
    v = np.zeros((80, 2), np.float32)
    with pytest.raises(ConfigError, match="one control per sample"):
        recorded_state(v, np.zeros(79, np.float32), 3, 60)  # a data set's layout
