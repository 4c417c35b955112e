"""Tabulation of element bases at many points, with closed forms where they exist.

basix evaluates an orthonormal polynomial set by recurrence and maps it to the
element basis at every call; at 10^5 particles that is the largest part of the
rebuild of a swarm's quadrature state. For the Lagrange elements of degree 1 and 2 on
simplices (the Taylor-Hood and linear-elasticity cases) the basis is a product of
barycentric coordinates, evaluated here in closed form:

* degree 1: ``phi_i = lambda_i``;
* degree 2: ``phi_v = lambda_v (2 lambda_v - 1)`` at the vertices and
  ``phi_e = 4 lambda_a lambda_b`` at the edge ``e = (a, b)``, in basix's order of the
  vertices and edges (read from ``basix.topology``).

Derivatives up to order 2 follow from the constant gradients of the barycentric
coordinates, in one compiled loop over the points (the project's cffi JIT). On first
use for an element the closed form is compared with basix at
random points; any difference above round-off (or any other element) means basix
tabulates. Not collective.
"""

from __future__ import annotations

import itertools

import basix
import numpy as np
import numpy.typing as npt

__all__ = ["has_closed_form", "tabulate"]

_SIMPLICES = {basix.CellType.interval: 1, basix.CellType.triangle: 2, basix.CellType.tetrahedron: 3}
_TOLERANCE = 1e-14
_checked: dict = {}


def _closed_form_kind(element) -> tuple[int, int] | None:
    """(tdim, degree) if the element may have the closed form, else None."""
    try:
        if element.element_family != basix.ElementFamily.P or element.cell_type not in _SIMPLICES:
            return None
        degree = int(element.degree)
        if degree not in (1, 2) or element.dim != len(_nodes(element.cell_type, degree)):
            return None
        if element.block_size != 1 or tuple(element.reference_value_shape) != ():
            return None
    except (AttributeError, TypeError, ValueError, NotImplementedError):
        return None
    return _SIMPLICES[element.cell_type], degree


def _nodes(cell: basix.CellType, degree: int) -> list[tuple[int, ...]]:
    """Barycentric index tuples of the basis, in basix's order (vertices, then edges)."""
    top = basix.topology(cell)
    nodes = [(v,) for v in range(len(top[0]))]
    if degree == 2:
        nodes += [tuple(e) for e in top[1]]
    return nodes


def _derivatives(tdim: int, order: int) -> list[tuple[int, ...]]:
    """Derivative multi-indices in basix's order (``basix.index``)."""
    out = []
    for total in range(order + 1):
        for ld in itertools.product(range(total + 1), repeat=tdim):
            if sum(ld) == total:
                out.append(ld)
    return sorted(out, key=lambda ld: basix.index(*ld))


_CDEF = """
void mpic_simplex_lagrange(int64_t n, int tdim, int degree, int nder, const int* axes, int ndofs,
                           const int* nodes, const double* X, double* out);
"""

_SOURCE = r"""
#include <stdint.h>
static double g(int v, int j) { return v == 0 ? -1.0 : (v - 1 == j ? 1.0 : 0.0); }
void mpic_simplex_lagrange(int64_t n, int tdim, int degree, int nder, const int* axes, int ndofs,
                           const int* nodes, const double* X, double* out)
{
  double lam[4];
  for (int64_t p = 0; p < n; ++p)
  {
    const double* Xp = X + p * tdim;
    double s = 0.0;
    for (int j = 0; j < tdim; ++j)
    {
      lam[j + 1] = Xp[j];
      s += Xp[j];
    }
    lam[0] = 1.0 - s;
    for (int k = 0; k < nder; ++k)
    {
      const int a0 = axes[2 * k], a1 = axes[2 * k + 1];
      double* o = out + ((int64_t)k * n + p) * ndofs;
      for (int i = 0; i < ndofs; ++i)
      {
        const int va = nodes[2 * i], vb = nodes[2 * i + 1];
        double v;
        if (degree == 1)
          v = a0 < 0 ? lam[va] : (a1 < 0 ? g(va, a0) : 0.0);
        else if (vb < 0)
          v = a0 < 0 ? lam[va] * (2.0 * lam[va] - 1.0)
                     : (a1 < 0 ? (4.0 * lam[va] - 1.0) * g(va, a0) : 4.0 * g(va, a0) * g(va, a1));
        else
          v = a0 < 0 ? 4.0 * lam[va] * lam[vb]
                     : (a1 < 0 ? 4.0 * (g(va, a0) * lam[vb] + lam[va] * g(vb, a0))
                               : 4.0 * (g(va, a0) * g(vb, a1) + g(va, a1) * g(vb, a0)));
        o[i] = v;
      }
    }
  }
}
"""

def _compiled(cell: basix.CellType, tdim: int, degree: int, order: int, X: np.ndarray) -> np.ndarray:
    """The closed form, one compiled loop over the points."""
    from mpic_fenicsx.quadrature.jit import compile_module

    module = compile_module(None, _SOURCE, _CDEF)  # cached per process after the first call
    ders = _derivatives(tdim, order)
    axes = np.full((len(ders), 2), -1, dtype=np.intc)
    for k, ld in enumerate(ders):
        ax = [j for j in range(tdim) for _ in range(ld[j])]
        axes[k, : len(ax)] = ax
    nodes = np.full((len(_nodes(cell, degree)), 2), -1, dtype=np.intc)
    for i, node in enumerate(_nodes(cell, degree)):
        nodes[i, : len(node)] = node
    out = np.empty((len(ders), len(X), len(nodes)))
    ffi, lib = module.ffi, module.lib
    lib.mpic_simplex_lagrange(len(X), tdim, degree, len(ders), ffi.cast("int*", axes.ctypes.data), len(nodes),
                              ffi.cast("int*", nodes.ctypes.data), ffi.cast("double*", X.ctypes.data),
                              ffi.cast("double*", out.ctypes.data))
    return out


def _verified(element, order: int) -> tuple[int, int] | None:
    key = (element, order)
    if key not in _checked:
        kind = _closed_form_kind(element)
        if kind is not None and order <= 2:
            tdim, degree = kind
            rng = np.random.default_rng(7)
            X = rng.random((40, tdim))
            X = X / (1.0 + X.sum(axis=1, keepdims=True))
            want = element.tabulate(order, X)
            scale = _TOLERANCE * max(1.0, float(np.abs(want).max()))
            got = _compiled(element.cell_type, tdim, degree, order, X)
            if want.shape != got.shape or float(np.abs(want - got).max()) > scale:
                kind = None
        else:
            kind = None
        _checked[key] = kind
    return _checked[key]


def has_closed_form(element, order: int) -> bool:
    """Whether :func:`tabulate` evaluates this element to ``order`` in closed form."""
    return _verified(element, int(order)) is not None


def tabulate(element, order: int, X: npt.ArrayLike) -> np.ndarray:
    """The values of ``element.tabulate(order, X)``, in closed form where verified.

    Args:
        element: A basix.ufl element (scalar for the closed form).
        order: Highest total derivative order.
        X: Reference points, shape (n, tdim).

    Returns:
        Array (nderivatives, n, ndofs) in basix's derivative order.
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    kind = _verified(element, int(order)) if len(X) else None
    if kind is None:
        return element.tabulate(order, X)
    tdim, degree = kind
    return _compiled(element.cell_type, tdim, degree, int(order), X)
