"""Independent check of the momentum-exchange forces: a control-volume momentum balance.

For a box B around the cylinder, the force of the fluid on the body is

    F = closed-integral_{dB} (sigma . n - u (u . n)) ds + Phi - d/dt int_{B \\ body} u dV,

sigma = -p I + nu (grad u + grad u^T), Phi the momentum flux the jets carry out of the body.
Only box-edge values of u, v and p enter, so it shares nothing with the immersed-boundary
forcing from which :mod:`jaxfml.cfd.solver` computes the force.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxfml.cfd import body as body_lib
from jaxfml.cfd.config import CylinderConfig
from jaxfml.errors import ConfigError


class BoxTerms(NamedTuple):
    """surface: [2] closed integral of sigma . n - u (u . n) over the box edges;
    momentum: [2] fluid momentum inside the box, body faces excluded."""

    surface: jnp.ndarray
    momentum: jnp.ndarray


def make_box_probe(cfg: CylinderConfig, box=((-1.5, 2.5), (-1.5, 1.5))) -> Callable:
    """Returns ``probe(state, re) -> BoxTerms`` for the box nearest ``box`` on the grid.

    The box edges lie on x-faces iL, iR and y-faces jB, jT; cells iL+1..iR by jB+1..jT are
    inside. Values off their native points are averaged from the two (or four) neighbours.
    The box must lie where the mesh is uniform (spacing 1 / cells_per_d), as the fine box
    of a stretched mesh is.
    """
    h = cfg.h
    m = cfg.mesh()
    il, ir = (int(np.argmin(np.abs(m.xe[1:] - x))) for x in box[0])
    jb, jt = (int(np.argmin(np.abs(m.ye[1:] - y))) for y in box[1])
    near = lambda w, a, b: w[max(a - 2, 0):b + 3]
    if (np.ptp(near(m.dx, il, ir)) > 1e-9 * h or np.ptp(near(m.dy, jb, jt)) > 1e-9 * h
            or abs(m.dx[il] - h) > 1e-9 * h or abs(m.dy[jb] - h) > 1e-9 * h):
        raise ConfigError(f"box {box} is not inside the uniform part of the mesh")
    b = body_lib.make_body(cfg)
    w_u = np.zeros(cfg.shape, np.float32)
    w_u[il:ir + 1, jb + 1:jt + 1] = 1.0
    w_u[[il, ir], :] *= 0.5
    w_v = np.zeros(cfg.shape, np.float32)
    w_v[il + 1:ir + 1, jb:jt + 1] = 1.0
    w_v[:, [jb, jt]] *= 0.5
    w_u = jnp.asarray(w_u * (1 - b.inside_u))
    w_v = jnp.asarray(w_v * (1 - b.inside_v))

    def vertical(u, v, p, nu, i):
        """Per-cell (sigma . e_x - u u, sigma_yx - v u) on the x-face i, rows ``rows``."""
        j = np.arange(jb + 1, jt + 1)
        pf = 0.5 * (p[i, j] + p[i + 1, j])
        dudx = (u[i + 1, j] - u[i - 1, j]) / (2 * h)
        vbar = lambda ii: 0.5 * (v[ii, j - 1] + v[ii, j])
        dvdx = (vbar(i + 1) - vbar(i)) / h
        dudy = (u[i, j + 1] - u[i, j - 1]) / (2 * h)
        up, vp = u[i, j], 0.5 * (vbar(i) + vbar(i + 1))
        return (-pf + 2 * nu * dudx - up * up), (nu * (dvdx + dudy) - vp * up)

    def horizontal(u, v, p, nu, k):
        """Per-cell (sigma_xy - u v, sigma . e_y - v v) on the y-face k, columns ``cols``."""
        i = np.arange(il + 1, ir + 1)
        pf = 0.5 * (p[i, k] + p[i, k + 1])
        dvdy = (v[i, k + 1] - v[i, k - 1]) / (2 * h)
        ubar = lambda kk: 0.5 * (u[i - 1, kk] + u[i, kk])
        dudy = (ubar(k + 1) - ubar(k)) / h
        dvdx = (v[i + 1, k] - v[i - 1, k]) / (2 * h)
        up, vp = 0.5 * (ubar(k) + ubar(k + 1)), v[i, k]
        return (nu * (dudy + dvdx) - up * vp), (-pf + 2 * nu * dvdy - vp * vp)

    def probe(state, re) -> BoxTerms:
        u, v, p = state.u.data, state.v.data, state.p.data
        nu = 1.0 / re
        rx, ry = vertical(u, v, p, nu, ir)
        lx, ly = vertical(u, v, p, nu, il)
        tx, ty = horizontal(u, v, p, nu, jt)
        bx, by = horizontal(u, v, p, nu, jb)
        surface = h * jnp.stack([jnp.sum(rx - lx) + jnp.sum(tx - bx),
                                 jnp.sum(ry - ly) + jnp.sum(ty - by)])
        momentum = h**2 * jnp.stack([jnp.sum(w_u * u), jnp.sum(w_v * v)])
        return BoxTerms(surface, momentum)

    return probe
