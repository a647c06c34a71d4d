import json

import jax.numpy as jnp
import numpy as np
import pytest

from jaxfml.control.optimal import OptimalConfig, optimise, smoothed
from jaxfml.errors import ConfigError, RunFileError


def test_smoothed_controls_follow_the_action_smoothing_inside_the_bounds():
    z = jnp.asarray([5.0, -5.0, 0.3, 20.0, 20.0, 20.0], jnp.float32)
    u = np.asarray(smoothed(z))
    prev = 0.0
    for zn, un in zip(np.asarray(z), u, strict=True):
        assert un == pytest.approx(0.5 * prev + 0.5 * np.tanh(zn), abs=1e-6)
        prev = un
    assert np.all(np.abs(u) <= 1.0)


def test_optimisation_lowers_j_on_the_cfd_and_resumes(small_cfg, warm_state, tmp_path):
    cfg = OptimalConfig(horizon=0.6, iters=3, lr=0.3)
    rec = optimise(small_cfg, warm_state, 120.0, cfg, tmp_path, progress=False)
    assert rec["j"][-1] < rec["j"][0] and rec["j_best"] == min(rec["j"])
    assert rec["j_best"] < rec["j_uncontrolled"]
    assert len(rec["u"]) == 6 and max(abs(x) for x in rec["u"]) <= 1.0
    assert (tmp_path / "convergence.png").stat().st_size > 10_000
    # More iterations continue the stored run: its first three iterations are kept.
    more = optimise(small_cfg, warm_state, 120.0, OptimalConfig(horizon=0.6, iters=5, lr=0.3),
                    tmp_path, progress=False)
    assert more["j"][:3] == rec["j"] and len(more["j"]) == 5
    straight = optimise(small_cfg, warm_state, 120.0, OptimalConfig(horizon=0.6, iters=5,
                                                                    lr=0.3),
                        tmp_path / "straight", progress=False)
    np.testing.assert_allclose(more["j"], straight["j"], rtol=1e-6)
    with pytest.raises(RunFileError, match="another setup"):
        optimise(small_cfg, warm_state, 120.0, OptimalConfig(horizon=0.6, iters=5, lr=0.1),
                 tmp_path, progress=False)
    assert json.loads((tmp_path / "optimal.json").read_text())["iters_done"] == 5


@pytest.mark.parametrize("kw", [dict(horizon=0.05), dict(horizon=-1.0), dict(iters=0),
                                dict(lr=float("nan")), dict(remat="all")])
def test_optimal_config_refuses_unusable_values(kw):
    with pytest.raises(ConfigError):
        OptimalConfig(**kw)
