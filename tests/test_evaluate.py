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
