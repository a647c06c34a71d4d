import math

import numpy as np

from jaxfml.cfd import CylinderConfig
from jaxfml.cfd.body import (
    RADIUS,
    face_coordinates,
    jet_profile,
    jet_thrust,
    make_body,
    marker_system,
    roma_kernel,
)


def _divergence(cfg, fu, fv):
    h = cfg.h
    u = np.pad(fu, ((1, 0), (0, 0)))
    v = np.pad(fv, ((0, 0), (1, 0)))
    return np.diff(u, axis=0) / h + np.diff(v, axis=1) / h


def test_jet_field_divergence_free_inside_and_zero_net_mass():
    cfg = CylinderConfig(cells_per_d=20, re_max=300.0)
    b = make_body(cfg)
    div = _divergence(cfg, b.jet_u, b.jet_v)
    mu, mv = np.pad(b.mask_u, ((1, 0), (0, 0))), np.pad(b.mask_v, ((0, 0), (1, 0)))
    inside = (mu[1:] * mu[:-1] * mv[:, 1:] * mv[:, :-1]) > 0
    assert np.abs(div[inside]).max() < 1e-4
    # Flux leaving the forced faces: +q_max through the top jet, -q_max through the bottom.
    flux = -div * cfg.h**2
    ny = cfg.shape[1]
    assert abs(flux.sum()) < 1e-6
    np.testing.assert_allclose(flux[:, ny // 2:].sum(), cfg.q_max, rtol=1e-4)
    np.testing.assert_allclose(flux[:, : ny // 2].sum(), -cfg.q_max, rtol=1e-4)


def test_jet_profile_carries_flux_and_matches_formula():
    cfg = CylinderConfig(cells_per_d=40, re_max=300.0, q_max=0.05)
    theta = np.linspace(0, 2 * np.pi, 200001)[:-1]
    v = jet_profile(theta, cfg.q_max, cfg)
    dtheta = theta[1] - theta[0]
    top = theta < np.pi
    np.testing.assert_allclose(np.sum(v[top]) * RADIUS * dtheta, cfg.q_max, rtol=1e-4)
    np.testing.assert_allclose(np.sum(v[~top]) * RADIUS * dtheta, -cfg.q_max, rtol=1e-4)
    # The body field on the shallowest forced faces equals V(theta) R / r e_r.
    b = make_body(cfg)
    (xu, yu), _, _ = face_coordinates(cfg)
    r = np.hypot(xu, yu)
    near = (b.mask_u > 0) & (r > RADIUS - (cfg.ib_interior_depth + 1) * cfg.h)
    th = np.arctan2(yu[near], xu[near])
    expect = jet_profile(th, cfg.q_max, cfg) * RADIUS / r[near] * np.cos(th)
    peak = math.pi * cfg.q_max / (2 * math.radians(cfg.jet_width_deg) * RADIUS)
    assert np.abs(b.jet_u[near] - expect).max() < 0.15 * peak


def test_jet_thrust_closed_form_matches_quadrature():
    theta = np.linspace(0, 2 * np.pi, 400001)[:-1]
    for angles in ((90.0, 270.0), (60.0, 250.0)):
        cfg = CylinderConfig(q_max=0.08, jet_angles_deg=angles)
        v = jet_profile(theta, cfg.q_max, cfg)
        quad = [np.sum(v**2 * f(theta)) * RADIUS * (theta[1] - theta[0]) for f in (np.cos, np.sin)]
        np.testing.assert_allclose(jet_thrust(cfg), quad, rtol=1e-4, atol=1e-9)
    # Blowing at 90 degrees exports +y momentum, suction at 270 imports +y: they cancel.
    assert np.abs(jet_thrust(CylinderConfig())).max() < 1e-12


def test_mask_area_is_cylinder_area():
    cfg = CylinderConfig(cells_per_d=40, re_max=300.0, ib="mask")
    b = make_body(cfg)
    np.testing.assert_allclose(b.mask_u.sum() * cfg.h**2, math.pi * RADIUS**2, rtol=0.02)
    markers = make_body(CylinderConfig(cells_per_d=40, re_max=300.0))
    np.testing.assert_allclose(markers.inside_u.sum() * cfg.h**2, math.pi * RADIUS**2,
                               rtol=0.02)
    assert markers.mask_u.sum() < markers.inside_u.sum()  # only the deep interior forced


def test_roma_kernel_moments():
    """Partition of unity and zero first moment for every shift (Roma et al. 1999)."""
    for r in np.linspace(0.0, 1.0, 11):
        k = np.arange(-3, 4)
        w = roma_kernel(r - k)
        np.testing.assert_allclose(w.sum(), 1.0, atol=1e-12)
        np.testing.assert_allclose(((r - k) * w).sum(), 0.0, atol=1e-12)


def test_markers_read_a_linear_field_exactly_and_carry_the_jet_flux():
    cfg = CylinderConfig(cells_per_d=20, re_max=300.0)
    b = make_body(cfg)
    (xu, yu), (xv, yv), _ = face_coordinates(cfg)
    for mk, x, y in ((b.markers_u, xu, yu), (b.markers_v, xv, yv)):
        np.testing.assert_allclose(mk.weight.sum(1), 1.0, atol=1e-6)
        field = (1.0 + 0.3 * x - 0.7 * y).ravel()
        read = (field[mk.idx] * mk.weight).sum(1)
        px, py = (x.ravel()[mk.idx] * mk.weight).sum(1), (y.ravel()[mk.idx] * mk.weight).sum(1)
        np.testing.assert_allclose(read, 1.0 + 0.3 * px - 0.7 * py, atol=1e-5)
        r_m = RADIUS - cfg.ib_retraction * cfg.h
        np.testing.assert_allclose(np.hypot(px, py), r_m, atol=1e-6)
        # Marker volumes tile a ring of one cell: sum = 2 pi r_m h / h^2.
        np.testing.assert_allclose(mk.volume.sum(), 2 * math.pi * r_m / cfg.h, rtol=1e-6)
    # Outward flux of the marker targets through r_m: +q_max top, -q_max bottom.
    mu, mv = b.markers_u, b.markers_v
    theta = np.arctan2(*[(c.ravel()[mv.idx] * mv.weight).sum(1) for c in (yv, xv)])
    radial = mu.target * np.cos(theta) + mv.target * np.sin(theta)
    ds = 2 * math.pi * r_m / len(theta)
    np.testing.assert_allclose(radial[theta > 0].sum() * ds, cfg.q_max, rtol=0.02)
    np.testing.assert_allclose(radial[theta < 0].sum() * ds, -cfg.q_max, rtol=0.02)


def test_marker_forcing_imposes_the_target_velocity():
    """One forcing step leaves the interpolated velocity at the markers equal to the target
    (to the 0.2 % the ridge leaves of a smooth slip), where three fixed-point passes of
    multi-direct forcing leave a tenth of the slip."""
    cfg = CylinderConfig(cells_per_d=20, re_max=300.0)
    b = make_body(cfg)
    (xu, yu), _, _ = face_coordinates(cfg)
    mk = b.markers_u
    field = (1.0 + 0.4 * xu - 0.2 * yu ** 2).ravel()
    target = 0.7 * mk.target
    interp = lambda f: (f[mk.idx] * mk.weight).sum(1)

    def spread(du):
        out = np.zeros_like(field)
        np.add.at(out, mk.idx.reshape(-1), (mk.weight * (mk.volume * du)[:, None]).reshape(-1))
        return out

    slip0 = np.abs(target - interp(field)).max()
    exact = field + spread(mk.solve.astype(np.float64) @ (target - interp(field)))
    assert np.abs(target - interp(exact)).max() < 5e-3 * slip0
    passes = field.copy()
    for _ in range(3):
        passes = passes + spread(target - interp(passes))
    assert np.abs(target - interp(passes)).max() > 0.05 * slip0
    assert np.linalg.eigvals(marker_system(mk.idx, mk.weight, mk.volume)).real.max() < 0.52


def test_interior_forcing_stays_clear_of_the_marker_stencils():
    """The default interior forcing starts more than one cell below the deepest face any
    marker stencil reads, on the default mesh and a uniform one; the earlier depth of two
    cells reached into the stencils (docs/design.md, section 14)."""
    from jaxfml import presets

    for cfg in (presets.DEFAULT_GRID, CylinderConfig(cells_per_d=40, re_max=300.0)):
        b = make_body(cfg)
        (xu, yu), (xv, yv), _ = face_coordinates(cfg)
        for mk, mask, x, y in ((b.markers_u, b.mask_u, xu, yu),
                               (b.markers_v, b.mask_v, xv, yv)):
            depth = (RADIUS - np.hypot(x, y)) / cfg.h
            reach = depth.ravel()[mk.idx[mk.weight > 0]].max()
            # reach > 2: a forcing two cells deep would overlap the stencils.
            assert 2.0 < reach < cfg.ib_interior_depth - 1.0, reach
            assert depth[mask > 0].min() > reach + 1.0
            assert not np.any(mask.ravel()[mk.idx[mk.weight > 0]])


def test_ghost_faces_continue_a_linear_field_exactly_from_free_fluid_faces():
    """The ghost-cell boundary prescribes every face beside a body cell down to the band,
    reads each from four free fluid faces, and continues a linear field exactly: image
    point, surface point and face lie on one normal (docs/design.md, section 14)."""
    from jaxfml.cfd.body import GHOST_BAND, beside_body

    cfg = CylinderConfig(cells_per_d=20, re_max=300.0, ib="ghost")
    b = make_body(cfg)
    (xu, yu), (xv, yv), _ = face_coordinates(cfg)
    body_cells = np.asarray(b.fluid_cells) == 0
    assert abs(body_cells.sum() * cfg.h**2 - math.pi * RADIUS**2) < 0.02
    for k, (g, mask, x, y) in enumerate(((b.ghosts_u, b.mask_u, xu, yu),
                                         (b.ghosts_v, b.mask_v, xv, yv))):
        r = np.hypot(x, y).ravel()
        near = beside_body(body_cells, k).ravel()
        # Every face beside the body is prescribed or holds the interior field, never both.
        held = np.zeros(r.size, bool)
        held[g.idx] = True
        assert not np.any(held & (mask.ravel() > 0))
        assert np.all(held | (mask.ravel() > 0) | ~near)
        assert np.all(r[mask.ravel() > 0] < RADIUS - GHOST_BAND * cfg.h)
        assert not np.any(near[g.stencil])  # the image points read free faces only
        np.testing.assert_allclose(g.weight.sum(1), 1.0, atol=1e-6)
        theta = np.arctan2(y.ravel()[g.idx], x.ravel()[g.idx])
        field = lambda px, py: 0.3 + 0.8 * px - 1.7 * py
        f = field(x.ravel(), y.ravel())
        surface = field(RADIUS * np.cos(theta), RADIUS * np.sin(theta))
        got = (1 - g.coef) * surface + g.coef * (f[g.stencil] * g.weight).sum(1)
        np.testing.assert_allclose(got, f[g.idx], atol=1e-5)
        # The surface velocity is the jets' (radial, at 90 and 270 degrees: up to 0.6 in
        # v, design.md section 1), zero off the openings.
        assert np.mean(g.target == 0) > 0.7
        assert (0.5 < np.abs(g.target).max() < 0.61) if k == 1 else np.abs(g.target).max() < 0.2
