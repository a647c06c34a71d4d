"""Tensor-product meshes: uniform, or fine around the cylinder and growing towards the edges.

Each axis is a list of cell edges. A stretched axis is uniform (spacing h0) on a fine
interval that contains the cylinder and its near wake; outside it the spacing grows
geometrically by ``ratio`` per cell up to ``h_max`` and then stays there, and the cells
beyond the fine interval are scaled by one common factor (within a few per cent of 1) so
that the last edge falls on the domain edge. A ratio of 1 gives the uniform mesh.

The staggered (MAC) layout is jax-cfd's: cell (i, j) spans [xe_i, xe_{i+1}] x
[ye_j, ye_{j+1}]; u(i, j) sits on its right face (xe_{i+1}, yc_j), v(i, j) on its top face
(xc_i, ye_{j+1}), p(i, j) at the centre (xc_i, yc_j).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from jaxfml.errors import ConfigError


class Mesh(NamedTuple):
    """Cell edges of both axes, relative to nothing (physical coordinates).

    Attributes:
      xe: [nx + 1] x-edges, increasing; xe[0] and xe[-1] are the domain edges.
      ye: [ny + 1] y-edges.
    """

    xe: np.ndarray
    ye: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.xe) - 1, len(self.ye) - 1

    @property
    def xc(self) -> np.ndarray:
        """[nx] cell-centre x."""
        return 0.5 * (self.xe[1:] + self.xe[:-1])

    @property
    def yc(self) -> np.ndarray:
        return 0.5 * (self.ye[1:] + self.ye[:-1])

    @property
    def dx(self) -> np.ndarray:
        """[nx] cell widths."""
        return np.diff(self.xe)

    @property
    def dy(self) -> np.ndarray:
        return np.diff(self.ye)

    @property
    def dxu(self) -> np.ndarray:
        """[nx] x-extent of the u control volumes: centre-to-centre distance across each
        x-face; the outflow face (the last) gets half its cell."""
        dx = self.dx
        return np.append(0.5 * (dx[1:] + dx[:-1]), 0.5 * dx[-1])

    @property
    def dyv(self) -> np.ndarray:
        """[ny] y-extent of the v control volumes; the top boundary face gets half a cell."""
        dy = self.dy
        return np.append(0.5 * (dy[1:] + dy[:-1]), 0.5 * dy[-1])

    @property
    def h_min(self) -> float:
        return float(min(self.dx.min(), self.dy.min()))

    def is_uniform(self, rtol: float = 1e-9) -> bool:
        dx, dy = self.dx, self.dy
        return bool(np.ptp(dx) <= rtol * dx[0] and np.ptp(dy) <= rtol * dy[0]
                    and abs(dx[0] - dy[0]) <= rtol * dx[0])


def _outer(length: float, h0: float, ratio: float, h_max: float) -> np.ndarray:
    """Spacings from the fine interval outwards over ``length``, summing to it exactly."""
    if length <= 0:
        return np.zeros(0)
    if ratio == 1.0:
        n = round(length / h0)
        if n < 1 or abs(n * h0 - length) > 1e-6 * h0:
            raise ConfigError(f"a uniform axis needs whole cells: {length:g} is not a multiple "
                              f"of h = {h0:g}")
        return np.full(n, h0)
    steps, total, h = [], 0.0, h0
    while total < length - 1e-12:
        h = min(h * ratio, h_max)
        steps.append(h)
        total += h
    if total - length > 0.5 * steps[-1] and len(steps) > 1:
        total -= steps.pop()
    return np.asarray(steps) * (length / total)


def axis_edges(lo: float, hi: float, fine: tuple[float, float], centre: float, h0: float,
               ratio: float = 1.0, h_max: float | None = None) -> np.ndarray:
    """Cell edges of one axis.

    Args:
      lo, hi: domain edges.
      fine: (a, b) interval of uniform spacing h0; its edges are moved to the nearest
        multiples of h0 from ``centre`` so that the cylinder centre lies on an edge.
      centre: cylinder centre coordinate on this axis.
      h0: fine spacing.
      ratio: growth factor per cell outside the fine interval (1: uniform everywhere).
      h_max: largest spacing (default: no cap).

    Returns:
      [n + 1] increasing edges with edges[0] = lo and edges[-1] = hi.
    """
    if ratio == 1.0:
        widths = _outer(hi - lo, h0, 1.0, h0)
    else:
        a = centre + h0 * round((max(fine[0], lo) - centre) / h0)
        b = centre + h0 * round((min(fine[1], hi) - centre) / h0)
        a, b = max(a, lo), min(b, hi)
        cap = math.inf if h_max is None else h_max
        widths = np.concatenate([_outer(a - lo, h0, ratio, cap)[::-1],
                                 np.full(round((b - a) / h0), h0),
                                 _outer(hi - b, h0, ratio, cap)])
    edges = lo + np.concatenate([[0.0], np.cumsum(widths)])
    edges[-1] = hi
    return edges


def growth(edges: np.ndarray) -> float:
    """Largest ratio of neighbouring cell widths (either way)."""
    w = np.diff(edges)
    r = w[1:] / w[:-1]
    return float(np.max(np.maximum(r, 1.0 / r))) if len(r) else 1.0
