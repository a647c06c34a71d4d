"""The immersed cylinder: solid masks on the staggered faces and the jet velocity field.

Jets follow docs/design.md, section 1: on an opening of width omega centred at theta0 the
radial surface velocity is V(theta) = pi Q_j / (2 omega R) cos(pi (theta - theta0) / omega),
which carries exactly the flux Q_j; the top jet blows +Q_j and the bottom jet -Q_j.

Inside the body the target velocity is u_s = V(theta) (R / r) e_r in the jet sectors and
zero elsewhere. We build it from a stream function psi(theta) with
d(psi)/d(theta) = R V(theta) evaluated at the cell corners, so that u_s = (d psi/dy,
-d psi/dx) is divergence free to round-off in the discrete sense and the net mass flux of
the two jets is exactly zero. Near the centre psi is faded to zero (r < R/2), which keeps
u_s bounded without changing it anywhere near the surface.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from jaxfml.cfd.config import CylinderConfig

RADIUS = 0.5


class Body(NamedTuple):
    """Static arrays describing the immersed body on the staggered grid.

    Attributes:
      mask_u: [nx, ny] 1 on x-faces inside the cylinder, else 0.
      mask_v: [nx, ny] 1 on y-faces inside the cylinder, else 0.
      jet_u: [nx, ny] x-velocity of the jet field for unit control (Q_j = q_max).
      jet_v: [nx, ny] y-velocity of the jet field for unit control.
      jet_thrust: [2] momentum flux (per unit u^2) the jets carry out of the body.
      inside_u, inside_v: [nx, ny] 1 on faces inside the cylinder (the body's momentum in
        the force balance); equal to the masks for the staircase boundary.
      markers_u, markers_v: :class:`Markers` acting on each velocity component (none for
        the other boundaries).
      ghosts_u, ghosts_v: :class:`Ghosts` of each velocity component (none but for the
        ghost-cell boundary).
      fluid_cells: [nx, ny] 1 on the cells whose centre is outside the cylinder: where
        the ghost-cell boundary's projection enforces div u = 0 (all cells otherwise).
    """

    mask_u: np.ndarray
    mask_v: np.ndarray
    jet_u: np.ndarray
    jet_v: np.ndarray
    jet_thrust: np.ndarray
    inside_u: np.ndarray
    inside_v: np.ndarray
    markers_u: "Markers"
    markers_v: "Markers"
    ghosts_u: "Ghosts"
    ghosts_v: "Ghosts"
    fluid_cells: np.ndarray


class Markers(NamedTuple):
    """Lagrangian markers on a circle just inside the surface and their regularised delta
    stencils on one staggered velocity grid (docs/design.md, section 14).

    With the Roma et al. (J. Comput. Phys. 153, 1999) three-point kernel phi, marker l
    reads U_l = sum_k w_lk u[idx_lk] with w_lk = phi(dx / h) phi(dy / h) (the weights sum
    to 1) and spreads a velocity change dU_l back as u[idx_lk] += w_lk * volume_l * dU_l,
    volume_l = (arc length x h) / h^2, the ratio of the marker's volume to a cell's.

    The forcing imposes the marker velocities exactly: the velocity changes dU solve
    A dU = U_target - U with A = E E^T diag(volume) [M, M] (E the interpolation), so the
    interpolated velocity equals the target after spreading. Fixed-point passes
    dU = U_target - U (multi-direct forcing) converge slowly here: A's eigenvalues lie in
    (0, 0.51], so three passes leave 12-46 % of the slip (docs/design.md, section 14).

    Attributes:
      idx: [M, 9] flat indices of the faces under each marker.
      weight: [M, 9] kernel weights.
      volume: [M] marker volume over cell area.
      target: [M] this component of the surface velocity per unit control.
      solve: [M, M] (A + ridge I)^-1, see :data:`MARKER_RIDGE`.
    """

    idx: np.ndarray
    weight: np.ndarray
    volume: np.ndarray
    target: np.ndarray
    solve: np.ndarray


MARKER_RIDGE = 1e-3
"""Tikhonov shift of the marker system A (whose eigenvalues lie in about [0.004, 0.51]):
it bounds the forcing of the few marker-scale oscillating modes the grid barely sees."""


def marker_system(idx: np.ndarray, weight: np.ndarray, volume: np.ndarray) -> np.ndarray:
    """A = E E^T diag(volume) [M, M]: the interpolated velocity change at every marker per
    unit velocity change spread from each marker (float64)."""
    faces, col = np.unique(idx, return_inverse=True)
    rows = np.repeat(np.arange(idx.shape[0]), idx.shape[1])
    e = np.zeros((idx.shape[0], len(faces)))
    np.add.at(e, (rows, col.reshape(-1)), weight.reshape(-1).astype(np.float64))
    return (e @ e.T) * volume[None, :].astype(np.float64)


def roma_kernel(r: np.ndarray) -> np.ndarray:
    """Roma, Peskin & Berger's three-point regularised delta phi(r), r in cells."""
    a = np.abs(r)
    inner = (1.0 + np.sqrt(np.maximum(1.0 - 3.0 * a**2, 0.0))) / 3.0
    outer = (5.0 - 3.0 * a - np.sqrt(np.maximum(1.0 - 3.0 * (1.0 - a) ** 2, 0.0))) / 6.0
    return np.where(a <= 0.5, inner, np.where(a <= 1.5, outer, 0.0))


def make_markers(x: np.ndarray, y: np.ndarray, component: int,
                 cfg: CylinderConfig) -> Markers:
    """Markers for one velocity grid with faces at (x, y) [nx, ny] (relative to the centre).

    N = round(2 pi r_m / h) markers, evenly spaced on r_m = R - ib_retraction h (Breugem,
    J. Comput. Phys. 231, 2012: the retraction offsets the thickness the kernel gives the
    surface). Their target is the jet velocity scaled by R / r_m (the interior jet field,
    so the flux through r_m is the jet flux).

    Raises:
      ValueError: if the mesh is not uniform with spacing h under the markers.
    """
    h = cfg.h
    r_m = RADIUS - cfg.ib_retraction * h
    n = max(8, round(2 * math.pi * r_m / h))
    theta = 2 * math.pi * (np.arange(n) + 0.5) / n
    px, py = r_m * np.cos(theta), r_m * np.sin(theta)
    xs, ys = x[:, 0], y[0, :]
    i0 = np.searchsorted(xs, px)
    j0 = np.searchsorted(ys, py)
    i0 = np.where(np.abs(xs[np.clip(i0 - 1, 0, None)] - px) < np.abs(xs[i0] - px), i0 - 1, i0)
    j0 = np.where(np.abs(ys[np.clip(j0 - 1, 0, None)] - py) < np.abs(ys[j0] - py), j0 - 1, j0)
    offs = np.array([-1, 0, 1])
    ii = (i0[:, None] + offs[None, :])[:, :, None].repeat(3, 2)
    jj = (j0[:, None] + offs[None, :])[:, None, :].repeat(3, 1)
    if (np.abs(np.diff(xs[ii[:, :, 0]], axis=1) - h).max() > 1e-6 * h
            or np.abs(np.diff(ys[jj[:, 0, :]], axis=1) - h).max() > 1e-6 * h):
        raise ValueError("the marker kernels need a uniform mesh around the cylinder")
    w = roma_kernel((xs[ii] - px[:, None, None]) / h) * roma_kernel(
        (ys[jj] - py[:, None, None]) / h)
    e_r = np.cos(theta) if component == 0 else np.sin(theta)
    target = jet_profile(theta, cfg.q_max, cfg) * (RADIUS / r_m) * e_r
    volume = np.full(n, (2 * math.pi * r_m / n) * h / h**2)
    flat = (ii * x.shape[1] + jj).reshape(n, 9)
    w = w.reshape(n, 9)
    a = marker_system(flat, w, volume)
    solve = np.linalg.inv(a + MARKER_RIDGE * np.eye(n))
    return Markers(flat.astype(np.int32), w.astype(np.float32), volume.astype(np.float32),
                   target.astype(np.float32), solve.astype(np.float32))


class Ghosts(NamedTuple):
    """The prescribed faces of one staggered velocity grid for the ghost-cell boundary:
    every face beside a body cell (a cell whose centre is inside the cylinder) less than
    :data:`GHOST_BAND` fine cells below the surface, each continued from the fluid along
    its surface normal (docs/design.md, section 14).

    Along the normal through the face g the velocity is taken linear, from its surface
    value u_B at x_B = R n to its value at the image point x_I = (R + l) n in the fluid
    (l = :data:`IMAGE_DISTANCE` fine cells), read by bilinear interpolation of the same
    component: with c = s_g / l and s_g = r_g - R the face's signed distance from the
    surface (negative inside), u_g = (1 - c) u_B + c u(x_I) (the ghost-cell method of
    Tseng & Ferziger, J. Comput. Phys. 192, 2003, with the image point at a fixed
    distance). The four faces around an image point are free fluid faces (beside no body
    cell), so every prescribed face is set in one gather. A linear field is continued
    exactly.

    Attributes:
      idx: [G] flat indices of the prescribed faces.
      stencil: [G, 4] flat indices of the faces around each image point.
      weight: [G, 4] bilinear weights (each row sums to 1).
      coef: [G] c = s_g / l.
      target: [G] this component of the surface velocity at x_B per unit control.
    """

    idx: np.ndarray
    stencil: np.ndarray
    weight: np.ndarray
    coef: np.ndarray
    target: np.ndarray


GHOST_BAND = 2.0
"""Depth below the surface, in fine cells, down to which the faces beside body cells are
continued from the fluid: the reach of the fluid faces' stencils into the body (QUICK's
second upwind value). Deeper faces hold the interior jet field."""
IMAGE_DISTANCE = 2.5
"""Distance of an image point from the surface, in fine cells: its bilinear stencil then
lies at least 2.5 - sqrt(2) = 1.09 cells out, beyond every face beside a body cell (less
than half a cell out), so the continuation reads free fluid faces only."""


def bilinear_stencil(xs: np.ndarray, ys: np.ndarray, px: np.ndarray,
                     py: np.ndarray) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray]:
    """((i [P, 4], j [P, 4]), weights [P, 4]) of the bilinear interpolant at the points
    (px, py) [P] on the grid with axes xs [nx], ys [ny] (any spacing)."""
    i0 = np.searchsorted(xs, px) - 1
    j0 = np.searchsorted(ys, py) - 1
    tx = (px - xs[i0]) / (xs[i0 + 1] - xs[i0])
    ty = (py - ys[j0]) / (ys[j0 + 1] - ys[j0])
    ii = np.stack([i0, i0 + 1, i0, i0 + 1], 1)
    jj = np.stack([j0, j0, j0 + 1, j0 + 1], 1)
    w = np.stack([(1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty], 1)
    return (ii, jj), w


def beside_body(body_cells: np.ndarray, component: int) -> np.ndarray:
    """[nx, ny] True on the faces of ``component`` (0: x-faces, 1: y-faces) with a body
    cell on either side; x-face (i, j) lies between cells (i, j) and (i + 1, j), y-face
    (i, j) between (i, j) and (i, j + 1), and the last one of a row is on the boundary."""
    b = np.asarray(body_cells, bool)
    out = b.copy()
    if component == 0:
        out[:-1] |= b[1:]
    else:
        out[:, :-1] |= b[:, 1:]
    return out


def make_ghosts(x: np.ndarray, y: np.ndarray, component: int, body_cells: np.ndarray,
                cfg: CylinderConfig) -> Ghosts:
    """The prescribed faces of one velocity grid with faces at (x, y) [nx, ny] (relative
    to the centre), given the body cells [nx, ny]; their surface velocity is the jet
    profile (radial, :func:`jet_profile`).

    Raises:
      ValueError: if an image point's stencil reads a face beside a body cell.
    """
    h = cfg.h
    r = np.hypot(x, y)
    near = beside_body(body_cells, component)
    gi, gj = np.nonzero(near & (r >= RADIUS - GHOST_BAND * h))
    theta = np.arctan2(y[gi, gj], x[gi, gj])
    image = RADIUS + IMAGE_DISTANCE * h
    (ii, jj), w = bilinear_stencil(x[:, 0], y[0, :], image * np.cos(theta),
                                   image * np.sin(theta))
    if near[ii, jj].any():
        raise ValueError("an image point's stencil reads a face beside the body")
    e_r = np.cos(theta) if component == 0 else np.sin(theta)
    ny = x.shape[1]
    return Ghosts((gi * ny + gj).astype(np.int32), (ii * ny + jj).astype(np.int32),
                  w.astype(np.float32),
                  ((r[gi, gj] - RADIUS) / (IMAGE_DISTANCE * h)).astype(np.float32),
                  (jet_profile(theta, cfg.q_max, cfg) * e_r).astype(np.float32))


def _no_ghosts() -> Ghosts:
    return Ghosts(np.zeros(0, np.int32), np.zeros((0, 4), np.int32),
                  np.zeros((0, 4), np.float32), np.zeros(0, np.float32),
                  np.zeros(0, np.float32))


def _no_markers() -> Markers:
    return Markers(np.zeros((0, 9), np.int32), np.zeros((0, 9), np.float32),
                   np.zeros(0, np.float32), np.zeros(0, np.float32),
                   np.zeros((0, 0), np.float32))


def face_coordinates(cfg: CylinderConfig):
    """Coordinates relative to the cylinder centre.

    Returns:
      ((xu, yu), (xv, yv), (xn, yn)): x-face [nx, ny], y-face [nx, ny] and corner
      [nx + 1, ny + 1] meshes. x-face (i, j) sits at (xe[i + 1], yc[j]), matching
      jax-cfd's offset (1, 0.5); y-face (i, j) at (xc[i], ye[j + 1]), offset (0.5, 1).
    """
    m = cfg.mesh()
    (cx, cy) = cfg.center
    xe, ye, xc, yc = m.xe - cx, m.ye - cy, m.xc - cx, m.yc - cy
    grid = lambda a, b: np.meshgrid(a, b, indexing="ij")
    return grid(xe[1:], yc), grid(xc, ye[1:]), grid(xe, ye)


def jet_profile(theta: np.ndarray, q_jet: float, cfg: CylinderConfig) -> np.ndarray:
    """Outward radial surface velocity V(theta) of both jets for jet flux ``q_jet``."""
    omega = math.radians(cfg.jet_width_deg)
    amp = math.pi * q_jet / (2.0 * omega * RADIUS)
    out = np.zeros_like(theta)
    for sign, centre in zip((1.0, -1.0), cfg.jet_angles_deg, strict=True):
        d = np.angle(np.exp(1j * (theta - math.radians(centre))))
        inside = np.abs(d) <= 0.5 * omega
        out = out + np.where(inside, sign * amp * np.cos(math.pi * d / omega), 0.0)
    return out


def _stream_function(theta: np.ndarray, cfg: CylinderConfig) -> np.ndarray:
    """psi(theta) = R int V dtheta for unit jet flux: 0 right of the jets, 1 left of them.

    With s = theta in [0, 2 pi), psi = rise(s, theta_top) - rise(s, theta_bottom) where
    rise climbs 0 -> 1 across an opening as (1 + sin(pi (s - theta0) / omega)) / 2.
    """
    omega = math.radians(cfg.jet_width_deg)
    s = np.mod(theta, 2 * math.pi)

    def rise(centre_deg):
        d = s - math.radians(centre_deg)
        return np.where(d < -0.5 * omega, 0.0, np.where(
            d > 0.5 * omega, 1.0, 0.5 * (1 + np.sin(math.pi * d / omega))))

    top, bottom = cfg.jet_angles_deg
    return rise(top) - rise(bottom)


def jet_thrust(cfg: CylinderConfig) -> np.ndarray:
    """Momentum flux Phi = closed-integral u (u . n) ds the jets carry out of the body, for
    unit control, [2] (it scales with u^2).

    A jet with V = A cos(pi phi / omega) contributes A^2 R sin(omega/2) b^2 / (b^2 - 1)
    e_r(theta0), b = 2 pi / omega, whatever its sign (blowing exports momentum along e_r,
    suction imports it along -e_r). For openings at 90 and 270 degrees the two cancel.
    """
    omega = math.radians(cfg.jet_width_deg)
    amp = math.pi * cfg.q_max / (2.0 * omega * RADIUS)
    b = 2 * math.pi / omega
    per_jet = amp**2 * RADIUS * math.sin(omega / 2) * b**2 / (b**2 - 1)
    angles = np.radians(np.asarray(cfg.jet_angles_deg))
    return per_jet * np.array([np.cos(angles).sum(), np.sin(angles).sum()])


def make_body(cfg: CylinderConfig) -> Body:
    """Builds the face masks and the unit-control jet field for ``cfg``.

    The jet field is u = d(psi)/dy, v = -d(psi)/dx with psi at the cell corners and the
    local cell sizes, so its discrete divergence vanishes on any tensor-product mesh.
    """
    (xu, yu), (xv, yv), (xn, yn) = face_coordinates(cfg)
    inside_u = (np.hypot(xu, yu) < RADIUS).astype(np.float32)
    inside_v = (np.hypot(xv, yv) < RADIUS).astype(np.float32)
    ghosts_u = ghosts_v = _no_ghosts()
    markers_u = markers_v = _no_markers()
    m = cfg.mesh()
    fluid_cells = np.ones(cfg.shape, np.float32)
    if cfg.ib == "markers":
        # The interior forcing keeps the fluid inside the body at rest apart from the jet
        # supply. The marker stencils reach 2.1-2.3 cells below the surface; a forced
        # staircase closer than about one more cell to them pulled the confined
        # cylinder's lift maximum down by 5-7% on 40-60 cells/D (docs/design.md, 14).
        deep = RADIUS - cfg.ib_interior_depth * cfg.h
        mask_u = (np.hypot(xu, yu) < deep).astype(np.float32)
        mask_v = (np.hypot(xv, yv) < deep).astype(np.float32)
        markers_u, markers_v = make_markers(xu, yu, 0, cfg), make_markers(xv, yv, 1, cfg)
    elif cfg.ib == "ghost":
        # Faces below the band hold the interior jet field, as with markers.
        deep = RADIUS - GHOST_BAND * cfg.h
        mask_u = (np.hypot(xu, yu) < deep).astype(np.float32)
        mask_v = (np.hypot(xv, yv) < deep).astype(np.float32)
        xc, yc = np.meshgrid(m.xc - cfg.center[0], m.yc - cfg.center[1], indexing="ij")
        body_cells = np.hypot(xc, yc) < RADIUS
        ghosts_u = make_ghosts(xu, yu, 0, body_cells, cfg)
        ghosts_v = make_ghosts(xv, yv, 1, body_cells, cfg)
        fluid_cells = (~body_cells).astype(np.float32)
    else:
        mask_u, mask_v = inside_u, inside_v
    rn = np.hypot(xn, yn)
    fade = np.clip((rn - 0.25 * RADIUS) / (0.25 * RADIUS), 0.0, 1.0)
    psi = cfg.q_max * fade * _stream_function(np.arctan2(yn, xn), cfg)
    jet_u = (psi[1:, 1:] - psi[1:, :-1]) / m.dy[None, :]
    jet_v = -(psi[1:, 1:] - psi[:-1, 1:]) / m.dx[:, None]
    return Body(mask_u, mask_v, (jet_u * mask_u).astype(np.float32),
                (jet_v * mask_v).astype(np.float32), jet_thrust(cfg), inside_u, inside_v,
                markers_u, markers_v, ghosts_u, ghosts_v, fluid_cells)
