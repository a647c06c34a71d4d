import json

import pytest

from jaxfml import presets
from jaxfml.mpc_study import mpc_study, variant


def test_variants_change_the_papers_formulation():
    from jaxfml.control.mpc import PAPER

    assert variant({}) == PAPER and variant({"rate": 0.1}).rate == 0.1
    assert variant({"horizon": 47}).mode == "terminal"


def test_study_scores_variants_beside_the_baselines(surrogate, tmp_path):
    model, p = surrogate
    cfd = presets.cfd_config("tiny")
    variants = {"paper": {}, "rate": {"rate": 0.2, "iters": 3},
                "res": {"residual": 0.3, "iters": 3, "tail": 2}}
    rows = mpc_study(model, p.fml_params, p.norm, p.histories, cfd, 120.0, tmp_path,
                     variants, t_end=0.4, cache_dir=tmp_path / "cache",
                     spin_up=presets.spin_up_kwargs("tiny"), progress=False)
    names = [r["run"] for r in rows]
    assert names == ["constant", "lift_p", "lift_pd", "mpc_paper", "mpc_rate", "mpc_res"]
    best = max(r["cfd_reduction_pct"] for r in rows[:3])
    for r in rows[3:]:
        assert r["cfd_margin_pts"] == pytest.approx(r["cfd_reduction_pct"] - best)
        assert r["controller_p50_ms"] > 0
    saved = json.loads((tmp_path / "study.json").read_text())
    assert saved["rows"] == json.loads(json.dumps(rows))
    table = (tmp_path / "study.md").read_text()
    assert "| mpc_rate | terminal, n_P 20, 3 it, lr 0.1, rate 0.2 |" in table
    assert "| mpc_res | terminal, n_P 20, 3 it, lr 0.1, residual 0.3 on lift_pd, tail 2 |" \
        in table
