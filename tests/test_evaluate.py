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
