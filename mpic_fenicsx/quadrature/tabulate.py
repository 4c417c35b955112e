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
coordinates. On first use for an element the closed form is compared with basix at
random points; any difference above round-off (or any other element) means basix
tabulates. Not collective.
"""

from __future__ import annotations

import itertools

import basix
import numpy as np
import numpy.typing as npt

__all__ = ["tabulate"]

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


def _closed_form(cell: basix.CellType, tdim: int, degree: int, order: int, X: np.ndarray) -> np.ndarray:
    n = len(X)
    lam = np.empty((tdim + 1, n))
    lam[1:] = X.T
    lam[0] = 1.0 - X.sum(axis=1)
    grad = np.zeros((tdim + 1, tdim))  # d lambda_i / d X_j
    grad[0] = -1.0
    grad[1:] = np.eye(tdim)
    nodes = _nodes(cell, degree)
    ders = _derivatives(tdim, order)
    out = np.empty((len(ders), n, len(nodes)))
    for k, ld in enumerate(ders):
        axes = [j for j in range(tdim) for _ in range(ld[j])]  # directions to differentiate
        for i, node in enumerate(nodes):
            if degree == 1:
                (v,) = node
                out[k, :, i] = lam[v] if not axes else (grad[v, axes[0]] if len(axes) == 1 else 0.0)
            elif len(node) == 1:  # lambda_v (2 lambda_v - 1)
                (v,) = node
                g = [grad[v, a] for a in axes]
                if not axes:
                    out[k, :, i] = lam[v] * (2.0 * lam[v] - 1.0)
                elif len(axes) == 1:
                    out[k, :, i] = (4.0 * lam[v] - 1.0) * g[0]
                elif len(axes) == 2:
                    out[k, :, i] = 4.0 * g[0] * g[1]
                else:
                    out[k, :, i] = 0.0
            else:  # 4 lambda_a lambda_b
                a, b = node
                if not axes:
                    out[k, :, i] = 4.0 * lam[a] * lam[b]
                elif len(axes) == 1:
                    out[k, :, i] = 4.0 * (grad[a, axes[0]] * lam[b] + lam[a] * grad[b, axes[0]])
                elif len(axes) == 2:
                    out[k, :, i] = 4.0 * (grad[a, axes[0]] * grad[b, axes[1]] + grad[a, axes[1]] * grad[b, axes[0]])
                else:
                    out[k, :, i] = 0.0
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
            got = _closed_form(element.cell_type, tdim, degree, order, X)
            if want.shape != got.shape or float(np.abs(want - got).max()) > _TOLERANCE * max(1.0, float(np.abs(want).max())):
                kind = None
        else:
            kind = None
        _checked[key] = kind
    return _checked[key]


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
    return _closed_form(element.cell_type, tdim, degree, int(order), X)
