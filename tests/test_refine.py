import dataclasses

import numpy as np
import pytest

from jaxfml import presets
from jaxfml.errors import CheckpointError, ConfigError
from jaxfml.refine import RefineConfig, Setup, _members, _source, _swept, refine


@pytest.mark.parametrize("field, value", [("controllers", ("ppo", "pid")), ("controllers", ()),
                                          ("noise", -0.1), ("noise", float("nan")),
                                          ("rounds", -1), ("fml_lr", 0.0), ("ppo_seeds", 0),
                                          ("fml_n_r", 0)])
def test_refine_config_refuses_unusable_values(field, value):
    with pytest.raises(ConfigError):
        RefineConfig(**{field: value})


def test_rounds_stay_out_of_the_key_so_a_refinement_can_be_extended():
    cfg = RefineConfig()
    assert dataclasses.replace(cfg, rounds=5).key() == cfg.key()
    assert dataclasses.replace(cfg, noise=0.1).key() != cfg.key()


def test_the_papers_loss_horizon_keeps_the_key_of_refinements_made_before_it_was_a_field():
    """The default RefineConfig's key as it was before ``fml_n_r`` existed (commit
    f7357f3), so stored rounds stay valid; another n_R is another refinement."""
    assert RefineConfig().key() == "a346b7e4245c"
    assert RefineConfig(fml_n_r=10).key() != RefineConfig().key()


def test_members_are_reproducible_noise_free_first_and_at_the_data_sets_re():
    data = presets.data_config("quick", "fml2")
    setup = Setup(train=None, ppo=None, mpc=None, eval_re=(100.0, 300.0, 500.0),
                  histories=np.zeros((1, 60, 2)))
    cfg = RefineConfig(n_explore=5, noise=0.3)
    pool = [123.45, 250.0, 250.0, 480.1]
    re, k, eps = _members(cfg, data, setup, 1, 2, pool)
    re2, k2, eps2 = _members(cfg, data, setup, 1, 2, pool)
    assert np.array_equal(re, re2) and np.array_equal(k, k2) and np.array_equal(eps, eps2)
    assert re[:3].tolist() == [100.0, 300.0, 500.0] and k[:3].tolist() == [0, 0, 0]
    assert not eps[:3].any() and eps.shape == (8, data.n_step)
    assert set(re[3:]) <= set(pool) and np.all((k >= 0) & (k <= data.n_phase))
    assert abs(eps[3:].std() - 0.3) < 0.02
    other_round = _members(cfg, data, setup, 2, 2, pool)[2]
    other_ctrl = _members(cfg, data, setup, 1, 0, pool)[2]
    assert not np.array_equal(eps, other_round) and not np.array_equal(eps, other_ctrl)


def test_policy_choice_uses_the_rounds_cfd_runs_where_there_are_any():
    """The CFD means decide where every round ran PPO on the CFD (the refined model's own
    favourite loses); without CFD runs the surrogate scores do."""
    from jaxfml.refine import choose_policy

    scores = [31.0, 24.2, 24.4, 35.6]
    cfd = [{"100": 4.0, "500": 30.0}, {"100": 2.0, "500": 31.0}, {"100": 3.0, "500": 25.0},
           {"100": 9.0, "500": 23.0}]
    # Means 17.0, 16.5, 14.0, 16.0: round 0, where the scores alone pick round 3.
    assert choose_policy(scores, cfd) == (0, "cfd")
    assert choose_policy(scores, [{}, {}, {}, {}]) == (3, "surrogate")
    assert choose_policy(scores, [cfd[0], {}, cfd[2], cfd[3]]) == (3, "surrogate")


def test_baseline_round_is_the_one_whose_pd_law_did_best_on_the_cfd():
    """The measured case: the last sweep picked a PD law that saturates on the CFD (13.9%
    over T = 40 where the round before's law gave 30.0%), so round 1's sweep is kept; a
    refinement that did not run the law on the CFD keeps the last round's sweep."""
    from jaxfml.refine import cfd_pct, choose_baselines

    rows = [{"round": r, "controller": c, "re": 300.0, "cfd_reduction_pct": pct}
            for r, c, pct in ((0, "lift_pd", 13.4), (0, "ppo", 21.1), (1, "lift_pd", 30.0),
                              (1, "ppo", 23.6), (2, "lift_pd", 13.9), (2, "ppo", 23.7))]
    law = [cfd_pct(rows, r, "lift_pd") for r in range(3)]
    assert law == [{"300": 13.4}, {"300": 30.0}, {"300": 13.9}]
    assert cfd_pct(rows, 2) == {"300": 23.7}
    assert choose_baselines(law) == (1, "cfd")
    assert choose_baselines([{"100": 5.0, "500": 30.0}, {"100": 9.0, "500": 27.0}]) == (1, "cfd")
    assert choose_baselines([{}, {}, {}]) == (2, "final sweep")


def test_runs_are_keyed_by_the_setting_the_sweep_gave_them():
    """A classical law's runs, and a residual MPC's, are not reused once the round's sweep
    picks another setting for the same model; PPO's and gain_mpc's keys do not take it."""
    setup = Setup(train=None, ppo=presets.ppo_config("tiny"), mpc=presets.mpc_config("tiny"),
                  eval_re=(300.0,), histories=np.zeros((1, 60, 2)))
    cfg = RefineConfig()

    def key(name, cp):
        return _source(cfg, 0, name, "digest", (300.0,), [300.0], setup, _swept(name, cp, setup))

    pd, other = np.float32([-0.5, -0.375]), np.float32([-0.75, -0.5])
    assert key("lift_pd", pd) == key("lift_pd", pd.copy())
    assert key("lift_pd", pd) != key("lift_pd", other)
    assert key("constant", np.float32(-0.7)) != key("constant", np.float32(-0.4))
    assert setup.mpc.residual > 0
    assert key("mpc", (None, None, pd)) != key("mpc", (None, None, other))
    assert key("ppo", None) == key("ppo", {"w": 1}) and _swept("gain_mpc", (1, 2), setup) == []


def test_refine_refuses_an_ensemble_before_reading_anything(tmp_path):
    """Each round continues one G: several model folders are refused at once, before the
    data, the policy or the output folder are touched."""
    out = tmp_path / "out"
    with pytest.raises(CheckpointError, match="continues one flow map"):
        refine(None, f"{tmp_path / 'a'},{tmp_path / 'b'}", tmp_path / "ppo", RefineConfig(),
               None, out)
    assert not out.exists()


def test_a_rounds_rows_re_anchor_the_surrogate_on_the_runs_own_states(surrogate):
    """On a run the surrogate made itself under the P law, and a developed history it made
    under zero control, the row's re-anchored prediction is the two records' ratio over
    the run's second half: the run's controls line up with the samples they produced."""
    import types

    import jax.numpy as jnp

    from jaxfml.control.baselines import make, zero_controller
    from jaxfml.control.env import initial_state, make_surrogate_env, window_length
    from jaxfml.control.evaluate import make_episode
    from jaxfml.refine import measure

    model, params = surrogate
    # Controls scaled up into G's input, so that a control one step out of line shows.
    params = params._replace(norm=params.norm._replace(u_std=jnp.float32(0.02)))
    env, n_m = make_surrogate_env(model), model.config.n_m
    w, n = window_length(n_m), 400
    hist0 = np.asarray(params.histories[0, :w])
    lift, plan0 = make("lift_p")
    gains = jnp.asarray([-0.5, 0.0], jnp.float32)

    def record(ctrl, p0, cp, steps):
        cd, cl, u = (np.asarray(x) for x in make_episode(env, ctrl, steps)(
            params, initial_state(jnp.asarray(hist0), n_m), cp, p0))
        return np.concatenate([hist0, np.stack([cd, cl], -1)]), u

    hist, _ = record(*zero_controller(), None, 300)
    v_all, u_all = record(lift, plan0, gains, n)
    v, u = v_all[w - 1:], u_all  # the run: its start state's newest sample, then n steps
    start = initial_state(jnp.asarray(v_all[:w]), n_m)
    cd_hist = float(hist[-200:, 0].mean())
    refs = {300.0: {"params": params, "start": start, "cd_cfd": cd_hist, "amp": 0.7,
                    "cd_surrogate": cd_hist, "cd_anchored": cd_hist}}
    rec = {"eval": np.array([True]), "re": np.array([300.0]), "V": v[None], "u": u[None],
           "wall_s": 1.0}
    (row,) = measure(rec, "lift_p", model, params.fml_params, params.norm,
                     {"lift_p": (lift, plan0, gains)}, refs, types.SimpleNamespace(n_step=n))
    expected = 100.0 * (1.0 - v[n // 2 + 1:, 0].mean() / cd_hist)
    assert row["anchored_reduction_pct"] == pytest.approx(expected, abs=1e-4)
    assert row["cfd_reduction_pct"] == pytest.approx(expected, abs=1e-3)
