import numpy as np
import pytest

from jaxfml.control import cfd_mpc
from jaxfml.control.cfd_mpc import CFDMPCConfig, run_cfd_mpc
from jaxfml.errors import ConfigError

CFG = CFDMPCConfig(horizon=4, replan=2, iters=2, lr=0.3)


class _StopsAfterOne:
    def __init__(self, *a, **k):
        pass

    def update(self, n):
        raise KeyboardInterrupt

    def close(self):
        pass


def test_receding_horizon_mpc_on_the_cfd_runs_and_resumes_exactly(small_cfg, warm_state,
                                                                  tmp_path, monkeypatch):
    straight = run_cfd_mpc(small_cfg, 120.0, warm_state, CFG, 0.8, tmp_path / "a",
                           progress=False)
    assert len(straight.cd) == 8 and np.all(np.abs(straight.u) <= 1.0)
    assert np.count_nonzero(straight.controller_ms) == 4  # one decision per 2 intervals
    assert straight.snap_w.shape[0] == 2 and straight.snap_t.tolist() == [0.4, 0.8]
    monkeypatch.setattr(cfd_mpc, "tqdm", _StopsAfterOne)
    with pytest.raises(KeyboardInterrupt):
        run_cfd_mpc(small_cfg, 120.0, warm_state, CFG, 0.8, tmp_path / "b", progress=False)
    monkeypatch.undo()
    resumed = run_cfd_mpc(small_cfg, 120.0, warm_state, CFG, 0.8, tmp_path / "b",
                          progress=False)
    np.testing.assert_array_equal(resumed.u, straight.u)
    np.testing.assert_array_equal(resumed.cd, straight.cd)
    with pytest.raises(ValueError, match="another"):
        run_cfd_mpc(small_cfg, 120.0, warm_state, CFDMPCConfig(horizon=4, replan=2, iters=3),
                    0.8, tmp_path / "b", progress=False)


@pytest.mark.parametrize("kw", [dict(replan=0), dict(replan=50), dict(iters=0),
                                dict(remat="all")])
def test_cfd_mpc_config_refuses_unusable_values(kw):
    with pytest.raises(ConfigError):
        CFDMPCConfig(**kw)


def test_a_cfd_mpc_run_joins_a_comparison_marked_offline(small_cfg, warm_state, tmp_path):
    import json

    from jaxfml.closed_loop import save_run
    from jaxfml.errors import RunFileError
    from jaxfml.report import _row

    res = run_cfd_mpc(small_cfg, 120.0, warm_state, CFG, 0.8, tmp_path / "mpc", progress=False)
    folder = tmp_path / "control" / "re120"
    save_run(folder / "baseline.npz", res, {})
    (folder / "results.json").write_text(json.dumps({
        "re": 120.0, "t_end": 0.8, "cfd": small_cfg.to_dict(),
        "runs": {"baseline": {"last": 0.4}}}))
    setup = {"cfd": small_cfg.key(), "re": 120.0, "t_end": 0.8}
    row = cfd_mpc.add_to_comparison(folder, res, setup)
    stored = json.loads((folder / "results.json").read_text())["runs"]["cfd_mpc"]
    assert stored["offline"] and row["drag_reduction_pct"] == pytest.approx(0.0)
    decisions = res.controller_ms[res.controller_ms > 0]
    assert stored["decision_s"] == pytest.approx(np.median(decisions) / 1e3)
    line = _row({"re": 120.0, "cfd": {"cells_per_d": 8}}, "cfd_mpc", stored, None, {})
    assert "offline: " in line and "s a decision" in line and line.endswith("| - |")
    with pytest.raises(RunFileError, match="another grid, Re or length"):
        cfd_mpc.add_to_comparison(folder, res, {**setup, "t_end": 1.6})
