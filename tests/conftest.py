import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfml.cfd import CylinderConfig, initial_state
from jaxfml.cfd.solver import jitted_trajectory

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture(scope="session")
def small_cfg():
    """A 72 x 48 grid around the cylinder: fast enough for many steps on CPU."""
    return CylinderConfig(cells_per_d=8, x_range=(-3.0, 6.0), y_range=(-3.0, 3.0),
                          re_min=100.0, re_max=150.0)


@pytest.fixture(scope="session")
def warm_state(small_cfg):
    """Small-grid state 8 time units after a perturbed sudden start at Re = 100."""
    traj = jitted_trajectory(small_cfg)
    state, samples = traj(initial_state(small_cfg, perturb=0.3), jnp.zeros(80), 100.0)
    assert bool(np.all(samples.finite))
    return state
