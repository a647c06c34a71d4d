import math

import pytest

from jaxfml.cfd import ConfigError, CylinderConfig
from jaxfml.cfd.config import QOI_DT, check_control, check_re


def test_dt_divides_qoi_interval_and_respects_cfl():
    for n in (10, 16, 20, 30, 40):
        cfg = CylinderConfig(cells_per_d=n, re_max=200.0)
        assert abs(cfg.dt * cfg.substeps - QOI_DT) < 1e-12
        assert cfg.u_ref * cfg.dt / cfg.h <= cfg.cfl + 1e-12


def test_default_grid_is_paper_domain():
    cfg = CylinderConfig()
    assert cfg.x_range == (-10.0, 20.0) and cfg.y_range == (-10.0, 10.0)
    assert cfg.shape == (600, 400)


@pytest.mark.parametrize("kwargs, match", [
    (dict(cells_per_d=10, re_max=1000.0), "too coarse"),
    (dict(cells_per_d=7, x_range=(-10.0, 20.0 + 1 / 7)), "even number|whole number"),
    (dict(geometry="pipe"), "geometry"),
    (dict(cfl=1.5), "cfl"),
    (dict(re_min=-1.0), "re_min"),
    (dict(re_max=float("nan")), "re_min"),
    (dict(jet_angles_deg=(90.0, 95.0)), "jet_angles"),
    (dict(ib="cutcell"), "'markers', 'mask', 'ghost'"),
])
def test_invalid_configs_raise(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        CylinderConfig(**kwargs)


def test_resolution_guard_scales_with_sqrt_re():
    CylinderConfig(cells_per_d=19, re_max=1000.0)
    with pytest.raises(ConfigError):
        CylinderConfig(cells_per_d=18, re_max=1000.0)
    assert math.ceil(0.6 * math.sqrt(1000)) == 19


@pytest.mark.parametrize("re", [0.0, -5.0, float("nan"), 5000.0])
def test_bad_reynolds(re):
    with pytest.raises(ConfigError):
        check_re(re, CylinderConfig())


@pytest.mark.parametrize("u", [1.5, -1.01, float("nan")])
def test_bad_control(u):
    with pytest.raises(ConfigError):
        check_control(u)


def test_config_roundtrip_and_key():
    cfg = CylinderConfig(cells_per_d=20, q_max=0.05)
    assert CylinderConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.key() != CylinderConfig().key()
    with pytest.raises(ConfigError, match="unknown"):
        CylinderConfig.from_dict({"cells": 3})


def test_ghost_boundary_keys_apart_from_the_others_without_the_marker_fields():
    """A ghost-cell config names its own solver: its key differs from the markers' and the
    staircase's, its record leaves out the fields only the markers use, and it reads back."""
    ghost = CylinderConfig(cells_per_d=20, ib="ghost")
    assert len({ghost.key(), CylinderConfig(cells_per_d=20).key(),
                CylinderConfig(cells_per_d=20, ib="mask").key()}) == 3
    assert "ib_retraction" not in ghost.to_dict() and "ib_interior_depth" not in ghost.to_dict()
    assert CylinderConfig.from_dict(ghost.to_dict()) == ghost
