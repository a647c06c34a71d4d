import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfml.cfd import (
    CylinderConfig,
    initial_state,
    make_advance,
    make_interval,
    make_step,
    make_trajectory,
)
from jaxfml.cfd.solver import inflow_profile, jitted_trajectory


def test_divergence_free_every_step(small_cfg):
    step = jax.jit(make_step(small_cfg))
    state = initial_state(small_cfg, perturb=0.3)
    for k in range(40):
        state, info = step(state, jnp.float32(0.8 if k > 10 else 0.0), jnp.float32(120.0))
        assert float(info.max_div) < 1e-4, k
    assert np.all(np.isfinite(np.asarray(info.force)))
    # Global mass balance: the corrected outflow carries exactly the inflow (height 6).
    np.testing.assert_allclose(float(jnp.sum(state.u.data[-1])) * small_cfg.h, 6.0, rtol=1e-5)


@pytest.mark.parametrize("ib", ["markers", "ghost"])
def test_vmap_over_re_matches_loop(small_cfg, warm_state, ib):
    res = jnp.asarray([100.0, 115.0, 130.0, 150.0], jnp.float32)
    traj = make_trajectory(dataclasses.replace(small_cfg, ib=ib))
    controls = jnp.full((5,), 0.3)
    batched = jax.jit(jax.vmap(traj, in_axes=(None, None, 0)))(warm_state, controls, res)[1]
    for i, re in enumerate(res):
        one = jax.jit(traj)(warm_state, controls, re)[1]
        np.testing.assert_allclose(np.asarray(batched.cd[i]), np.asarray(one.cd), rtol=1e-4)
        np.testing.assert_allclose(np.asarray(batched.cl[i]), np.asarray(one.cl), atol=1e-4)


def test_constant_jet_changes_forces_smoothly(small_cfg, warm_state):
    traj = jax.jit(jax.vmap(make_trajectory(small_cfg), in_axes=(None, 0, None)))
    levels = jnp.asarray([0.0, 0.5, 1.0, -1.0])
    _, samples = traj(warm_state, jnp.repeat(levels[:, None], 30, axis=1), 100.0)
    cl = np.asarray(samples.cl[:, -10:]).mean(axis=1)
    cd = np.asarray(samples.cd[:, -10:]).mean(axis=1)
    assert abs(cl[2] - cl[0]) > 0.02  # blowing up top / sucking at bottom moves C_L
    assert np.sign(cl[2] - cl[0]) == -np.sign(cl[3] - cl[0])  # odd response in u
    assert abs(cl[1] - 0.5 * (cl[0] + cl[2])) < 0.25 * abs(cl[2] - cl[0])  # smooth in u
    assert np.all(np.isfinite(cd))


@pytest.mark.parametrize("ib", ["markers", "ghost"])
def test_gradient_matches_finite_difference(small_cfg, warm_state, ib):
    """d(mean C_D)/du over three intervals against a central difference, with either
    boundary (the ghost one differentiates through its capacitance solve)."""
    traj = make_trajectory(dataclasses.replace(small_cfg, ib=ib))

    def mean_cd(u):
        _, s = traj(warm_state, jnp.full((3,), u), jnp.float32(100.0))
        return jnp.mean(s.cd)

    g = float(jax.jit(jax.grad(mean_cd))(jnp.float32(0.2)))
    f = jax.jit(mean_cd)
    eps = 0.05
    fd = (float(f(jnp.float32(0.2 + eps))) - float(f(jnp.float32(0.2 - eps)))) / (2 * eps)
    assert abs(g) > 1e-4
    assert abs(g - fd) < 0.05 * abs(fd) + 1e-3


def test_second_call_does_not_recompile(small_cfg, warm_state):
    traj = jitted_trajectory(small_cfg)
    traj(warm_state, jnp.zeros(3, jnp.float32), jnp.float32(110.0))
    before = traj.__wrapped__._cache_size()
    traj(warm_state, jnp.full((3,), 0.4, jnp.float32), jnp.float32(130.0))
    assert traj.__wrapped__._cache_size() == before


def test_channel_geometry_runs_with_parabolic_inflow():
    cfg = CylinderConfig(cells_per_d=10, geometry="channel", x_range=(-2.0, 6.0),
                         y_range=(-2.0, 2.2), re_min=100.0, re_max=100.0)
    state = initial_state(cfg)
    state, samples = jax.jit(make_trajectory(cfg))(state, jnp.zeros(10), 100.0)
    assert bool(np.all(samples.finite)) and float(np.max(samples.max_div)) < 1e-4
    u = np.asarray(state.u.data)
    # Mass conservation: outflow flux equals the (midpoint-rule) inflow flux, about 4.2.
    inflow = inflow_profile(cfg).sum() * cfg.h
    assert abs(inflow - 4.2) < 5e-3
    np.testing.assert_allclose(u[-1].sum() * cfg.h, inflow, rtol=1e-5)
    assert float(samples.cd[-1]) > 0


def test_advance_matches_interval_and_steps(small_cfg, warm_state):
    n = small_cfg.substeps
    adv = jax.jit(make_advance(small_cfg), static_argnums=3)
    s_adv, info = adv(warm_state, jnp.float32(0.4), jnp.float32(100.0), n)
    s_int, sample = jax.jit(make_interval(small_cfg))(warm_state, jnp.float32(0.4), 100.0)
    step = jax.jit(make_step(small_cfg))
    s_step = warm_state
    for _ in range(n):
        s_step, last = step(s_step, jnp.float32(0.4), jnp.float32(100.0))
    np.testing.assert_allclose(np.asarray(s_adv.u.data), np.asarray(s_int.u.data), atol=1e-6)
    np.testing.assert_allclose(np.asarray(s_adv.u.data), np.asarray(s_step.u.data), atol=1e-5)
    np.testing.assert_allclose(2 * float(info.force[0]), float(sample.cd), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(info.force), np.asarray(last.force), rtol=1e-4,
                               atol=1e-5)


def test_public_entry_points_refuse_concrete_bad_inputs(small_cfg):
    import pytest

    from jaxfml.cfd import ConfigError

    state = initial_state(small_cfg)
    re = jnp.float32(120.0)
    for fn in (make_step(small_cfg), make_interval(small_cfg)):
        with pytest.raises(ConfigError, match=r"\|u\| <= 1"):
            fn(state, 1.5, re)
        with pytest.raises(ConfigError, match="NaN"):
            fn(state, jnp.float32(jnp.nan), re)
        with pytest.raises(ConfigError, match="> 0"):
            fn(state, 0.5, -5.0)
    with pytest.raises(ConfigError, match="outside"):
        make_advance(small_cfg)(state, 0.5, 1e4, 2)
    with pytest.raises(ConfigError, match=r"\|u\| <= 1"):
        make_trajectory(small_cfg)(state, jnp.asarray([0.0, 1.2]), re)
    with pytest.raises(ConfigError, match=r"\|u\| <= 1"):
        jitted_trajectory(small_cfg)(state, jnp.asarray([0.0, -1.2]), re)
    # Traced values pass through (the caller checks them): jit of a good call still runs.
    _, sample = jax.jit(make_interval(small_cfg))(state, jnp.float32(0.5), re)
    assert np.isfinite(float(sample.cd))


def test_ghost_boundary_keeps_the_fluid_divergence_free_and_the_drag_of_the_markers(
        small_cfg):
    """With the ghost-cell boundary the projection makes the fluid cells divergence free
    (the body's own cells are left out of it) with the jets off and on, the outflow
    carries the inflow, and the drag after 60 steps from a sudden start is that of the
    marker boundary within 10%."""
    drag = {}
    for ib in ("ghost", "markers"):
        cfg = dataclasses.replace(small_cfg, ib=ib)
        step = jax.jit(make_step(cfg))
        state = initial_state(cfg, perturb=0.3)
        for k in range(60):
            state, info = step(state, jnp.float32(0.8 if k > 30 else 0.0), jnp.float32(120.0))
            assert float(info.max_div) < 1e-4, (ib, k)
        drag[ib] = 2 * float(info.force[0])
        np.testing.assert_allclose(float(jnp.sum(state.u.data[-1])) * cfg.h, 6.0, rtol=1e-5)
    assert abs(drag["ghost"] - drag["markers"]) < 0.1 * drag["markers"], drag
