import jax
import pytest

from jaxfml.cfd import CylinderConfig

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture(scope="session")
def small_cfg():
    """A 72 x 48 grid around the cylinder: fast enough for many steps on CPU."""
    return CylinderConfig(cells_per_d=8, x_range=(-3.0, 6.0), y_range=(-3.0, 3.0),
                          re_min=100.0, re_max=150.0)
