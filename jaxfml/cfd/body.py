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
    """

    mask_u: np.ndarray
    mask_v: np.ndarray
    jet_u: np.ndarray
    jet_v: np.ndarray
    jet_thrust: np.ndarray


def face_coordinates(cfg: CylinderConfig):
    """Coordinates relative to the cylinder centre.

    Returns:
      ((xu, yu), (xv, yv), (xn, yn)): x-face [nx, ny], y-face [nx, ny] and corner
      [nx + 1, ny + 1] meshes. x-face (i, j) sits at (xe[i + 1], yc[j]), matching
      jax-cfd's offset (1, 0.5); y-face (i, j) at (xc[i], ye[j + 1]), offset (0.5, 1).
    """
    m = cfg.mesh()
    xe, ye = m.xe - cfg.center[0], m.ye - cfg.center[1]
    xc, yc = 0.5 * (xe[1:] + xe[:-1]), 0.5 * (ye[1:] + ye[:-1])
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
    mask_u = (np.hypot(xu, yu) < RADIUS).astype(np.float32)
    mask_v = (np.hypot(xv, yv) < RADIUS).astype(np.float32)
    rn = np.hypot(xn, yn)
    fade = np.clip((rn - 0.25 * RADIUS) / (0.25 * RADIUS), 0.0, 1.0)
    psi = cfg.q_max * fade * _stream_function(np.arctan2(yn, xn), cfg)
    m = cfg.mesh()
    jet_u = (psi[1:, 1:] - psi[1:, :-1]) / m.dy[None, :]
    jet_v = -(psi[1:, 1:] - psi[:-1, 1:]) / m.dx[:, None]
    return Body(mask_u, mask_v, (jet_u * mask_u).astype(np.float32),
                (jet_v * mask_v).astype(np.float32), jet_thrust(cfg))
