"""Moment fitting of one cell's weights: the orthonormal bases and the least-distance solvers.

Pure array code for :func:`mpic_fenicsx.quadrature.weights.moment_weights` (which
groups the cells, calls the compiled kernels of
:mod:`~mpic_fenicsx.quadrature.weight_kernels` and falls back to Voronoi weights):
the orthonormal basis of ``P_k`` on a reference cell, and the NumPy/SciPy solvers of
``min ||w - w0|| s.t. V w = b, w >= 0`` that the C kernel reproduces (the reference the
tests compare it with, and the path beyond the kernel's fixed sizes).

Nothing here communicates.
"""

from __future__ import annotations

import itertools

import basix
import numpy as np
from scipy.optimize import nnls

__all__ = ["moment_basis", "moment_basis_rows"]

_SIMPLICES = (basix.CellType.interval, basix.CellType.triangle, basix.CellType.tetrahedron)
# Batched active-set rounds before the per-cell least-distance solve.
_ACTIVE_SET_ITERATIONS = 12


def _legendre01(k: int, t: np.ndarray) -> np.ndarray:
    """Orthonormal Legendre polynomials on [0, 1], degrees 0..k, shape (k+1, n)."""
    P = np.polynomial.legendre.legvander(2.0 * t - 1.0, k).T
    return P * np.sqrt(2.0 * np.arange(k + 1) + 1.0)[:, None]


def moment_basis(cell_type: basix.CellType, k: int, X: np.ndarray) -> np.ndarray:
    """An orthonormal basis of ``P_k`` (total degree) on the reference cell at points X.

    Simplices: basix's orthonormal (Dubiner) set; quadrilaterals/hexahedra: products
    of orthonormal Legendre polynomials with total degree <= k.

    Returns:
        Array of shape (dim P_k, len(X)).
    """
    X = np.asarray(X, dtype=np.float64)
    if cell_type in _SIMPLICES:
        return basix.tabulate_polynomials(basix.PolynomialType.legendre, cell_type, k, X)
    tdim = X.shape[1]
    L = [_legendre01(k, X[:, i]) for i in range(tdim)]
    rows = []
    for deg in range(k + 1):
        for a in itertools.product(range(deg + 1), repeat=tdim):
            if sum(a) == deg:
                r = L[0][a[0]].copy()
                for i in range(1, tdim):
                    r *= L[i][a[i]]
                rows.append(r)
    return np.array(rows)


# ------------------------------------------------- the basis at many points, compiled
_MAX_COMPILED_DEGREE = 4
_rows: dict = {}


def _exponents(tdim: int, k: int) -> np.ndarray:
    """Exponents of the monomials of total degree <= k, shape (m, 3) (unused directions 0)."""
    ex = [
        a
        for deg in range(k + 1)
        for a in itertools.product(range(deg + 1), repeat=tdim)
        if sum(a) == deg
    ]
    out = np.zeros((len(ex), 3), dtype=np.intc)
    out[:, :tdim] = ex
    return out


def _monomial_coefficients(cell_type: basix.CellType, k: int):
    """Monomial form of the moment basis, or None.

    Returns (exponents, C, centroid) with ``moment_basis = C @ monomials(X - centroid)``,
    fitted and checked at other points.
    """
    key = (cell_type, k)
    if key not in _rows:
        hit = None
        tdim = len(basix.topology(cell_type)) - 1
        if 0 <= k <= _MAX_COMPILED_DEGREE:
            expo = _exponents(tdim, k)
            m = len(expo)
            pts, _ = basix.make_quadrature(cell_type, 2 * k + 2)
            rng = np.random.default_rng(5)
            test = basix.geometry(cell_type).min(axis=0) + rng.random((4 * m, tdim)) * np.ptp(
                basix.geometry(cell_type), axis=0
            )

            c0 = np.zeros(3)
            c0[:tdim] = basix.geometry(cell_type).mean(axis=0)

            def mono(X):
                return np.prod(
                    (np.asarray(X) - c0[:tdim])[:, None, :] ** expo[None, :, :tdim], axis=2
                )

            if len(pts) >= m:
                B = moment_basis(cell_type, k, pts).T  # (npts, m)
                CT, *_ = np.linalg.lstsq(mono(pts), B, rcond=None)
                want = moment_basis(cell_type, k, test).T
                err = float(np.abs(mono(test) @ CT - want).max())
                if err <= 1e-12 * max(1.0, float(np.abs(want).max())) and m <= 128:
                    hit = (expo, np.ascontiguousarray(CT.T), c0)
        _rows[key] = hit
    return _rows[key]


def _rows_source(
    name: str, tdim: int, k: int, expo: np.ndarray, C: np.ndarray, c0: np.ndarray
) -> tuple[str, str]:
    """Straight-line C of the basis from its monomials about c0 (zero coefficients dropped)."""
    cdef = f"void {name}(int64_t n, const double* X, double* out);"
    m = len(expo)
    lines = ["#include <stdint.h>", cdef[:-1], "{", "  for (int64_t p = 0; p < n; ++p)", "  {"]
    for d in range(tdim):
        lines.append(f"    const double p{d}_0 = 1.0;")
        lines.append(f"    const double p{d}_1 = X[p * {tdim} + {d}] - {float(c0[d])!r};")
        for e in range(2, k + 1):
            lines.append(f"    const double p{d}_{e} = p{d}_{e - 1} * p{d}_1;")
    for j, ex in enumerate(expo):
        factors = [f"p{d}_{int(ex[d])}" for d in range(tdim)]
        lines.append(f"    const double q{j} = {' * '.join(factors)};")
    lines.append(f"    double* o = out + p * {m};")
    for i in range(m):
        terms = [f"{float(C[i, j])!r} * q{j}" for j in range(m) if C[i, j] != 0.0]
        lines.append(f"    o[{i}] = {' + '.join(terms) if terms else '0.0'};")
    lines += ["  }", "}"]
    return "\n".join(lines) + "\n", cdef


_compiled_rows: dict = {}


def moment_basis_rows(cell_type: basix.CellType, k: int, X: np.ndarray) -> np.ndarray:
    """``moment_basis(cell_type, k, X).T`` as a C-contiguous (len(X), dim P_k) array.

    At many points the basis is evaluated in one compiled loop, from its coefficients
    in the monomials about the cell's centroid (fitted at quadrature points and checked
    at others to 1e-12), as straight-line C per (cell, k); the values equal basix's to
    round-off.
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    hit = _monomial_coefficients(cell_type, k) if len(X) >= 256 else None
    if hit is None:
        return np.ascontiguousarray(moment_basis(cell_type, k, X).T)
    fn = _compiled_rows.get((cell_type, k))
    if fn is None:
        from mpic_fenicsx.quadrature.jit import compile_module

        expo, C, c0 = hit
        name = f"mpic_moment_rows_{cell_type.name}_{int(k)}"
        source, cdef = _rows_source(name, X.shape[1], int(k), expo, C, c0)
        module = compile_module(None, source, cdef)
        fn = (module.ffi, getattr(module.lib, name), len(expo))
        _compiled_rows[(cell_type, k)] = fn
    ffi, f, m = fn
    out = np.empty((len(X), m))
    f(len(X), ffi.cast("double*", X.ctypes.data), ffi.cast("double*", out.ctypes.data))
    return out


def _ok(V: np.ndarray, w: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
    """Batched acceptance: w >= 0 and relative moment residual <= tol."""
    res = np.linalg.norm(np.einsum("cmp,cp->cm", V, w) - b, axis=-1)
    return np.all(w >= 0.0, axis=-1) & (res <= tol * np.linalg.norm(b, axis=-1))


def _ldp_cell(V: np.ndarray, b: np.ndarray, w0: np.ndarray, tol: float) -> np.ndarray | None:
    """Min ||w - w0|| s.t. V w = b, w >= 0 for one cell (scaled to O(1) data), or None.

    The equality is eliminated with the SVD of V (w = w0 + d_p + N z, N an orthonormal
    null-space basis, d_p in the row space), leaving the least-distance problem
    min ||z|| s.t. N z >= -(w0 + d_p), solved by Lawson & Hanson's reduction to NNLS
    (Solving Least Squares Problems, ch. 23). The result is polished on its support.
    """
    _, c = V.shape
    U, s, Vt = np.linalg.svd(V, full_matrices=True)
    r = int(np.sum(s > s[0] * 1e-12)) if len(s) and s[0] > 0 else 0
    if r == 0:
        return None
    rhs = b - V @ w0
    dp = Vt[:r].T @ ((U[:, :r].T @ rhs) / s[:r])
    wp = w0 + dp
    if np.linalg.norm(V @ wp - b) > tol * np.linalg.norm(b):
        return None  # V w = b has no solution at all
    if r == c:
        w = wp
    else:
        N = Vt[r:].T  # (c, c - r)
        h = -wp
        E = np.vstack([N.T, h[None, :]])
        f = np.zeros(c - r + 1)
        f[-1] = 1.0
        try:
            u, _ = nnls(E, f, maxiter=50 * c)
        except RuntimeError:
            return None
        rr = E @ u - f
        if abs(rr[-1]) < 1e-14:
            return None  # the constraints N z >= h are incompatible
        z = -rr[:-1] / rr[-1]
        w = wp + N @ z
    w = np.maximum(w, 0.0)
    sup = w > 0
    if sup.any():
        delta = np.linalg.lstsq(V[:, sup], b - V @ w, rcond=None)[0]
        wpol = w.copy()
        wpol[sup] += delta
        if np.all(wpol >= 0.0):
            w = wpol
    if np.all(w >= 0) and np.linalg.norm(V @ w - b) <= tol * np.linalg.norm(b):
        return w
    return None


def _solve_batched(A: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Batched solve of A x = r; singular systems give NaN rows instead of an error."""
    try:
        return np.linalg.solve(A, r[..., None])[..., 0]
    except np.linalg.LinAlgError:
        x = np.full_like(r, np.nan)
        for i in range(len(A)):
            try:
                x[i] = np.linalg.solve(A[i], r[i])
            except np.linalg.LinAlgError:
                pass
        return x


def _active_set_batched(
    V: np.ndarray, b: np.ndarray, w0: np.ndarray, tol: float, maxit: int = _ACTIVE_SET_ITERATIONS
) -> tuple[np.ndarray, np.ndarray]:
    """Batched active-set iterations for min ||w - w0|| s.t. V w = b, w >= 0.

    For a free set F (weights outside F are 0) the equality-constrained minimiser is
    ``w_F = w0_F + V_F^T λ``, ``(V_F V_F^T) λ = b - V_F w0_F``. A cell is accepted
    when that w is non-negative, reproduces the moments, and the bound multipliers
    ``μ_i = -(w0_i + (V^T λ)_i)`` of the fixed weights are non-negative: then it
    satisfies the KKT conditions of the strictly convex problem, i.e. it *is* the
    unique minimiser. Otherwise negative weights are fixed at 0 (or, when there are
    none, weights with negative multipliers are freed) and the cell is iterated.
    The first iteration (F = all) is the plain minimum-norm correction.

    Returns:
        (weights (nc, c), accepted (nc,) bool).
    """
    nc, m, c = V.shape
    w = np.zeros_like(w0)
    good = np.zeros(nc, dtype=bool)
    F = np.ones((nc, c), dtype=bool)
    todo = np.arange(nc)
    eps = 1e-13 / c
    for _ in range(maxit):
        if len(todo) == 0:
            break
        Vt, Ft, bt, w0t = V[todo], F[todo], b[todo], w0[todo]
        Vm = Vt * Ft[:, None, :]
        w0m = w0t * Ft
        lam = _solve_batched(Vm @ np.swapaxes(Vm, 1, 2), bt - np.einsum("cmp,cp->cm", Vm, w0m))
        wt = w0m + np.einsum("cmp,cm->cp", Vm, lam)
        with np.errstate(invalid="ignore"):
            mu = np.where(Ft, 0.0, -(w0t + np.einsum("cmp,cm->cp", Vt, lam)))
            neg_w = Ft & (wt < 0.0)
            neg_mu = mu < -eps
            finite = np.isfinite(wt).all(axis=1)
            ok = finite & ~neg_w.any(axis=1) & ~neg_mu.any(axis=1)
            ok[ok] = _ok(Vt[ok], np.maximum(wt[ok], 0.0), bt[ok], tol)
        w[todo[ok]] = np.maximum(wt[ok], 0.0)
        good[todo[ok]] = True
        # Next free sets: drop negative weights; if none, free negative multipliers.
        prim = neg_w.any(axis=1)
        Fn = np.where(prim[:, None], Ft & ~neg_w, Ft | neg_mu)
        F[todo] = Fn
        keep = ~ok & finite & (Fn.sum(axis=1) >= m)
        todo = todo[keep]
    return w, good
