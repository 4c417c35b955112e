"""Compiled per-particle loops of the swarm.

The walk on affine simplices, and the value of a blocked Function from per-particle basis
values.

* :func:`affine_walk` - for every point, starting at its guess cell: pull back
  (``X = K (x - x0)``), accept the cell if ``X`` is inside the reference simplex by the
  locator's rule (``X_j >= -tol`` and ``sum X_j <= 1 + tol``, the same float operations
  as :func:`mpic_fenicsx.swarm.locate._inside`), otherwise step to the neighbour across
  the facet the point violates most, at most ``max_hops`` times. Points that reach
  the boundary of the rank's cells or run out of hops are returned with cell -1, for
  the locator's slower fallbacks.
* :func:`cell_id_order` - the (cell, id) sort of the particles and their cell offsets,
  a counting sort (the particle arrays are kept in this order).
* :func:`contract` - ``out[p, b] = sum_i phi[p, i] u[dofmap[cell_p, i] * bs + b]``:
  a Lagrange-type Function at points from their basis values, with no (n, ndofs, bs)
  temporary.

Compiled once with the project's cffi JIT (:mod:`mpic_fenicsx.quadrature.jit`) and
cached on disk. Not collective.

Nothing here communicates: every kernel works on the local cells it is given.
"""

from __future__ import annotations

import numpy as np

__all__ = ["affine_push_forward", "affine_walk", "cell_id_order", "contract", "lagrange_values"]

_CDEF = """
void mpic_affine_walk(int64_t n, int gdim, int tdim, const double* x, const int32_t* guess,
                      const double* K, const double* x0, int nf, const double* fa, const double* fb,
                      const int32_t* fnbr, int max_hops, double tol, int32_t* cells, double* X);
void mpic_contract(int64_t n, int ndofs, int bs, const double* phi, const int32_t* cells,
                   const int32_t* dofmap, const double* u, double* out);
int mpic_cell_id_order(int64_t n, int64_t ncells, const int32_t* cells, const int64_t* ids,
                       int64_t* order,
                       int64_t* offsets);
void mpic_affine_push_forward(int64_t n, int gdim, int tdim, const int32_t* cells, const double* X,
                              const double* J, const double* x0, double* x);
"""

_SOURCE = r"""
#include <stdint.h>

static int inside(int tdim, const double* X, double tol)
{
  int ok = X[0] >= -tol;
  double s = X[0];
  for (int j = 1; j < tdim; ++j)
  {
    ok = ok && (X[j] >= -tol);
    s += X[j];
  }
  return ok && (s <= 1.0 + tol);
}

void mpic_affine_walk(int64_t n, int gdim, int tdim, const double* x, const int32_t* guess,
                      const double* K, const double* x0, int nf, const double* fa, const double* fb,
                      const int32_t* fnbr, int max_hops, double tol, int32_t* cells, double* X)
{
  for (int64_t p = 0; p < n; ++p)
  {
    int32_t c = guess[p];
    const double* xp = x + p * gdim;
    double* Xp = X + p * tdim;
    cells[p] = -1;
    for (int hop = 0; c >= 0 && hop <= max_hops; ++hop)
    {
      const double* Kc = K + (int64_t)c * tdim * gdim;
      const double* oc = x0 + (int64_t)c * gdim;
      for (int i = 0; i < tdim; ++i)
      {
        double s = 0.0;
        for (int j = 0; j < gdim; ++j)
          s += Kc[i * gdim + j] * (xp[j] - oc[j]);
        Xp[i] = s;
      }
      if (inside(tdim, Xp, tol))
      {
        cells[p] = c;
        break;
      }
      int best = 0;
      double vbest = -1e300;
      for (int f = 0; f < nf; ++f)
      {
        double v = -fb[f];
        for (int j = 0; j < tdim; ++j)
          v += Xp[j] * fa[f * tdim + j];
        if (v > vbest)
        {
          vbest = v;
          best = f;
        }
      }
      c = fnbr[(int64_t)c * nf + best];
    }
  }
}

void mpic_contract(int64_t n, int ndofs, int bs, const double* phi, const int32_t* cells,
                   const int32_t* dofmap, const double* u, double* out)
{
  for (int64_t p = 0; p < n; ++p)
  {
    const int32_t* dofs = dofmap + (int64_t)cells[p] * ndofs;
    const double* ph = phi + p * ndofs;
    for (int b = 0; b < bs; ++b)
    {
      double s = 0.0;
      for (int i = 0; i < ndofs; ++i)
        s += ph[i] * u[(int64_t)dofs[i] * bs + b];
      out[p * bs + b] = s;
    }
  }
}

int mpic_cell_id_order(int64_t n, int64_t ncells, const int32_t* cells, const int64_t* ids,
                       int64_t* order,
                       int64_t* offsets)
{
  for (int64_t c = 0; c <= ncells; ++c)
    offsets[c] = 0;
  for (int64_t p = 0; p < n; ++p)
  {
    const int32_t c = cells[p];
    if (c < 0 || c >= ncells)
      return -1;
    offsets[c + 1] += 1;
  }
  for (int64_t c = 0; c < ncells; ++c)
    offsets[c + 1] += offsets[c];
  /* stable counting sort by cell: offsets[c] serves as the cursor of cell c, and is
     shifted back to the start of the cell afterwards */
  for (int64_t p = 0; p < n; ++p)
  {
    const int32_t c = cells[p];
    order[offsets[c]++] = p;
  }
  for (int64_t c = ncells; c > 0; --c)
    offsets[c] = offsets[c - 1];
  offsets[0] = 0;
  /* by id inside each cell: insertion sort, nearly sorted after a relocation */
  for (int64_t c = 0; c < ncells; ++c)
  {
    for (int64_t i = offsets[c] + 1; i < offsets[c + 1]; ++i)
    {
      const int64_t q = order[i];
      const int64_t key = ids[q];
      int64_t j = i - 1;
      while (j >= offsets[c] && ids[order[j]] > key)
      {
        order[j + 1] = order[j];
        --j;
      }
      order[j + 1] = q;
    }
  }
  return 0;
}

void mpic_affine_push_forward(int64_t n, int gdim, int tdim, const int32_t* cells, const double* X,
                              const double* J, const double* x0, double* x)
{
  for (int64_t p = 0; p < n; ++p)
  {
    const int64_t c = cells[p];
    const double* Jc = J + c * gdim * tdim;
    const double* Xp = X + p * tdim;
    for (int i = 0; i < gdim; ++i)
    {
      double s = Jc[i * tdim] * Xp[0];
      for (int j = 1; j < tdim; ++j)
        s += Jc[i * tdim + j] * Xp[j];
      x[p * gdim + i] = s + x0[c * gdim + i];
    }
  }
}
"""


def _lib():
    from mpic_fenicsx.quadrature.jit import compile_module

    return compile_module(None, _SOURCE, _CDEF)  # cached per process after the first call


def _c(a: np.ndarray, dtype) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=dtype)


def affine_walk(x, guess, K, x0, facet_a, facet_b, facet_nbr, tol: float, max_hops: int = 8):
    """Walk every point from its guess cell to the affine simplex containing it.

    Args:
        x: Points, shape (n, gdim).
        guess: Start cell of each point (>= 0), shape (n,).
        K: Inverse Jacobians of the cells, shape (ncells, tdim, gdim).
        x0: First vertex of each cell, shape (ncells, gdim).
        facet_a: Normals ``a_f`` of the reference facet planes ``a_f . X <= b_f``.
        facet_b: Offsets ``b_f`` of those planes.
        facet_nbr: Neighbour cell across each local facet (-1: none), (ncells, nf).
        tol: Inside tolerance in reference coordinates.
        max_hops: Largest number of steps to neighbours.

    Returns:
        (cells, X): the cell found (-1 where the walk gave up) and the reference
        coordinates in it (in the last cell tried where it gave up).
    """
    lib = _lib()
    ffi = lib.ffi
    x = _c(x, np.float64)
    n, gdim = x.shape
    tdim = K.shape[1]
    guess = _c(guess, np.int32)
    K, x0 = _c(K, np.float64), _c(x0, np.float64)
    fa, fb, fn = _c(facet_a, np.float64), _c(facet_b, np.float64), _c(facet_nbr, np.int32)
    cells = np.empty(n, dtype=np.int32)
    X = np.empty((n, tdim), dtype=np.float64)
    d = lambda a: ffi.cast("double*", a.ctypes.data)  # noqa: E731
    i = lambda a: ffi.cast("int32_t*", a.ctypes.data)  # noqa: E731
    lib.lib.mpic_affine_walk(
        n,
        gdim,
        tdim,
        d(x),
        i(guess),
        d(K),
        d(x0),
        fn.shape[1],
        d(fa),
        d(fb),
        i(fn),
        int(max_hops),
        float(tol),
        i(cells),
        d(X),
    )
    return cells, X


def contract(phi, cells, dofmap, u, bs: int) -> np.ndarray:
    """Values ``sum_i phi[p, i] u[dofmap[cells[p], i], :]`` at every point, shape (n, bs).

    Args:
        phi: Basis values at the points, shape (n, ndofs).
        cells: Cell of each point, shape (n,).
        dofmap: Cell-to-dof map (block indices), shape (ncells, ndofs).
        u: Dof values (blocked, ``bs`` per block index), 1D.
        bs: Block size.
    """
    lib = _lib()
    ffi = lib.ffi
    phi, cells = _c(phi, np.float64), _c(cells, np.int32)
    dofmap, u = _c(dofmap, np.int32), _c(u, np.float64)
    n, ndofs = phi.shape
    out = np.empty((n, bs), dtype=np.float64)
    d = lambda a: ffi.cast("double*", a.ctypes.data)  # noqa: E731
    i = lambda a: ffi.cast("int32_t*", a.ctypes.data)  # noqa: E731
    lib.lib.mpic_contract(n, ndofs, int(bs), d(phi), i(cells), i(dofmap), d(u), d(out))
    return out


_lagrange_values: dict = {}


def lagrange_values(element, cells, X, dofmap, u, bs: int) -> np.ndarray:
    """A blocked Lagrange Function at reference points, its basis evaluated inline.

    ``out[p, b] = sum_i phi_i(X_p) u[dofmap[cells[p], i] * bs + b]`` with the closed-form
    basis of :func:`mpic_fenicsx.quadrature.tabulate.c_basis` (P1/P2 on simplices): one
    compiled pass over the points, no table of basis values.

    Args:
        element: The scalar basix.ufl element (``has_closed_form(element, 0)`` must hold).
        cells: Cell of each point, shape (n,).
        X: Reference coordinates, shape (n, tdim).
        dofmap: Cell-to-dof map (block indices), shape (ncells, ndofs).
        u: Dof values (blocked, ``bs`` per block index), 1D.
        bs: Block size.
    """
    from mpic_fenicsx.quadrature.jit import compile_module
    from mpic_fenicsx.quadrature.tabulate import c_basis

    key = (element.cell_type, int(element.degree), int(bs))
    hit = _lagrange_values.get(key)
    if hit is None:
        defs, exprs = c_basis(element.cell_type, int(element.degree), 0)
        nd = len(exprs[0])
        tdim = len(defs) - 1
        fname = f"mpic_lagrange_values_t{tdim}_p{int(element.degree)}_b{int(bs)}"
        cdef = (
            f"void {fname}(int64_t n, const int32_t* cells, const double* X, const int32_t* "
            "dofmap, "
            "const double* u, double* out);"
        )
        body = [
            "#include <stdint.h>",
            cdef[:-1],
            "{",
            "  for (int64_t p = 0; p < n; ++p)",
            "  {",
            f"    const double* Xp = X + p * {tdim};",
            *["    " + d for d in defs],
            f"    const int32_t* dofs = dofmap + (int64_t)cells[p] * {nd};",
            *[f"    const double f{i} = {e};" for i, e in enumerate(exprs[0])],
            f"    for (int b = 0; b < {int(bs)}; ++b)",
            "      out[p * "
            + str(int(bs))
            + " + b] = "
            + " + ".join(f"f{i} * u[(int64_t)dofs[{i}] * {int(bs)} + b]" for i in range(nd))
            + ";",
            "  }",
            "}",
        ]
        module = compile_module(None, "\n".join(body) + "\n", cdef)
        hit = (module.ffi, getattr(module.lib, fname), nd, tdim)
        _lagrange_values[key] = hit
    ffi, fn, nd, tdim = hit
    cells, X = _c(cells, np.int32), _c(X, np.float64)
    dofmap, u = _c(dofmap, np.int32), _c(u, np.float64)
    if dofmap.ndim != 2 or dofmap.shape[1] != nd or X.shape[1:] != (tdim,) or len(X) != len(cells):
        raise ValueError(
            f"lagrange_values: dofmap {dofmap.shape}, X {X.shape}, cells {cells.shape} do not "
            "match "
            f"{nd} dofs per cell in {tdim}D"
        )
    out = np.empty((len(cells), int(bs)), dtype=np.float64)
    fn(
        len(cells),
        ffi.cast("int32_t*", cells.ctypes.data),
        ffi.cast("double*", X.ctypes.data),
        ffi.cast("int32_t*", dofmap.ctypes.data),
        ffi.cast("double*", u.ctypes.data),
        ffi.cast("double*", out.ctypes.data),
    )
    return out


def cell_id_order(cells, ids, ncells: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The permutation that sorts particles by (cell, id), and the CSR offsets.

    A stable counting sort by cell, then an insertion sort by id inside each cell
    (linear on the nearly sorted data of a relocation). Equal to
    ``np.lexsort((ids, cells))`` for unique ids.

    Args:
        cells: Cell of each particle, in ``[0, ncells)``, shape (n,).
        ids: Particle ids, shape (n,).
        ncells: Number of cells.

    Returns:
        (order (n,) int64, offsets (ncells + 1,) int64), or None if a cell is out of range.
    """
    lib = _lib()
    ffi = lib.ffi
    cells, ids = _c(cells, np.int32), _c(ids, np.int64)
    n = len(cells)
    order = np.empty(n, dtype=np.int64)
    offsets = np.empty(int(ncells) + 1, dtype=np.int64)
    rc = lib.lib.mpic_cell_id_order(
        n,
        int(ncells),
        ffi.cast("int32_t*", cells.ctypes.data),
        ffi.cast("int64_t*", ids.ctypes.data),
        ffi.cast("int64_t*", order.ctypes.data),
        ffi.cast("int64_t*", offsets.ctypes.data),
    )
    return None if rc != 0 else (order, offsets)


def affine_push_forward(cells, X, J, x0) -> np.ndarray:
    """``x_p = J[c_p] X_p + x0[c_p]`` for affine cells, in one compiled loop.

    The same operations in the same order as the NumPy form in
    :meth:`mpic_fenicsx.swarm.geometry.CellGeometry.push_forward` (bitwise equal).

    Args:
        cells: Cell of each point, shape (n,).
        X: Reference coordinates, shape (n, tdim).
        J: Jacobians of the cells, shape (ncells, gdim, tdim).
        x0: First node of each cell, shape (ncells, gdim).
    """
    lib = _lib()
    ffi = lib.ffi
    cells, X = _c(cells, np.int32), _c(X, np.float64)
    J, x0 = _c(J, np.float64), _c(x0, np.float64)
    n = len(cells)
    gdim, tdim = J.shape[1], J.shape[2]
    if X.shape != (n, tdim):
        raise ValueError(f"affine_push_forward: X has shape {X.shape}, expected ({n}, {tdim})")
    x = np.empty((n, gdim), dtype=np.float64)
    if n:
        lib.lib.mpic_affine_push_forward(
            n,
            gdim,
            tdim,
            ffi.cast("int32_t*", cells.ctypes.data),
            ffi.cast("double*", X.ctypes.data),
            ffi.cast("double*", J.ctypes.data),
            ffi.cast("double*", x0.ctypes.data),
            ffi.cast("double*", x.ctypes.data),
        )
    return x
