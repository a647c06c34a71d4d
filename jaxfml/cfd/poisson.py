"""Pressure Poisson solves with homogeneous Neumann conditions on tensor-product meshes.

On a uniform mesh, jax-cfd's pressure solvers either assume periodic axes (FFT) or fall
back to dense eigendecompositions on every axis when any axis is non-periodic, which
costs ~10x more at our sizes. The cell-centred 5-point Neumann Laplacian is diagonalised
exactly by the DCT-II on each axis, and ``jax.scipy.fft.dct`` is slow on CPU, so the DCT-II and its
exact inverse are written here on top of a complex FFT with Makhoul's reordering
(J. Makhoul, IEEE Trans. ASSP 28, 1980). On a CPU the uniform solve takes the DCT along
y alone and Thomas sweeps along x, as the stretched solve below does.

On a stretched mesh the finite-volume Laplacian is still separable, L = L_x (+) L_y, and
each 1-D factor is similar to a symmetric matrix. :func:`make_separable_solver` solves it
exactly by partial diagonalisation (after Lynch, Rice & Thomas, Numer. Math. 6, 1964):
an eigendecomposition along y computed once, then one tridiagonal solve along x per
y-mode (on a CPU; fast diagonalisation of both axes on an accelerator).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np


def _move(x: jnp.ndarray, axis: int) -> jnp.ndarray:
    return jnp.moveaxis(x, axis, -1)


def _twiddle(n: int, sign: float, dtype) -> jnp.ndarray:
    k = np.arange(n // 2 + 1)
    cdtype = jnp.complex64 if dtype == jnp.float32 else jnp.complex128
    return jnp.asarray(np.exp(sign * 0.5j * np.pi * k / n), dtype=cdtype)


def dct2(x: jnp.ndarray, axis: int) -> jnp.ndarray:
    """Unnormalised DCT-II along ``axis``: X_k = 2 sum_n x_n cos(pi k (2n+1) / (2N)).

    Makhoul: v = (x_0, x_2, ..., x_3, x_1), V = FFT(v), X_k = 2 Re(W^k V_k) with
    W = exp(-i pi / (2N)); the upper half follows from V's Hermitian symmetry as
    X_{N-m} = -2 Im(W^m V_m), so a real FFT of length N suffices.

    Args:
      x: real array whose ``axis`` has even length N.
      axis: axis to transform.

    Returns:
      Real array of the same shape.
    """
    y = _move(x, axis)
    n = y.shape[-1]
    v = jnp.concatenate([y[..., ::2], y[..., 1::2][..., ::-1]], axis=-1)
    spec = jnp.fft.rfft(v, axis=-1)
    z = spec * _twiddle(n, -1.0, x.dtype).reshape((1,) * (y.ndim - 1) + (-1,))
    out = jnp.concatenate([2.0 * jnp.real(z), -2.0 * jnp.imag(z[..., 1:(n + 1) // 2][..., ::-1])],
                          axis=-1)
    return jnp.moveaxis(out.astype(x.dtype), -1, axis)


def idct2(coef: jnp.ndarray, axis: int) -> jnp.ndarray:
    """Exact inverse of :func:`dct2` along ``axis`` (even length).

    V_k = W^-k (X_k - i X_{N-k}) / 2 for k <= N/2, v = IRFFT(V), then undo the reordering.
    """
    y = _move(coef, axis)
    n = y.shape[-1]
    upper = jnp.concatenate([jnp.zeros_like(y[..., :1]), y[..., : n // 2 - 1 : -1]], axis=-1)
    tw = _twiddle(n, 1.0, coef.dtype).reshape((1,) * (y.ndim - 1) + (-1,))
    spec = 0.5 * tw * (y[..., : n // 2 + 1] - 1j * upper)
    v = jnp.fft.irfft(spec, n=n, axis=-1)
    x = jnp.stack([v[..., : n // 2], v[..., n // 2 :][..., ::-1]], axis=-1).reshape(y.shape)
    return jnp.moveaxis(x.astype(coef.dtype), -1, axis)


def neumann_eigenvalues(n: int, h: float) -> np.ndarray:
    """Eigenvalues of the 1-D cell-centred Neumann Laplacian, -(4/h^2) sin^2(pi k/(2n))."""
    k = np.arange(n)
    return -(4.0 / h**2) * np.sin(0.5 * np.pi * k / n) ** 2


NEUMANN_METHODS = ("auto", "sweep", "dct")


def _resolve(method: str, methods: tuple[str, ...], accelerated: str) -> str:
    """``method`` checked against ``methods``; ``"auto"`` is the sweep on a CPU and
    ``accelerated`` elsewhere.

    Raises:
      ValueError: an unknown ``method``.
    """
    if method not in methods:
        raise ValueError(f"method must be one of {methods}, not {method!r}")
    if method == "auto":
        return "sweep" if jax.default_backend() == "cpu" else accelerated
    return method


def make_neumann_solver(shape: tuple[int, int], step: tuple[float, float],
                        dtype=jnp.float32, method: str = "auto"
                        ) -> Callable[[jnp.ndarray], jnp.ndarray]:
    """Returns ``solve(rhs) -> phi`` for lap(phi) = rhs, d(phi)/dn = 0, mean(phi) = 0.

    ``method="dct"`` diagonalises both axes by the DCT-II (four real FFT passes with their
    reorderings); ``"sweep"`` takes the DCT along y alone and solves the tridiagonal
    problem of each y-mode along x by the Thomas algorithm, as :func:`make_separable_solver`
    does on a stretched mesh. ``"auto"`` picks the sweep on a CPU, where it took 0.76 ms
    against 1.24 for the two-axis DCT on the 600 x 400 mesh of ``CylinderConfig()`` (a
    one-off timing on the 2-core machine of README "Performance"), and the DCT on an
    accelerator, where the 2 nx sequential steps of a sweep would each launch kernels.

    Args:
      shape: cells (nx, ny); ny even (and nx too for ``"dct"``).
      step: cell sizes (hx, hy).
      dtype: floating dtype of rhs.
      method: one of :data:`NEUMANN_METHODS`.

    The right-hand side must have zero sum (the compatibility condition); its mean is
    removed, which projects out round-off.

    Raises:
      ValueError: an unknown ``method``.
    """
    method = _resolve(method, NEUMANN_METHODS, "dct")
    nx, ny = shape
    ly = neumann_eigenvalues(ny, step[1])
    if method == "sweep":
        dx = np.full(nx, float(step[0]))
        tx = _neumann_t(dx, dx)
        return _sweep_solver(tx, dx, _eigen_factor(tx, dx), ly, 0,
                             lambda r: dct2(r, 1), lambda c: idct2(c, 1), dtype)
    lam = neumann_eigenvalues(nx, step[0])[:, None] + ly[None, :]
    lam[0, 0] = 1.0
    inv = 1.0 / lam
    inv[0, 0] = 0.0
    inv = jnp.asarray(inv, dtype=dtype)

    def solve(rhs: jnp.ndarray) -> jnp.ndarray:
        coef = dct2(dct2(rhs, 0), 1) * inv
        return idct2(idct2(coef, 1), 0)

    return solve


def _neumann_t(widths: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """Symmetric part T [n, n] of the 1-D cell-centred Neumann Laplacian L = W^-1 T."""
    n = len(widths)
    inv_s = 1.0 / np.asarray(spacing, np.float64)[: n - 1]
    t = np.zeros((n, n))
    idx = np.arange(n - 1)
    t[idx, idx + 1] = t[idx + 1, idx] = inv_s
    t[idx, idx] -= inv_s
    t[idx + 1, idx + 1] -= inv_s
    return t


def _eigen_factor(t: np.ndarray, widths: np.ndarray):
    """(lam ascending, V, V^-1) of L = W^-1 T for symmetric T and cell widths W (float64)."""
    w = np.asarray(widths, np.float64)
    r = 1.0 / np.sqrt(w)
    lam, q = np.linalg.eigh(r[:, None] * t * r[None, :])
    return lam, r[:, None] * q, q.T * np.sqrt(w)[None, :]


def neumann_factor(widths: np.ndarray, spacing: np.ndarray):
    """Eigen-factors of the 1-D cell-centred Neumann Laplacian on a non-uniform axis.

    (L phi)_i = [(phi_{i+1} - phi_i) / s_i - (phi_i - phi_{i-1}) / s_{i-1}] / w_i with no
    flux through either end (w: cell widths [n], s: centre-to-centre distances, the
    first n - 1 entries used). L = W^-1 T with T symmetric, so M = W^-1/2 T W^-1/2 =
    Q diag(lam) Q^T and L = V diag(lam) V^-1 with V = W^-1/2 Q, V^-1 = Q^T W^1/2.

    Returns:
      (lam [n] ascending, the last the null mode ~0; V [n, n]; V^-1 [n, n]) in float64.
    """
    return _eigen_factor(_neumann_t(widths, spacing), widths)


def thomas_factors(t: np.ndarray, widths: np.ndarray, lam: np.ndarray):
    """LU factors of the tridiagonal systems (T + lam_k W) c = b, one per shift lam_k.

    T [n, n] is the symmetric tridiagonal part of a 1-D Neumann Laplacian and W its cell
    widths; for lam_k < 0 each matrix is strictly diagonally dominant, so elimination
    without pivoting is stable (the Thomas algorithm). Forward: y_i = b_i - m_i y_{i-1};
    back: c_i = y_i / p_i - (e_i / p_i) c_{i+1}, with pivots p and super-diagonal e.

    Returns:
      (m, 1/p, e/p), each [n, K] in float64.
    """
    w = np.asarray(widths, np.float64)
    d = np.diag(t)[:, None] + np.asarray(lam, np.float64)[None, :] * w[:, None]
    e = np.diag(t, 1)
    m, piv = np.zeros_like(d), d.copy()
    for i in range(1, len(w)):
        m[i] = e[i - 1] / piv[i - 1]
        piv[i] = d[i] - m[i] * e[i - 1]
    upper = np.zeros_like(d)
    upper[:-1] = e[:, None] / piv[:-1]
    return m, 1.0 / piv, upper


SEPARABLE_METHODS = ("auto", "sweep", "dense")


def make_separable_solver(dx: np.ndarray, dxu: np.ndarray, dy: np.ndarray, dyv: np.ndarray,
                          dtype=jnp.float32, method: str = "auto"
                          ) -> Callable[[jnp.ndarray], jnp.ndarray]:
    """Returns ``solve(rhs) -> phi`` for the finite-volume Neumann Laplacian of a
    tensor-product mesh (cell widths ``dx`` [nx], ``dy`` [ny]; centre distances ``dxu``,
    ``dyv``), exactly (to round-off).

    Along y the operator is diagonalised, L_y = V_y diag(lam) V_y^-1, so that the y-modes
    r = rhs V_y^-T [nx, ny] leave one tridiagonal problem along x per mode k,
    (L_x + lam_k) c_k = r_k, solved by the Thomas algorithm with factors computed once
    (:func:`thomas_factors`); then phi = c V_y^T. That is two dense [nx, ny] x [ny, ny]
    products and one O(nx ny) sweep per solve, where diagonalising x as well (Lynch, Rice
    & Thomas 1964) adds two [nx, nx] x [nx, ny] products: 2.5 times the work on the
    default mesh (394 x 258). The sweep is ``method="sweep"``, what ``"auto"`` picks on a
    CPU; ``"dense"`` diagonalises both axes, what ``"auto"`` picks on an accelerator, where
    2 nx sequential steps of a sweep would each cost a kernel launch and dense products
    are nearly free.

    The y null mode (constant in y) leaves a singular Neumann problem along x; it is
    solved by the eigen-factors of L_x with the constant dropped, which also removes the
    part of ``rhs`` that breaks the compatibility condition sum(rhs dx dy) = 0.

    Raises:
      ValueError: an unknown ``method``.
    """
    method = _resolve(method, SEPARABLE_METHODS, "dense")
    tx = _neumann_t(dx, dxu)
    x_factor, (ly, vy, iy) = _eigen_factor(tx, dx), neumann_factor(dy, dyv)
    if method == "dense":
        return _dense_solver(x_factor, (ly, vy, iy), dtype)
    vy, iy = jnp.asarray(vy, dtype), jnp.asarray(iy, dtype)
    return _sweep_solver(tx, dx, x_factor, ly, len(ly) - 1,
                         lambda r: jnp.matmul(r, iy.T, precision=_HI),
                         lambda c: jnp.matmul(c, vy.T, precision=_HI), dtype)


def _inverse_but_null(lam: np.ndarray) -> np.ndarray:
    """1 / lam elementwise, with the last entry (the constant null mode, ~0) dropped to 0."""
    lam = np.array(lam, np.float64)
    lam.reshape(-1)[-1] = 1.0
    inv = 1.0 / lam
    inv.reshape(-1)[-1] = 0.0
    return inv


_HI = jax.lax.Precision.HIGHEST


def _dense_solver(x_factor, y_factor, dtype) -> Callable:
    """Fast diagonalisation of both axes:
    phi = V_x [(V_x^-1 rhs V_y^-T) / (lam_x + lam_y)] V_y^T."""
    (lx, vx, ix), (ly, vy, iy) = x_factor, y_factor
    inv = _inverse_but_null(lx[:, None] + ly[None, :])
    vx, ix, vy, iy, inv = (jnp.asarray(a, dtype) for a in (vx, ix, vy, iy, inv))

    def solve(rhs: jnp.ndarray) -> jnp.ndarray:
        coef = jnp.matmul(jnp.matmul(ix, rhs, precision=_HI), iy.T, precision=_HI) * inv
        return jnp.matmul(jnp.matmul(vx, coef, precision=_HI), vy.T, precision=_HI)

    return solve


def _sweep_solver(tx, dx, x_factor, ly, null: int, to_modes: Callable,
                  from_modes: Callable, dtype) -> Callable:
    """y-modes, then one Thomas sweep along x per mode; the y null mode by the x
    eigen-factors with the constant dropped.

    Args:
      tx, dx: the symmetric part and cell widths of L_x (:func:`_neumann_t`).
      x_factor: L_x's eigen-factors (:func:`_eigen_factor`).
      ly: [ny] L_y's eigenvalues in the order of the modes; ``null`` the constant's.
      to_modes, from_modes: [nx, ny] -> [nx, ny], the y transform and its inverse (a
        product with V_y^-T and V_y^T, or the DCT-II pair on a uniform axis).
    """
    lx, vx, ix = x_factor
    shifted = np.array(ly, np.float64)
    shifted[null] = -1.0  # any regular shift: that column is replaced below
    as_j = lambda a: jnp.asarray(a, dtype)
    mult, inv_piv, upper = map(as_j, thomas_factors(tx, dx, shifted))
    width = as_j(dx)[:, None]
    vx, ix, inv_x = map(as_j, (vx, ix, _inverse_but_null(lx)))

    def forward(prev, row):
        b, m = row
        y = b - m * prev
        return y, y

    def backward(nxt, row):
        y, u = row
        c = y - u * nxt
        return c, c

    def solve(rhs: jnp.ndarray) -> jnp.ndarray:
        modes = to_modes(rhs)
        zero = jnp.zeros_like(modes[0])
        _, y = jax.lax.scan(forward, zero, (modes * width, mult))
        _, c = jax.lax.scan(backward, zero, (y * inv_piv, upper), reverse=True)
        flat = jnp.matmul(vx, inv_x * jnp.matmul(ix, modes[:, null], precision=_HI),
                          precision=_HI)
        return from_modes(c.at[:, null].set(flat))

    return solve


def make_capacitance_solver(solve: Callable, full_op: Callable, op: Callable,
                            rows: np.ndarray, volume: np.ndarray,
                            chunk: int = 256) -> Callable:
    """Returns ``solve_op(b) -> x`` with op(x) = b for an operator that differs from the
    Neumann Laplacian L = ``full_op`` (whose solve is ``solve``) only on the cells
    ``rows``: the capacitance-matrix form of the Woodbury identity (Proskurowski &
    Widlund, Math. Comp. 30, 1976), so that an embedded boundary costs two fast solves
    and one small dense product.

    With C x = (op(x) - L x) on ``rows`` [S], op(x) = b reads L x = b - E y, y = C x
    (E putting S values on their cells). L is singular (constants) and ``solve`` is
    exact on right-hand sides of zero volume-weighted sum, so x = P (b - E y) + alpha
    with P = ``solve``, and y and alpha solve the (S + 1)-square system
    (I + C P E) y - alpha C 1 = C P b, volume_S . y = volume . b, made and inverted once
    with S fast solves.

    Args:
      solve: the fast solve of L, exact where the volume-weighted sum is zero.
      full_op, op: [nx, ny] -> [nx, ny] linear maps L and the modified operator, which
        must be regular.
      rows: [S] flat indices of the cells where they differ.
      volume: [nx, ny] cell volumes (the weights of L's compatibility condition).
    """
    shape = volume.shape
    idx = jnp.asarray(rows)
    vol_s = jnp.asarray(volume.reshape(-1)[rows], jnp.float32)
    vol = jnp.asarray(volume, jnp.float32)
    zero = jnp.zeros(shape, jnp.float32)
    place = lambda y: zero.reshape(-1).at[idx].set(y).reshape(shape)
    cap = lambda x: (op(x) - full_op(x)).reshape(-1)[idx]
    column = jax.jit(jax.vmap(lambda j: cap(solve(zero.reshape(-1).at[j].set(1.0)
                                                        .reshape(shape)))))
    cols = np.concatenate([np.asarray(column(idx[i:i + chunk]), np.float64)
                           for i in range(0, len(rows), chunk)])
    n = len(rows)
    k = np.zeros((n + 1, n + 1))
    k[:n, :n] = np.eye(n) + cols.T  # column j: C P e_j
    k[:n, n] = -np.asarray(cap(jnp.ones(shape, jnp.float32)), np.float64)
    k[n, :n] = np.asarray(vol_s, np.float64)
    k_inv = jnp.asarray(np.linalg.inv(k), jnp.float32)

    def solve_op(b: jnp.ndarray) -> jnp.ndarray:
        ya = jnp.matmul(k_inv, jnp.concatenate([cap(solve(b)), jnp.sum(vol * b)[None]]),
                        precision=_HI)
        return solve(b - place(ya[:-1])) + ya[-1]

    return solve_op
