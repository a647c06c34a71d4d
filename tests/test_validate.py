import pytest

from jaxfml.cfd import CylinderConfig
from jaxfml.cfd.validate import REFERENCE, case_stats

COARSE_ALLOWANCE = {"cd": 0.0, "st": 0.002, "cl_amp": 0.03}
"""How far outside the shared Re = 100 reference band a 10 cells/D run may fall (the grid
study in the README: amplitude and St converge from below and above at about first order);
the band itself is the one `jaxfml validate-cfd` and the README use."""


@pytest.mark.slow
def test_re100_coarse_grid_in_reference_ranges(tmp_path):
    """Developed Re = 100 shedding at 10 cells/D (about 2 minutes on 2 cores)."""
    row = case_stats(CylinderConfig(cells_per_d=10, re_max=200.0), 100.0, tmp_path)
    assert row["developed"]
    for key, stat in (("cd", "cd_mean"), ("st", "strouhal"), ("cl_amp", "cl_amp")):
        lo, hi = REFERENCE[100][key]
        tol = COARSE_ALLOWANCE[key]
        assert lo - tol <= row[stat] <= hi + tol, (key, row[stat])
