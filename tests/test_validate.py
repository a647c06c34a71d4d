import pytest

from jaxfml.cfd import CylinderConfig
from jaxfml.cfd.validate import case_stats


@pytest.mark.slow
def test_re100_coarse_grid_in_reference_ranges(tmp_path):
    """Developed Re = 100 shedding at 10 cells/D (about 2 minutes on 2 cores)."""
    row = case_stats(CylinderConfig(cells_per_d=10, re_max=200.0), 100.0, tmp_path)
    assert row["developed"]
    assert 1.33 <= row["cd_mean"] <= 1.40
    assert 0.163 <= row["strouhal"] <= 0.174
    assert 0.29 <= row["cl_amp"] <= 0.35
