"""Frozen, validated configuration of the cylinder-with-jets flow solver.

All physical quantities are in units of U_inf = 1, D = 1, rho = 1 (nu = 1/Re). The
config is hashable and static under ``jit``; the Reynolds number and the jet control
are traced arguments of the step function, never fields here.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math

from jaxfml.errors import ConfigError

QOI_DT = 0.1
"""The quantity-of-interest (data, surrogate and control) interval Delta t."""

DIFFUSION_NUMBER = 0.6
"""Largest 8 nu dt / h^2 the time step allows. Adams-Bashforth 2 alone is stable up to 1
for diffusion, but with convection on top its region narrows: 0.8 diverged on the
confined cylinder at 80 cells/D (Re = 100; a one-off run with the earlier limit), so the
step keeps a wider margin."""


@dataclasses.dataclass(frozen=True)
class CylinderConfig:
    """Cylinder in a rectangular domain, inflow (1, 0) at left, far field (1, 0) at top and
    bottom (``"freestream"``) or no-slip walls with a parabolic inflow (``"channel"``), and
    a convective outflow at right.

    Attributes:
      cells_per_d: cells per cylinder diameter where the mesh is finest (h = 1 / cells_per_d
        there; everywhere on a uniform mesh).
      x_range, y_range: physical domain.
      center: cylinder centre; diameter is 1.
      geometry: ``"freestream"`` (the paper's) or ``"channel"`` (Rabault et al. 2019).
      q_max: jet flux per unit control, Q_j = q_max u U_inf D (docs/design.md, section 2).
      jet_width_deg: opening omega of each jet (degrees).
      jet_angles_deg: centres theta0 of the top (+Q) and bottom (-Q) jets.
      cfl: target Courant number |u|_max dt / h with |u|_max = ``u_ref``.
      u_ref: velocity bound used to choose dt (the peak speed near the cylinder).
      re_min, re_max: Reynolds numbers this config accepts.
      min_cells_per_bl: required cells across D / sqrt(Re_max), the laminar boundary-layer
        scale; guards against a grid too coarse for the Reynolds number.
      stretch: growth ratio of the cell size per cell outside the fine box (1: a uniform
        mesh; :mod:`jaxfml.cfd.mesh`).
      fine_x, fine_y: the fine box (uniform spacing h) around the cylinder and near wake,
        relative to the centre; unused on a uniform mesh.
      h_max: largest cell size of a stretched mesh.
      ib: immersed boundary, ``"markers"`` (Lagrangian markers whose velocities are
        imposed exactly, docs/design.md, section 14), ``"ghost"`` (the faces beside the body
        continued from the fluid along the surface normal and held by a projection that
        sees the body: a sharp boundary) or ``"mask"`` (the first release's staircase of
        forced faces).
      ib_retraction: inward shift of the markers from the surface, in fine cells.
      ib_interior_depth: with markers, faces more than this many fine cells below the
        surface are forced to the interior jet field (docs/design.md, section 14); from
        ``cells_per_d / 2`` on (the radius), nothing inside is forced.
    """

    cells_per_d: int = 20
    x_range: tuple[float, float] = (-10.0, 20.0)
    y_range: tuple[float, float] = (-10.0, 10.0)
    center: tuple[float, float] = (0.0, 0.0)
    geometry: str = "freestream"
    q_max: float = 0.06
    jet_width_deg: float = 18.0
    jet_angles_deg: tuple[float, float] = (90.0, 270.0)
    cfl: float = 0.35
    u_ref: float = 2.0
    re_min: float = 100.0
    re_max: float = 1000.0
    min_cells_per_bl: float = 0.6
    stretch: float = 1.0
    fine_x: tuple[float, float] = (-1.0, 3.0)
    fine_y: tuple[float, float] = (-1.0, 1.0)
    h_max: float = 0.25
    ib: str = "markers"
    ib_retraction: float = 0.3
    ib_interior_depth: float = 3.5

    def __post_init__(self):
        validate_config(self)

    @property
    def h(self) -> float:
        """The finest cell size 1 / cells_per_d."""
        return 1.0 / self.cells_per_d

    @property
    def uniform(self) -> bool:
        return self.stretch == 1.0

    def mesh(self):
        """The tensor-product :class:`jaxfml.cfd.mesh.Mesh` of this config."""
        return _mesh(self)

    @property
    def shape(self) -> tuple[int, int]:
        """Cells (nx, ny)."""
        if self.uniform:
            nx = round((self.x_range[1] - self.x_range[0]) * self.cells_per_d)
            ny = round((self.y_range[1] - self.y_range[0]) * self.cells_per_d)
            return nx, ny
        return self.mesh().shape

    @property
    def cells(self) -> int:
        """Cells of the mesh, nx * ny."""
        nx, ny = self.shape
        return nx * ny

    @property
    def substeps(self) -> int:
        """Solver steps per QoI interval: the smallest n with u_ref (0.1/n) / h <= cfl and
        (0.1/n) 8 / (re_min h^2) <= :data:`DIFFUSION_NUMBER`."""
        convective = QOI_DT * self.u_ref / (self.cfl * self.h)
        diffusive = QOI_DT * 8.0 / (DIFFUSION_NUMBER * self.re_min * self.h**2)
        return max(1, math.ceil(max(convective, diffusive) - 1e-9))

    @property
    def dt(self) -> float:
        """Solver time step; divides 0.1 exactly by construction."""
        return QOI_DT / self.substeps

    def key(self) -> str:
        """Short stable hash of :meth:`to_dict` (names cached states and data files)."""
        blob = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:12]

    def to_dict(self) -> dict:
        """Every field, except the mesh fields added after the first release while they
        hold the values that reproduce it (:data:`LEGACY`), so that records and
        keys written before those fields existed still name the same solver."""
        d = dataclasses.asdict(self)
        for k, v in LEGACY.items():
            if d[k] == v:
                del d[k]
        if self.uniform:
            for k in ("fine_x", "fine_y", "h_max"):
                d.pop(k, None)
        if self.ib != "markers":
            for k in MARKER_FIELDS:
                d.pop(k, None)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CylinderConfig":
        """Inverse of :meth:`to_dict`: a field that is absent takes its :data:`LEGACY` value,
        except the :data:`MARKER_FIELDS` of a staircase or ghost-cell config (which does
        not use them and whose records leave them out): those keep their defaults."""
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - fields
        if unknown:
            raise ConfigError(f"unknown CylinderConfig fields: {sorted(unknown)}")
        full = {**LEGACY, **d}
        if full["ib"] != "markers":
            for k in set(MARKER_FIELDS) - set(d):
                full.pop(k, None)
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in full.items()})


LEGACY = {"stretch": 1.0, "ib": "mask", "ib_interior_depth": 2.0}
"""Values of the later fields that reproduce the solver that wrote the records without
them (the first release's uniform mesh and staircase boundary; the markers' interior
forcing two cells deep, the depth before it was a field); :meth:`CylinderConfig.to_dict`
leaves them out."""


MARKER_FIELDS = ("ib_retraction", "ib_interior_depth")
"""Fields only the marker boundary uses: a staircase or ghost-cell config's record leaves
them out."""
IB_KINDS = ("markers", "mask", "ghost")
"""The immersed boundaries (docs/design.md, section 14)."""


@functools.lru_cache(maxsize=64)
def _mesh(cfg: CylinderConfig):
    from jaxfml.cfd.mesh import Mesh, axis_edges

    edges = [axis_edges(lo, hi, (c + f[0], c + f[1]), c, cfg.h, cfg.stretch, cfg.h_max)
             for (lo, hi), c, f in ((cfg.x_range, cfg.center[0], cfg.fine_x),
                                    (cfg.y_range, cfg.center[1], cfg.fine_y))]
    return Mesh(*edges)


def min_cells_per_d(re: float, cells_per_bl: float = 0.6) -> float:
    """Cells per diameter needed to put ``cells_per_bl`` cells across D / sqrt(Re)."""
    return cells_per_bl * math.sqrt(re)


def validate_config(cfg: CylinderConfig) -> None:
    """Raises :class:`ConfigError` with a readable message for an unusable config."""
    if cfg.geometry not in ("freestream", "channel"):
        raise ConfigError(f"geometry must be 'freestream' or 'channel', got {cfg.geometry!r}")
    if cfg.ib not in IB_KINDS:
        raise ConfigError(f"ib must be one of {', '.join(map(repr, IB_KINDS))}, got {cfg.ib!r}")
    if not (math.isfinite(cfg.ib_retraction) and 0.0 <= cfg.ib_retraction <= 1.0):
        raise ConfigError(f"ib_retraction must be in [0, 1] cells, got {cfg.ib_retraction}")
    if not (math.isfinite(cfg.stretch) and 1.0 <= cfg.stretch <= 1.1):
        raise ConfigError(f"stretch must be in [1, 1.1] (growth per cell), got {cfg.stretch}")
    if not isinstance(cfg.cells_per_d, int) or cfg.cells_per_d < 4:
        raise ConfigError(f"cells_per_d must be an integer >= 4, got {cfg.cells_per_d!r}")
    if cfg.ib == "markers" and not (math.isfinite(cfg.ib_interior_depth) and 2.0
                                    <= cfg.ib_interior_depth <= 0.5 * cfg.cells_per_d):
        raise ConfigError(f"ib_interior_depth must be in [2, cells_per_d / 2 = "
                          f"{0.5 * cfg.cells_per_d:g}] cells, got {cfg.ib_interior_depth}")
    (x0, x1), (y0, y1) = cfg.x_range, cfg.y_range
    if not (x0 < cfg.center[0] - 1 and x1 > cfg.center[0] + 1 and
            y0 < cfg.center[1] - 1 and y1 > cfg.center[1] + 1):
        raise ConfigError("the cylinder must lie at least one diameter inside the domain")
    if cfg.uniform:
        _validate_uniform(cfg)
    else:
        _validate_stretched(cfg)
    _validate_physics(cfg)


def _validate_uniform(cfg: CylinderConfig) -> None:
    (x0, x1), (y0, y1) = cfg.x_range, cfg.y_range
    nx, ny = cfg.shape
    for name, n, length in (("x", nx, x1 - x0), ("y", ny, y1 - y0)):
        if abs(n / cfg.cells_per_d - length) > 1e-9:
            raise ConfigError(f"{name}-extent {length} is not a whole number of cells "
                              f"at {cfg.cells_per_d} cells per diameter")
        if n % 2:
            raise ConfigError(f"{name} must have an even number of cells (got {n}): the "
                              "DCT pressure solve uses even lengths")


def _validate_stretched(cfg: CylinderConfig) -> None:
    for name, f in (("fine_x", cfg.fine_x), ("fine_y", cfg.fine_y)):
        if not (f[0] <= -RADIUS_FINE and f[1] >= RADIUS_FINE):
            raise ConfigError(f"{name} = {f} must contain the cylinder with a margin: need "
                              f"{name}[0] <= -{RADIUS_FINE} and {name}[1] >= {RADIUS_FINE}")
    if not (math.isfinite(cfg.h_max) and cfg.h_max >= cfg.h):
        raise ConfigError(f"h_max must be >= the fine cell size {cfg.h:g}, got {cfg.h_max}")


RADIUS_FINE = 0.75
"""Half-width the fine box of a stretched mesh must at least have (the cylinder radius is
0.5; the markers and forcing stencils reach a few cells beyond it)."""


def _validate_physics(cfg: CylinderConfig) -> None:
    if not (0.0 < cfg.cfl <= 1.0):
        raise ConfigError(f"cfl must be in (0, 1], got {cfg.cfl}")
    if not (0.0 <= cfg.q_max <= 0.5):
        raise ConfigError(f"q_max must be in [0, 0.5], got {cfg.q_max}")
    if not (0.0 < cfg.jet_width_deg < 90.0):
        raise ConfigError(f"jet_width_deg must be in (0, 90), got {cfg.jet_width_deg}")
    top, bottom = cfg.jet_angles_deg
    half = 0.5 * cfg.jet_width_deg
    if not (half < top and top + half < bottom - half and bottom + half < 360.0):
        raise ConfigError("jet_angles_deg must be (top, bottom) with non-overlapping openings "
                          f"inside (0, 360) degrees, got {cfg.jet_angles_deg}")
    finite = all(map(math.isfinite, (cfg.re_min, cfg.re_max)))
    if not (0.0 < cfg.re_min <= cfg.re_max) or not finite:
        raise ConfigError(f"need 0 < re_min <= re_max, got {cfg.re_min}, {cfg.re_max}")
    need = min_cells_per_d(cfg.re_max, cfg.min_cells_per_bl)
    if cfg.cells_per_d < need:
        raise ConfigError(
            f"resolution too coarse for Re = {cfg.re_max:g}: {cfg.cells_per_d} cells per "
            f"diameter, need at least {math.ceil(need)} ({cfg.min_cells_per_bl} cells across "
            "D/sqrt(Re)); raise cells_per_d or lower re_max")


def check_re(re, cfg: CylinderConfig) -> None:
    """Host-side check of concrete Reynolds numbers (scalar or array) against ``cfg``."""
    import numpy as np

    arr = np.asarray(re, dtype=float)
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ConfigError(f"Reynolds number must be finite and > 0, got {arr}")
    if np.any(arr < cfg.re_min - 1e-6) or np.any(arr > cfg.re_max + 1e-6):
        raise ConfigError(f"Reynolds number {arr} outside this config's range "
                          f"[{cfg.re_min:g}, {cfg.re_max:g}]")


def check_control(u) -> None:
    """Host-side check of concrete jet controls: finite and |u| <= 1."""
    import numpy as np

    arr = np.asarray(u, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ConfigError("jet control contains NaN or inf")
    if np.any(np.abs(arr) > 1.0 + 1e-6):
        raise ConfigError(f"jet control must satisfy |u| <= 1, got max |u| = {np.abs(arr).max():g}")
