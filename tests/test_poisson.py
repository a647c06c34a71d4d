import jax.numpy as jnp
import numpy as np
import pytest
import scipy.fft

from jaxfml.cfd.poisson import dct2, idct2, make_neumann_solver


@pytest.mark.parametrize("axis", [0, 1])
def test_dct2_matches_scipy_and_inverts(axis):
    x = np.random.default_rng(0).standard_normal((8, 6)).astype(np.float32)
    ours = np.asarray(dct2(jnp.asarray(x), axis))
    np.testing.assert_allclose(ours, scipy.fft.dct(x, type=2, axis=axis), atol=1e-5)
    back = np.asarray(idct2(jnp.asarray(ours), axis))
    np.testing.assert_allclose(back, x, atol=1e-5)


@pytest.mark.parametrize("method", ["sweep", "dct"])
def test_neumann_solve_residual(method):
    nx, ny, h = 40, 30, 0.1
    rhs = np.random.default_rng(1).standard_normal((nx, ny))
    rhs -= rhs.mean()
    phi = np.asarray(make_neumann_solver((nx, ny), (h, h), jnp.float32, method=method)(
        jnp.asarray(rhs, jnp.float32)), np.float64)
    pad = np.pad(phi, 1, mode="edge")  # mirror ghost = homogeneous Neumann
    lap = (pad[2:, 1:-1] + pad[:-2, 1:-1] + pad[1:-1, 2:] + pad[1:-1, :-2] - 4 * phi) / h**2
    assert np.max(np.abs(lap - rhs)) < 1e-4 * np.max(np.abs(rhs)) * 10
    assert abs(phi.mean()) < 1e-5


@pytest.mark.parametrize("method", ["sweep", "dct"])
def test_neumann_solve_manufactured(method):
    """cos(pi x / Lx) cos(2 pi y / Ly) satisfies the Neumann condition; the discrete
    eigenvalue is exact for the 5-point stencil."""
    nx, ny, h = 32, 24, 1.0 / 8
    x = (np.arange(nx) + 0.5) * h
    y = (np.arange(ny) + 0.5) * h
    lx, ly = nx * h, ny * h
    phi = np.cos(np.pi * x / lx)[:, None] * np.cos(2 * np.pi * y / ly)[None, :]
    lam = -(4 / h**2) * (np.sin(np.pi / (2 * nx)) ** 2 + np.sin(2 * np.pi / (2 * ny)) ** 2)
    out = make_neumann_solver((nx, ny), (h, h), method=method)(
        jnp.asarray(lam * phi, jnp.float32))
    np.testing.assert_allclose(np.asarray(out), phi, atol=2e-5)


def test_neumann_solver_methods_agree_and_auto_sweeps_on_a_cpu():
    """The y-DCT with Thomas sweeps along x equals the two-axis DCT on a mesh whose cells
    are not square (hx != hy) and whose right-hand side has a y-constant part; ``auto``
    picks the sweep (a scan) on the CPU backend."""
    import jax

    nx, ny, hx, hy = 36, 20, 0.15, 0.1
    rng = np.random.default_rng(5)
    rhs = rng.standard_normal((nx, ny)) + rng.standard_normal(nx)[:, None]
    rhs -= rhs.mean()
    r = jnp.asarray(rhs, jnp.float32)
    sweep = make_neumann_solver((nx, ny), (hx, hy), method="sweep")(r)
    dct = make_neumann_solver((nx, ny), (hx, hy), method="dct")(r)
    np.testing.assert_allclose(np.asarray(sweep), np.asarray(dct),
                               atol=2e-6 * float(np.abs(np.asarray(dct)).max()))
    assert abs(float(jnp.mean(sweep))) < 1e-6
    assert jax.default_backend() == "cpu"
    for method, scans in (("auto", True), ("sweep", True), ("dct", False)):
        jaxpr = str(jax.make_jaxpr(make_neumann_solver((nx, ny), (hx, hy), method=method))(r))
        assert ("scan" in jaxpr) == scans, method
    with pytest.raises(ValueError, match="method must be one of"):
        make_neumann_solver((nx, ny), (hx, hy), method="fft")


def _fv_laplacian(phi, m):
    """Finite-volume Neumann Laplacian of a cell-centred field on a stretched mesh."""
    gx = np.diff(phi, axis=0) / np.diff(m.xc)[:, None]
    gy = np.diff(phi, axis=1) / np.diff(m.yc)[None, :]
    gx = np.pad(gx, ((1, 1), (0, 0)))
    gy = np.pad(gy, ((0, 0), (1, 1)))
    return np.diff(gx, axis=0) / m.dx[:, None] + np.diff(gy, axis=1) / m.dy[None, :]


def test_separable_solve_residual_on_stretched_mesh():
    """Fast diagonalisation inverts the finite-volume Laplacian of a stretched mesh."""
    from jaxfml.cfd.mesh import Mesh, axis_edges
    from jaxfml.cfd.poisson import make_separable_solver

    m = Mesh(axis_edges(-4.0, 8.0, (-1.0, 2.0), 0.0, 0.1, 1.08, 0.6),
             axis_edges(-3.0, 3.0, (-1.0, 1.0), 0.0, 0.1, 1.08, 0.6))
    assert 0.09 < m.dx.min() < 0.11 and m.dx.max() > 0.4
    rhs = np.random.default_rng(2).standard_normal(m.shape)
    area = m.dx[:, None] * m.dy[None, :]
    rhs -= (rhs * area).sum() / area.sum()  # compatibility: zero net source
    solve = make_separable_solver(m.dx, m.dxu, m.dy, m.dyv)
    phi = np.asarray(solve(jnp.asarray(rhs, jnp.float32)), np.float64)
    res = _fv_laplacian(phi, m) - rhs
    assert np.max(np.abs(res)) < 1e-3 * np.max(np.abs(rhs))


def test_separable_solver_auto_sweeps_on_a_cpu():
    """``auto`` picks the Thomas sweeps (a scan) on the CPU backend, ``dense`` has none."""
    import jax

    from jaxfml.cfd.poisson import make_separable_solver

    assert jax.default_backend() == "cpu"
    h = np.linspace(0.5, 1.0, 6)
    rhs = jnp.zeros((6, 6), jnp.float32)
    for method, scans in (("auto", True), ("sweep", True), ("dense", False)):
        jaxpr = str(jax.make_jaxpr(make_separable_solver(h, h, h, h, method=method))(rhs))
        assert ("scan" in jaxpr) == scans, method


def test_separable_solver_refuses_an_unknown_method():
    from jaxfml.cfd.poisson import make_separable_solver

    h = np.full(4, 0.5)
    with pytest.raises(ValueError, match="method must be one of"):
        make_separable_solver(h, h, h, h, method="multigrid")


def test_separable_solver_equals_dct_on_uniform_mesh():
    from jaxfml.cfd.poisson import make_separable_solver

    nx, ny, h = 24, 16, 0.2
    rhs = np.random.default_rng(3).standard_normal((nx, ny))
    rhs -= rhs.mean()
    dx, dy = np.full(nx, h), np.full(ny, h)
    fd = make_separable_solver(dx, dx, dy, dy)(jnp.asarray(rhs, jnp.float32))
    dct = make_neumann_solver((nx, ny), (h, h))(jnp.asarray(rhs, jnp.float32))
    np.testing.assert_allclose(np.asarray(fd), np.asarray(dct), atol=2e-5)


@pytest.mark.parametrize("method", ["sweep", "dense"])
def test_separable_solve_equals_a_dense_solve(method):
    """On a mesh stretched unevenly on both axes, both separable solves (y modes with
    Thomas sweeps along x, or both axes diagonalised) give the dense least-squares
    solution, up to the constant."""
    from jaxfml.cfd.mesh import Mesh, axis_edges
    from jaxfml.cfd.poisson import make_separable_solver

    m = Mesh(axis_edges(-2.0, 4.0, (-0.5, 1.0), 0.0, 0.25, 1.15, 0.8),
             axis_edges(-1.5, 2.5, (-0.5, 0.5), 0.0, 0.25, 1.15, 0.8))
    nx, ny = m.shape
    assert not np.allclose(m.dy, m.dy[::-1])
    lap = np.stack([_fv_laplacian(e.reshape(nx, ny), m).ravel()
                    for e in np.eye(nx * ny)], axis=1)
    rhs = np.random.default_rng(4).standard_normal(m.shape)
    area = m.dx[:, None] * m.dy[None, :]
    rhs -= (rhs * area).sum() / area.sum()
    dense = np.linalg.lstsq(lap, rhs.ravel(), rcond=None)[0].reshape(nx, ny)
    phi = np.asarray(make_separable_solver(m.dx, m.dxu, m.dy, m.dyv, method=method)(
        jnp.asarray(rhs, jnp.float32)), np.float64)
    weighted_mean = lambda f: (f * area).sum() / area.sum()
    assert abs(weighted_mean(phi)) < 1e-5 * np.abs(phi).max()
    np.testing.assert_allclose(phi, dense - weighted_mean(dense), atol=1e-4 * np.abs(dense).max())


def test_capacitance_solve_of_an_embedded_neumann_problem_is_exact():
    """The Woodbury correction of the fast solve inverts an operator that differs from the
    Neumann Laplacian on a few rows: here the Laplacian with the links across a square's
    edges cut, the square's cells held to x = b and one far cell pinned. The result
    satisfies every row to round-off, and, on the remaining cells, is the Neumann solve of
    the region outside the square."""
    from jaxfml.cfd.poisson import make_capacitance_solver, make_neumann_solver

    n, h = 24, 0.25
    solve = make_neumann_solver((n, n), (h, h))
    inside = np.zeros((n, n), bool)
    inside[9:14, 8:15] = True
    # 1 where the link between cells (i, j) and (i + 1, j) (fx) or (i, j + 1) (fy) is kept.
    fx = np.ones((n, n), np.float32)
    fy = np.ones((n, n), np.float32)
    fx[:-1] = 1.0 - (inside[:-1] | inside[1:])
    fy[:, :-1] = 1.0 - (inside[:, :-1] | inside[:, 1:])
    fx[-1], fy[:, -1] = 0.0, 0.0
    pin = np.zeros((n, n), np.float32)
    pin[-1, -1] = 1.0
    fl = (~inside).astype(np.float32)

    def div_grad(x, wx, wy):
        gx = jnp.pad(jnp.diff(x, axis=0), ((0, 1), (0, 0))) * wx / h**2
        gy = jnp.pad(jnp.diff(x, axis=1), ((0, 0), (0, 1))) * wy / h**2
        return (gx - jnp.pad(gx[:-1], ((1, 0), (0, 0)))) + (gy - jnp.pad(gy[:, :-1],
                                                                         ((0, 0), (1, 0))))

    full = lambda x: div_grad(x, 1.0, 1.0)
    op = lambda x: ((fl * div_grad(x, fx, fy) + (1 - fl) * x) * (1 - pin) + pin * x)
    rows = inside.copy()
    rows[1:] |= inside[:-1]
    rows[:-1] |= inside[1:]
    rows[:, 1:] |= inside[:, :-1]
    rows[:, :-1] |= inside[:, 1:]
    rows[-1, -1] = True
    solve_op = make_capacitance_solver(solve, full, op, np.flatnonzero(rows.ravel()),
                                       np.full((n, n), h * h))
    b = np.random.default_rng(3).standard_normal((n, n)) * fl
    b -= fl * b.sum() / fl.sum()  # compatible on the region outside the square
    b[-1, -1] = 0.0
    x = solve_op(jnp.asarray(b, jnp.float32))
    res = np.asarray(op(x)) - b
    assert np.abs(res).max() < 1e-4 * np.abs(b).max()
    assert np.abs(np.asarray(x)[inside]).max() < 1e-5  # held at b = 0 there
