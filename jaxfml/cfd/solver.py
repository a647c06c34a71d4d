"""Immersed-boundary Navier-Stokes solver for the cylinder with two synthetic jets.

Discretisation (staggered MAC grid on a tensor-product mesh, uniform or stretched,
:mod:`jaxfml.cfd.mesh`; jax-cfd layout: u at offset (1, 1/2), v at (1/2, 1), p at
(1/2, 1/2)):

* Finite volumes: convection in flux form, face values by QUICK (Leonard 1979) with the
  mesh's own quadratic weights, advecting velocities by linear interpolation; diffusion by
  the 5-point Laplacian with the local spacings. Both explicit, second order on smooth
  stretched meshes.
* Time: second-order Adams-Bashforth for convection and diffusion with one incremental
  projection per step: u* = u^n + dt (3/2 R^n - 1/2 R^{n-1} - grad p^n) (explicit Euler
  on the first step), direct forcing u** = u* + chi (u_s - u*) on faces inside the body,
  then lap(phi) = div(u**) / dt, u^{n+1} = u** - dt grad(phi), p^{n+1} = p^n + phi. One
  pressure solve per step (most of the cost); QUICK's upwind dissipation keeps AB2 stable
  at the Courant numbers the config allows.
* Boundaries (written here because jax-cfd 0.2.1 has no inflow/outflow and its
  advection is periodic-only): inflow u = U_in(y), v = 0; far field u = 1, v = 0
  (``freestream``) or no-slip walls (``channel``); convective outflow
  du/dt + U_c du/dx = 0 with U_c = 1, shifted uniformly so that the outflow flux equals
  the inflow flux (an outflow condition equivalent to the paper's d(u)/dx = 0 for the
  mean flow that lets vortices leave without reflection). Pressure is Neumann everywhere
  and solved exactly (:mod:`jaxfml.cfd.poisson`: DCT on a uniform mesh, fast
  diagonalisation on a stretched one).
* Forces by momentum exchange (docs/design.md, section 4): the force of the fluid on the body is
  F = dM_b/dt - I/dt + Phi, with I the impulse the direct forcing gives the fluid over the
  step, M_b the momentum held on the faces inside the body and Phi the momentum flux the
  jets carry out of it. C_D = 2 F_x, C_L = 2 F_y.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax_cfd.base import grids

from jaxfml.cfd import body as body_lib
from jaxfml.cfd.batching import vmap_members
from jaxfml.cfd.config import CylinderConfig, check_control, check_re
from jaxfml.cfd.poisson import make_capacitance_solver, make_neumann_solver, make_separable_solver

OUTFLOW_SPEED = 1.0


class FlowState(NamedTuple):
    """Flow state; jax-cfd GridArrays carry the staggered offsets and the grid.

    Attributes:
      u: x-velocity on x-faces, data [nx, ny]; column nx-1 is the outflow boundary.
      v: y-velocity on y-faces, data [nx, ny]; row ny-1 is the top boundary (v = 0).
      p: pressure at cell centres, data [nx, ny].
      rhs_u, rhs_v: convection + diffusion tendencies of the previous step [nx, ny] (AB2).
      time: simulated time, scalar.
      started: 0 before the first step (which then uses explicit Euler), else 1.
    """

    u: grids.GridArray
    v: grids.GridArray
    p: grids.GridArray
    rhs_u: jnp.ndarray
    rhs_v: jnp.ndarray
    time: jnp.ndarray
    started: jnp.ndarray


class StepInfo(NamedTuple):
    """Per-step diagnostics.

    Attributes:
      force: [2] force of the fluid on the cylinder (f_x, f_y).
      max_div: max |div u| over the cells after the last projection.
      cfl: max(|u| / dx + |v| / dy) dt with the local cell sizes.
    """

    force: jnp.ndarray
    max_div: jnp.ndarray
    cfl: jnp.ndarray


class Sample(NamedTuple):
    """QoI sample at the end of a 0.1 interval.

    Attributes:
      cd, cl: drag and lift coefficients 2 f_x, 2 f_y.
      max_div: max |div u| after the interval's last step.
      cfl: Courant number after the interval's last step.
      finite: whether the state stayed finite.
    """

    cd: jnp.ndarray
    cl: jnp.ndarray
    max_div: jnp.ndarray
    cfl: jnp.ndarray
    finite: jnp.ndarray


def make_grid(cfg: CylinderConfig) -> grids.Grid:
    """The jax-cfd grid carrying the staggered offsets: the physical domain on a uniform
    mesh; on a stretched mesh (which jax-cfd's uniform ``Grid`` cannot describe) the
    computational index space [0, nx] x [0, ny], with physical coordinates from
    ``cfg.mesh()``."""
    if cfg.uniform:
        return grids.Grid(cfg.shape, domain=(tuple(cfg.x_range), tuple(cfg.y_range)))
    nx, ny = cfg.shape
    return grids.Grid(cfg.shape, domain=((0.0, float(nx)), (0.0, float(ny))))


def inflow_profile(cfg: CylinderConfig) -> np.ndarray:
    """Inflow u at the cell centres of the left boundary, [ny]; mean 1 in both geometries."""
    y0, y1 = cfg.y_range
    yc = cfg.mesh().yc
    if cfg.geometry == "channel":
        s = (yc - y0) / (y1 - y0)
        return (6.0 * s * (1.0 - s)).astype(np.float32)
    return np.ones(len(yc), np.float32)


def initial_state(cfg: CylinderConfig, perturb: float = 0.0) -> FlowState:
    """Sudden start: u = (1, 0) (channel: the inflow profile) everywhere.

    Args:
      cfg: solver config.
      perturb: amplitude of a v-velocity blob exp(-((x - 1.5)^2 + y^2) / 0.25) placed
        behind the cylinder to trigger shedding sooner (docs/design.md, section 6); the first
        projection removes its divergence.
    """
    grid = make_grid(cfg)
    nx, ny = cfg.shape
    u = np.broadcast_to(inflow_profile(cfg)[None, :], (nx, ny)).copy()
    (_, _), (xv, yv), _ = body_lib.face_coordinates(cfg)
    v = (perturb * np.exp(-((xv - 1.5) ** 2 + yv**2) / 0.25)).astype(np.float32)
    v[:, -1] = 0.0
    arr = lambda d, off: grids.GridArray(jnp.asarray(d, jnp.float32), off, grid)
    zeros = jnp.zeros((nx, ny), jnp.float32)
    return FlowState(arr(u, (1.0, 0.5)), arr(v, (0.5, 1.0)), arr(zeros, (0.5, 0.5)),
                     zeros, zeros, jnp.float32(0.0), jnp.float32(0.0))


def _quick(m1, c0, p1, p2, vel, w):
    """QUICK value at the face between c0 and p1 given advecting velocity ``vel``: the
    quadratic through the two upwind values and the downwind one, with the weights
    ``w = (pos [3], neg [3])`` of :func:`_quick_weights` ((-1/8, 3/4, 3/8) when uniform)."""
    (a0, a1, a2), (b0, b1, b2) = w
    pos = a0 * m1 + a1 * c0 + a2 * p1
    neg = b0 * c0 + b1 * p1 + b2 * p2
    return jnp.where(vel >= 0, pos, neg)


def _lagrange(p0, p1, p2, x):
    """Weights of the quadratic through nodes p0, p1, p2 evaluated at x (arrays)."""
    return ((x - p1) * (x - p2) / ((p0 - p1) * (p0 - p2)),
            (x - p0) * (x - p2) / ((p1 - p0) * (p1 - p2)),
            (x - p0) * (x - p1) / ((p2 - p0) * (p2 - p1)))


def _quick_weights(pos: np.ndarray, at: np.ndarray, axis: int):
    """QUICK weights for faces at ``at`` [n] between nodes pos[k + 1] and pos[k + 2] of the
    padded node positions ``pos`` [n + 3], shaped to broadcast along ``axis``."""
    n = len(at)
    m1, c0, p1, p2 = (pos[k:k + n] for k in range(4))
    shape = (n, 1) if axis == 0 else (1, n)
    cast = lambda ws: tuple(jnp.asarray(w.reshape(shape), jnp.float32) for w in ws)
    return cast(_lagrange(m1, c0, p1, at)), cast(_lagrange(c0, p1, p2, at))


def _linear_weight(left: np.ndarray, right: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Weight of the right value in the linear interpolant at ``at``."""
    return (at - left) / (right - left)


class Ops(NamedTuple):
    rhs: Callable
    divergence: Callable
    grad: Callable


def make_ops(cfg: CylinderConfig) -> Ops:
    """Builds the spatial operators for ``cfg``'s mesh and boundaries (pure functions of
    arrays). Finite volumes on the staggered mesh: a u-face's volume spans the two cell
    centres beside it (``dxu``) by its cell's height, a v-face's its cell's width by
    ``dyv``; on a uniform mesh every factor below is h."""
    nx, ny = cfg.shape
    m = cfg.mesh()
    u_in = jnp.asarray(inflow_profile(cfg))
    wall_u = 0.0 if cfg.geometry == "channel" else 1.0
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    dx, dy, dxu, dyv = f32(m.dx), f32(m.dy), f32(m.dxu), f32(m.dyv)
    # Positions of the padded values (pad_u / pad_v layouts below; mirror ghosts at the
    # walls and the inlet, evenly spaced ghosts downstream), from which the QUICK weights
    # of the four flux families (exact quadratics on any mesh) and the diffusive
    # distances follow.
    xe, ye, xc, yc = m.xe, m.ye, m.xc, m.yc
    ux = np.concatenate([xe[0] - m.dx[0] * np.array([2.0, 1.0]), xe,
                         xe[-1] + m.dx[-1] * np.array([1.0, 2.0])])
    uy = np.concatenate([2 * ye[0] - yc[1::-1], yc, 2 * ye[-1] - yc[:-3:-1]])
    vx = np.concatenate([2 * xe[0] - xc[1::-1], xc, xc[-1] + m.dx[-1] * np.array([1.0, 2.0])])
    vy = np.concatenate([2 * ye[0] - ye[2:0:-1], ye, 2 * ye[-1] - ye[-2:-4:-1]])
    w_fx = _quick_weights(ux[1:], xc, 0)
    w_fy = _quick_weights(uy, ye, 1)
    w_gy = _quick_weights(vy[1:], yc, 1)
    w_gx = _quick_weights(vx, xe, 0)
    # Advecting velocities at the corners: v between cells i, i+1 at x = xe[i+1]; u
    # between cells k, k+1 at y = ye[k+1].
    a_vc = f32(_linear_weight(vx[2:nx + 2], vx[3:nx + 3], xe[1:]))[:, None]
    a_uc = f32(_linear_weight(uy[2:ny + 2], uy[3:ny + 3], ye[1:]))[None, :]
    # Distances between neighbouring values (ghosts included) for the diffusive fluxes:
    # u along x (faces -1..nx) and y (cells -1..ny), v along x (cells -1..nx) and y
    # (faces -1..ny).
    du_x, du_y = f32(np.diff(ux[2:nx + 4])), f32(np.diff(uy[1:ny + 3]))
    dv_x, dv_y = f32(np.diff(vx[1:nx + 3])), f32(np.diff(vy[2:ny + 4]))

    # Ghost cells are built with jnp.pad and selects rather than concatenations so that
    # XLA fuses them into the stencils that read them.
    x_ghost_u = np.arange(nx + 5) < 3  # inlet face and two ghosts upstream of it
    y_ghost_u = (np.arange(ny + 4) < 2) | (np.arange(ny + 4) >= ny + 2)
    y_ghost_v = (np.arange(ny + 5) < 2) | (np.arange(ny + 5) >= ny + 3)

    def pad_u(u):
        """[nx+5, ny+4]: x-face f at index f+3 (f = -1 is the inlet), y-cell j at j+2.

        Upstream: the inflow value; downstream: zero gradient; top and bottom: odd
        reflection about the wall value (u = 1 far field, u = 0 no slip).
        """
        ux = jnp.pad(u, ((3, 2), (0, 0)), mode="edge")
        ux = jnp.where(x_ghost_u[:, None], u_in[None, :], ux)
        uy = jnp.pad(ux, ((0, 0), (2, 2)), mode="symmetric")
        return jnp.where(y_ghost_u[None, :], 2.0 * wall_u - uy, uy)

    def pad_v(v):
        """[nx+4, ny+5]: x-cell i at index i+2, y-face k at k+3 (k = -1 the bottom wall).

        Top and bottom: odd reflection about the v = 0 boundary faces; upstream: odd
        reflection (v = 0 at the inlet); downstream: zero gradient.
        """
        vy = jnp.pad(jnp.pad(v, ((0, 0), (1, 0))), ((0, 0), (2, 2)), mode="reflect")
        vy = jnp.where(y_ghost_v[None, :], -vy, vy)
        vx = jnp.pad(jnp.pad(vy, ((2, 0), (0, 0)), mode="symmetric"), ((0, 2), (0, 0)),
                     mode="edge")
        return jnp.where((np.arange(nx + 4) < 2)[:, None], -vx, vx)

    def rhs(u, v, nu):
        """Convection + diffusion tendencies (du/dt, dv/dt), each [nx, ny]."""
        up, vp = pad_u(u), pad_v(v)
        # u momentum: x-fluxes at cell centres c = 0..nx-1.
        a = up[:, 2:-2]
        vel = 0.5 * (a[2:nx + 2] + a[3:nx + 3])
        fx = vel * _quick(a[1:nx + 1], a[2:nx + 2], a[3:nx + 3], a[4:nx + 4], vel, w_fx)
        # y-fluxes at corners (face i, node j), j = 0..ny.
        vc = vp[2:nx + 2, 2:ny + 3] + a_vc * (vp[3:nx + 3, 2:ny + 3] - vp[2:nx + 2, 2:ny + 3])
        b = up[3:nx + 3]
        fy = vc * _quick(b[:, 0:ny + 1], b[:, 1:ny + 2], b[:, 2:ny + 3], b[:, 3:ny + 4], vc,
                         w_fy)
        conv_u = -(jnp.diff(fx, axis=0, append=fx[-1:]) / dxu[:, None]
                   + jnp.diff(fy, axis=1) / dy[None, :])
        flux_x = (up[3:nx + 4, 2:ny + 2] - up[2:nx + 3, 2:ny + 2]) / du_x[:, None]
        flux_y = (up[3:nx + 3, 2:ny + 3] - up[3:nx + 3, 1:ny + 2]) / du_y[None, :]
        lap_u = (jnp.diff(flux_x, axis=0) / dxu[:, None]
                 + jnp.diff(flux_y, axis=1) / dy[None, :])
        # v momentum: y-fluxes at cell centres c = 0..ny-1.
        d = vp[2:nx + 2]
        vel = 0.5 * (d[:, 2:ny + 2] + d[:, 3:ny + 3])
        gy = vel * _quick(d[:, 1:ny + 1], d[:, 2:ny + 2], d[:, 3:ny + 3], d[:, 4:ny + 4], vel,
                          w_gy)
        # x-fluxes at corners (node i, face k), i = 0..nx.
        uc = up[2:nx + 3, 2:ny + 2] + a_uc * (up[2:nx + 3, 3:ny + 3] - up[2:nx + 3, 2:ny + 2])
        e = vp[:, 3:ny + 3]
        gx = uc * _quick(e[0:nx + 1], e[1:nx + 2], e[2:nx + 3], e[3:nx + 4], uc, w_gx)
        conv_v = -(jnp.diff(gx, axis=0) / dx[:, None]
                   + jnp.diff(gy, axis=1, append=gy[:, -1:]) / dyv[None, :])
        flux_x = (vp[2:nx + 3, 3:ny + 3] - vp[1:nx + 2, 3:ny + 3]) / dv_x[:, None]
        flux_y = (vp[2:nx + 2, 3:ny + 4] - vp[2:nx + 2, 2:ny + 3]) / dv_y[None, :]
        lap_v = (jnp.diff(flux_x, axis=0) / dx[:, None]
                 + jnp.diff(flux_y, axis=1) / dyv[None, :])
        return conv_u + nu * lap_u, conv_v + nu * lap_v

    first_col = (np.arange(nx) == 0).astype(np.float32)

    def divergence(u, v):
        """Cell divergence [nx, ny] with the inlet flux and the bottom wall included."""
        uw = jnp.pad(u[:-1], ((1, 0), (0, 0))) + first_col[:, None] * u_in[None, :]
        vs = jnp.pad(v[:, :-1], ((0, 0), (1, 0)))
        return (u - uw) / dx[:, None] + (v - vs) / dy[None, :]

    def grad(p):
        """Pressure gradient on the interior faces; zero on boundary faces (Neumann)."""
        gx = jnp.pad(jnp.diff(p, axis=0) / dxu[:-1, None], ((0, 1), (0, 0)))
        gy = jnp.pad(jnp.diff(p, axis=1) / dyv[None, :-1], ((0, 0), (0, 1)))
        return gx, gy

    return Ops(rhs, divergence, grad)


def make_pressure_solver(cfg: CylinderConfig) -> Callable:
    """``solve(rhs) -> phi`` for the discrete Neumann Laplacian div(grad(phi)) = rhs of
    ``cfg``'s mesh: the DCT solve of :func:`jaxfml.cfd.poisson.make_neumann_solver` on a
    uniform mesh, the separable solve of :func:`jaxfml.cfd.poisson.make_separable_solver`
    on a stretched one (on a CPU both take Thomas sweeps along x).

    The ghost-cell boundary keeps the two-axis DCT on a uniform mesh: its capacitance
    correction carries the fast solve's round-off into the fluid's divergence, and the
    sweeps' float32 error on the lowest y-modes raised its largest value over the 60
    steps of ``tests/test_solver.py``'s ghost test (72 x 48 mesh) from 1.0e-4 to 1.2e-4.
    """
    m = cfg.mesh()
    if cfg.uniform:
        return make_neumann_solver(m.shape, (cfg.h, cfg.h),
                                   method="dct" if cfg.ib == "ghost" else "auto")
    return make_separable_solver(m.dx, m.dxu, m.dy, m.dyv)


def check_inputs(cfg: CylinderConfig, control, re) -> None:
    """Checks the control (finite, |u| <= 1) and Re (in the config's range) where they are
    concrete values. Under a caller's ``jit``, ``vmap`` or ``grad`` they are tracers and are
    the caller's to check (with :func:`jaxfml.cfd.check_control` and
    :func:`jaxfml.cfd.check_re` on the concrete values before the transformation)."""
    if not isinstance(control, jax.core.Tracer):
        check_control(control)
    if not isinstance(re, jax.core.Tracer):
        check_re(re, cfg)


class _Window(NamedTuple):
    """The box of faces [rows, cols] that holds every marker stencil of one velocity grid,
    and the stencils' flat indices [M, 9] into that box.

    The markers read and write a few hundred faces around the cylinder. Scattering into a
    zero field the size of the mesh and adding it costs two passes over every face; sliced
    to this box, the scatter and the sum touch only the box. The sums are the same, term
    for term, so the result is the same to the bit.
    """

    rows: slice
    cols: slice
    idx: jnp.ndarray


def _window(idx: np.ndarray, shape: tuple[int, int]) -> _Window:
    """The :class:`_Window` of the flat face indices ``idx`` on a [nx, ny] field."""
    i, j = np.divmod(np.asarray(idx), shape[1])
    rows, cols = slice(int(i.min()), int(i.max()) + 1), slice(int(j.min()), int(j.max()) + 1)
    width = cols.stop - cols.start
    return _Window(rows, cols, jnp.asarray((i - rows.start) * width + (j - cols.start)))


def _interp(mk: body_lib.Markers, win: _Window, w: jnp.ndarray) -> jnp.ndarray:
    """Velocity at the markers [M] from a face field ``w`` [nx, ny]."""
    return jnp.sum(w[win.rows, win.cols].reshape(-1)[win.idx] * mk.weight, axis=1)


def _spread(mk: body_lib.Markers, win: _Window, du: jnp.ndarray,
            w: jnp.ndarray) -> jnp.ndarray:
    """``w`` [nx, ny] plus the spreading of the marker velocity changes ``du`` [M]."""
    vals = (mk.weight * (mk.volume * du)[:, None]).reshape(-1)
    box = (win.rows.stop - win.rows.start, win.cols.stop - win.cols.start)
    change = jnp.zeros(box[0] * box[1], du.dtype).at[win.idx.reshape(-1)].add(vals)
    return w.at[win.rows, win.cols].add(change.reshape(box))


def _force_markers(mk: body_lib.Markers, win: _Window, w: jnp.ndarray,
                   control) -> jnp.ndarray:
    """``w`` [nx, ny] after the marker forcing: the marker velocity changes
    dU = (A + ridge I)^-1 (U_target - U) spread back, so that the interpolated velocity
    equals the target (:class:`body_lib.Markers`)."""
    du = mk.solve @ (control * mk.target - _interp(mk, win, w))
    return _spread(mk, win, du, w)


def _body_projection(cfg: CylinderConfig, ops: Ops, poisson: Callable,
                     body: body_lib.Body) -> tuple[jnp.ndarray, jnp.ndarray, Callable]:
    """(free_u, free_v, project) of the ghost-cell boundary: the masks [nx, ny] of the
    faces the projection moves (those neither prescribed by :class:`body_lib.Ghosts` nor
    holding the interior field) and ``project(source) -> phi`` [nx, ny], the pressure
    increment with div(free grad phi) = source on the fluid cells, after the source's
    volume-weighted mean over them is removed (the prescribed faces' net flux, zero but
    for round-off and the continuation's error, would make the Neumann problem
    unsolvable). Body cells get phi = 0, and one far fluid cell (the last) is pinned to 0
    in place of its equation, which the others imply, so that the operator is regular.
    The solve is :func:`jaxfml.cfd.poisson.make_capacitance_solver` around the mesh's
    fast Neumann solve."""
    nx, ny = cfg.shape
    m = cfg.mesh()
    free = []
    for g, mask in ((body.ghosts_u, body.mask_u), (body.ghosts_v, body.mask_v)):
        f = np.ones(nx * ny, np.float32)
        f[np.asarray(g.idx)] = 0.0
        free.append(np.minimum(f.reshape(nx, ny), 1.0 - mask))
    fluid = np.asarray(body.fluid_cells)
    rows = fluid == 0
    rows |= free[0] == 0
    rows[1:] |= free[0][:-1] == 0  # x-face (i, j) is beside cells (i, j) and (i + 1, j)
    rows |= free[1] == 0
    rows[:, 1:] |= free[1][:, :-1] == 0
    pin = np.zeros((nx, ny), np.float32)
    pin[-1, -1] = 1.0
    rows[-1, -1] = True
    volume = np.outer(m.dx, m.dy)
    free_u, free_v, fl, pin_j = map(jnp.asarray, (*free, fluid, pin))
    zero = jnp.zeros((nx, ny), jnp.float32)
    lin_div = lambda gx, gy: ops.divergence(gx, gy) - ops.divergence(zero, zero)

    def full_op(x):
        return lin_div(*ops.grad(x))

    def op(x):
        gx, gy = ops.grad(x)
        a = fl * lin_div(free_u * gx, free_v * gy) + (1.0 - fl) * x
        return a * (1.0 - pin_j) + pin_j * x

    solve = make_capacitance_solver(poisson, full_op, op, np.flatnonzero(rows.reshape(-1)),
                                    volume)
    weights = jnp.asarray(volume * fluid, jnp.float32)

    def project(source):
        source = fl * (source - jnp.sum(weights * source) / jnp.sum(weights))
        return solve(source * (1.0 - pin_j))

    return free_u, free_v, project


def _set_ghosts(g: body_lib.Ghosts, w: jnp.ndarray, control) -> jnp.ndarray:
    """``w`` [nx, ny] with every ghost face continued from its image point,
    u_g = (1 - c) u_B + c u(x_I) (:class:`body_lib.Ghosts`)."""
    flat = w.reshape(-1)
    image = jnp.sum(flat[g.stencil] * g.weight, axis=1)
    return flat.at[g.idx].set((1.0 - g.coef) * control * g.target + g.coef * image).reshape(
        w.shape)


def make_step(cfg: CylinderConfig, diagnostics: bool = True) -> Callable:
    """Returns ``step(state, control, re) -> (state, StepInfo)`` advancing one dt.

    ``control`` (jet u in [-1, 1]) and ``re`` are traced scalars, so the step can be
    vmapped over either and differentiated with respect to the control. With
    ``diagnostics=False`` the step returns the state alone and skips every reduction
    (used for all but the last step of an interval).
    """
    nx, ny = cfg.shape
    dt = cfg.dt
    m = cfg.mesh()
    ops = make_ops(cfg)
    body = body_lib.make_body(cfg)
    chi_u, chi_v = jnp.asarray(body.mask_u), jnp.asarray(body.mask_v)
    jet_u, jet_v = jnp.asarray(body.jet_u), jnp.asarray(body.jet_v)
    in_u, in_v = jnp.asarray(body.inside_u), jnp.asarray(body.inside_v)
    mk_u, mk_v = (body_lib.Markers(*map(jnp.asarray, mk)) for mk in (body.markers_u,
                                                                       body.markers_v))
    markers, ghosts = cfg.ib == "markers", cfg.ib == "ghost"
    if markers:
        win_u, win_v = (_window(mk.idx, (nx, ny)) for mk in (body.markers_u, body.markers_v))
    gh_u, gh_v = (body_lib.Ghosts(*map(jnp.asarray, g)) for g in (body.ghosts_u,
                                                                  body.ghosts_v))
    fluid = jnp.asarray(body.fluid_cells)
    area_u = jnp.asarray(np.outer(m.dxu, m.dy), jnp.float32)
    area_v = jnp.asarray(np.outer(m.dx, m.dyv), jnp.float32)
    inv_hx = jnp.asarray(1.0 / m.dx, jnp.float32)[:, None]
    inv_hy = jnp.asarray(1.0 / m.dy, jnp.float32)[None, :]
    poisson = make_pressure_solver(cfg)
    if ghosts:
        free_u, free_v, project = _body_projection(cfg, ops, poisson, body)
        # The body's momentum in the force balance covers every face it prescribes.
        in_u, in_v = jnp.maximum(in_u, 1.0 - free_u), jnp.maximum(in_v, 1.0 - free_v)
    inflow_flux = float(np.sum(inflow_profile(cfg) * m.dy))
    dy_out = jnp.asarray(m.dy, jnp.float32)
    height = cfg.y_range[1] - cfg.y_range[0]
    top_row = (np.arange(ny) < ny - 1).astype(np.float32)[None, :]
    last_col = np.arange(nx) == nx - 1

    def step(state: FlowState, control, re):
        check_inputs(cfg, control, re)
        nu = 1.0 / re
        u0, v0, p = state.u.data, state.v.data, state.p.data
        ru, rv = ops.rhs(u0, v0, nu)
        c_new = 1.0 + 0.5 * state.started
        c_old = -0.5 * state.started
        gx, gy = ops.grad(p)
        u_star = u0 + dt * (c_new * ru + c_old * state.rhs_u - gx)
        v_star = (v0 + dt * (c_new * rv + c_old * state.rhs_v - gy)) * top_row
        u_out = u0[-1] - dt * OUTFLOW_SPEED * (u0[-1] - u0[-2]) / float(m.dx[-1])
        u_out = u_out + (inflow_flux - jnp.sum(u_out * dy_out)) / height
        u_star = jnp.where(last_col[:, None], u_out[None, :], u_star)
        u_ib = u_star + chi_u * (control * jet_u - u_star)
        v_ib = v_star + chi_v * (control * jet_v - v_star)
        if markers:
            u_ib = _force_markers(mk_u, win_u, u_ib, control)
            v_ib = _force_markers(mk_v, win_v, v_ib, control)
        elif ghosts:
            u_ib, v_ib = _set_ghosts(gh_u, u_ib, control), _set_ghosts(gh_v, v_ib, control)
        corr_u, corr_v = u_ib - u_star, v_ib - v_star
        source = ops.divergence(u_ib, v_ib) / dt
        if ghosts:
            # The projection sees the body: div u = 0 on the fluid cells, the prescribed
            # faces as Neumann data and left as they are; the pressure gradient withheld
            # from them is the wall's reaction, part of the body's impulse on the fluid.
            phi = jax.named_call(project, name="pressure")(source)
            px, py = ops.grad(phi)
            corr_u, corr_v = corr_u + dt * (1.0 - free_u) * px, corr_v + dt * (1.0 - free_v) * py
            px, py = free_u * px, free_v * py
        else:
            phi = jax.named_call(poisson, name="pressure")(source)
            px, py = ops.grad(phi)
        u1, v1 = u_ib - dt * px, v_ib - dt * py
        wrap = lambda like, d: grids.GridArray(d, like.offset, like.grid)
        new = FlowState(wrap(state.u, u1), wrap(state.v, v1), wrap(state.p, p + phi),
                        ru, rv, state.time + dt, jnp.ones_like(state.started))
        if not diagnostics:
            return new
        cfl = jnp.max(jnp.abs(u1) * inv_hx + jnp.abs(v1) * inv_hy) * dt
        impulse = jnp.stack([jnp.sum(corr_u * area_u), jnp.sum(corr_v * area_v)])
        m_old = jnp.stack([jnp.sum(in_u * u0 * area_u), jnp.sum(in_v * v0 * area_v)])
        m_new = jnp.stack([jnp.sum(in_u * u1 * area_u), jnp.sum(in_v * v1 * area_v)])
        thrust = jnp.asarray(body.jet_thrust, jnp.float32) * control**2
        force = (m_new - m_old - impulse) / dt + thrust
        info = StepInfo(force.astype(jnp.float32),
                        jnp.max(jnp.abs(fluid * ops.divergence(u1, v1))), cfl)
        return new, info

    return step


def make_advance(cfg: CylinderConfig, remat_steps: bool = False) -> Callable:
    """Returns ``advance(state, control, re, n) -> (state, StepInfo)``: ``n`` solver steps
    (static) with the control held, the info of the last step; jit with
    ``static_argnums=3``. ``remat_steps`` makes each step a ``jax.checkpoint`` region, so
    reverse-mode AD keeps only the state between steps and recomputes the rest."""
    light = make_step(cfg, diagnostics=False)
    full = make_step(cfg)
    if remat_steps:
        light, full = jax.checkpoint(light), jax.checkpoint(full)

    def advance(state, control, re, n: int):
        if n < 1:
            raise ValueError(f"advance needs n >= 1 steps, got {n}")
        check_inputs(cfg, control, re)
        state, _ = jax.lax.scan(lambda s, _: (light(s, control, re), None), state, None,
                                length=n - 1)
        return full(state, control, re)

    return advance


def make_interval(cfg: CylinderConfig, remat_steps: bool = False) -> Callable:
    """Returns ``interval(state, control, re) -> (state, Sample)`` advancing Delta t = 0.1
    (``cfg.substeps`` solver steps, a ``lax.scan``) with the control held constant.

    Forces, divergence, Courant number and finiteness are evaluated on the interval's last
    step, where the QoIs are sampled; a run that breaks inside an interval shows there as
    NaN or a CFL breach, so it is caught in the interval it starts. ``remat_steps``: see
    :func:`make_advance` (for gradients, :mod:`jaxfml.cfd.adjoint`).
    """
    advance = make_advance(cfg, remat_steps)

    def interval(state, control, re):
        check_inputs(cfg, control, re)
        state, info = advance(state, control, re, cfg.substeps)
        finite = jnp.all(jnp.isfinite(state.u.data)) & jnp.all(jnp.isfinite(state.v.data))
        return state, Sample(2.0 * info.force[0], 2.0 * info.force[1], info.max_div,
                             info.cfl, finite)

    return interval


def make_trajectory(cfg: CylinderConfig) -> Callable:
    """Returns ``trajectory(state, controls, re) -> (state, Sample)``: one interval per
    entry of ``controls`` [T]; the Sample fields are [T] (vmap for batches)."""
    interval = make_interval(cfg)

    def trajectory(state, controls, re):
        check_inputs(cfg, controls, re)
        return jax.lax.scan(lambda s, c: interval(s, c, re), state, controls)

    return trajectory


@functools.lru_cache(maxsize=None)
def jitted_trajectory(cfg: CylinderConfig, batched: bool = False) -> Callable:
    """Cached ``jit`` of :func:`make_trajectory` (mapped over a leading axis if ``batched``,
    by :func:`jaxfml.cfd.batching.vmap_members`), so repeated calls with one config compile
    once; concrete controls and Re are checked before the call (:func:`check_inputs`)."""
    fn = make_trajectory(cfg)
    if batched:
        fn = vmap_members(fn, cfg.cells)
    jitted = jax.jit(fn)

    @functools.wraps(jitted)
    def checked(state, controls, re):
        check_inputs(cfg, controls, re)
        return jitted(state, controls, re)

    return checked
