"""Pressure Poisson solves with homogeneous Neumann conditions on tensor-product meshes.

On a uniform mesh, jax-cfd's pressure solvers either assume periodic axes (FFT) or fall
back to dense eigendecompositions on every axis when any axis is non-periodic, which
costs ~10x more at our sizes. The cell-centred 5-point Neumann Laplacian is diagonalised
exactly by the DCT-II on each axis, and ``jax.scipy.fft.dct`` is slow on CPU, so the DCT-II and its
exact inverse are written here on top of a complex FFT with Makhoul's reordering
(J. Makhoul, IEEE Trans. ASSP 28, 1980).

On a stretched mesh the finite-volume Laplacian is still separable, L = L_x (+) L_y, and
each 1-D factor is similar to a symmetric matrix, so fast diagonalisation (Lynch, Rice &
Thomas, Numer. Math. 6, 1964) solves it exactly with one small eigendecomposition per axis
computed once and two dense matrix products per axis per solve
(:func:`make_separable_solver`); on a mirror-symmetric axis the even and odd halves are
solved apart, with half-size products (:func:`folded_factors`).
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


def make_neumann_solver(shape: tuple[int, int], step: tuple[float, float],
                        dtype=jnp.float32) -> Callable[[jnp.ndarray], jnp.ndarray]:
    """Returns ``solve(rhs) -> phi`` for lap(phi) = rhs, d(phi)/dn = 0, mean(phi) = 0.

    Args:
      shape: cells (nx, ny).
      step: cell sizes (hx, hy).
      dtype: floating dtype of rhs.

    The right-hand side must have zero sum (the compatibility condition); its mean is
    removed, which projects out round-off.
    """
    lam = (neumann_eigenvalues(shape[0], step[0])[:, None]
           + neumann_eigenvalues(shape[1], step[1])[None, :])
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


def folded_factors(widths: np.ndarray, spacing: np.ndarray):
    """Eigen-factors of the even and odd halves of a mirror-symmetric Neumann axis.

    When the widths read the same backwards (n even), L commutes with the reversal, so a
    field splits into an even part and an odd part that L keeps apart. On the first half
    (i < n/2) the even part sees the mirror image of its last cell as its neighbour
    across the middle, phi_{n/2} = phi_{n/2-1} (no flux), the odd part its negative,
    phi_{n/2} = -phi_{n/2-1}; each is an [n/2, n/2] problem, which halves the cost of the
    dense transforms along this axis.

    Returns:
      ((lam, V, V^-1) of the even half, the last its null mode; the same of the odd half,
      which has none), each on the first n/2 cells, in float64.
    """
    h = len(widths) // 2
    t = _neumann_t(widths, spacing)
    link = t[h - 1, h]
    even, odd = t[:h, :h].copy(), t[:h, :h].copy()
    even[h - 1, h - 1] += link
    odd[h - 1, h - 1] -= link
    return _eigen_factor(even, widths[:h]), _eigen_factor(odd, widths[:h])


def is_mirror_symmetric(widths: np.ndarray, spacing: np.ndarray, rtol: float = 1e-9) -> bool:
    """Whether an axis has an even number of cells and its cell widths [n] and centre
    distances (the first n - 1 entries of ``spacing``) read the same backwards."""
    w = np.asarray(widths, np.float64)
    s = np.asarray(spacing, np.float64)[: len(w) - 1]
    same = lambda a: bool(np.allclose(a, a[::-1], rtol=rtol, atol=0.0))
    return len(w) % 2 == 0 and same(w) and same(s)


def make_separable_solver(dx: np.ndarray, dxu: np.ndarray, dy: np.ndarray, dyv: np.ndarray,
                          dtype=jnp.float32, fold: bool = True
                          ) -> Callable[[jnp.ndarray], jnp.ndarray]:
    """Returns ``solve(rhs) -> phi`` for the finite-volume Neumann Laplacian of a
    tensor-product mesh (cell widths ``dx`` [nx], ``dy`` [ny]; centre distances ``dxu``,
    ``dyv``), by fast diagonalisation: phi = V_x [(V_x^-1 rhs V_y^-T) / (lam_x + lam_y)] V_y^T.

    With ``fold`` and a mirror-symmetric y axis (the freestream meshes, centred on the
    cylinder) the y transforms act on the even and odd halves apart
    (:func:`folded_factors`): the same solution, with the y products on [nx, ny/2] blocks,
    a quarter of the work of each. The null mode (constant phi) is dropped, which also
    removes the part of ``rhs`` that breaks the compatibility condition
    sum(rhs dx dy) = 0 (round-off).
    """
    lx, vx, ix = neumann_factor(dx, dxu)
    as_j = lambda a: jnp.asarray(a, dtype)
    hi = jax.lax.Precision.HIGHEST
    vx, ix = as_j(vx), as_j(ix)

    def inverse(ly: np.ndarray, null: bool) -> jnp.ndarray:
        lam = lx[:, None] + ly[None, :]
        if null:
            lam[-1, -1] = 1.0
        inv = 1.0 / lam
        if null:
            inv[-1, -1] = 0.0
        return as_j(inv)

    def diagonal_solve(rhs, vy, iy, inv):
        coef = jnp.matmul(jnp.matmul(ix, rhs, precision=hi), iy.T, precision=hi) * inv
        return jnp.matmul(jnp.matmul(vx, coef, precision=hi), vy.T, precision=hi)

    if not (fold and is_mirror_symmetric(dy, dyv)):
        ly, vy, iy = neumann_factor(dy, dyv)
        inv, vy, iy = inverse(ly, True), as_j(vy), as_j(iy)
        return lambda rhs: diagonal_solve(rhs, vy, iy, inv)

    (le, ve, ie), (lo, vo, io) = folded_factors(dy, dyv)
    inv_e, inv_o = inverse(le, True), inverse(lo, False)
    # The halves' forward factors carry the 1/2 of (top +- mirrored) / 2.
    ve, vo, ie, io = as_j(ve), as_j(vo), as_j(0.5 * ie), as_j(0.5 * io)
    half = len(dy) // 2

    def solve(rhs: jnp.ndarray) -> jnp.ndarray:
        cx = jnp.matmul(ix, rhs, precision=hi)
        top, mirrored = cx[:, :half], cx[:, half:][:, ::-1]
        even = jnp.matmul(jnp.matmul(top + mirrored, ie.T, precision=hi) * inv_e, ve.T,
                          precision=hi)
        odd = jnp.matmul(jnp.matmul(top - mirrored, io.T, precision=hi) * inv_o, vo.T,
                         precision=hi)
        return jnp.matmul(vx, jnp.concatenate([even + odd, (even - odd)[:, ::-1]], axis=1),
                          precision=hi)

    return solve
