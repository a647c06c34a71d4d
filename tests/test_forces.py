import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfml.cfd import make_step
from jaxfml.cfd.forces import make_box_probe


@pytest.mark.parametrize("control", [0.0, 1.0, -0.6])
def test_momentum_exchange_matches_control_volume_balance(small_cfg, warm_state, control):
    """Mean coefficients over 2 time units from the IB momentum exchange against a box
    momentum balance around the cylinder (stress, momentum flux and storage terms)."""
    step = jax.jit(make_step(small_cfg))
    probe = jax.jit(make_box_probe(small_cfg))
    state, re = warm_state, jnp.float32(100.0)
    m0 = probe(state, re).momentum
    n = round(2.0 / small_cfg.dt)
    me, surface = [], []
    for _ in range(n):
        state, info = step(state, jnp.float32(control), re)
        terms = probe(state, re)
        me.append(np.asarray(info.force))
        surface.append(np.asarray(terms.surface))
    cv = np.mean(surface, axis=0) - np.asarray(terms.momentum - m0) / (n * small_cfg.dt)
    cd_me, cl_me = 2 * np.mean(me, axis=0)
    cd_cv, cl_cv = 2 * cv
    assert abs(cd_me - cd_cv) < 0.005 * cd_me
    assert abs(cl_me - cl_cv) < 0.01
    if control:
        assert abs(cl_me) > 0.2  # the jets really act on the lift
