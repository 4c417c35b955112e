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
coordinates. Each (cell, degree, derivative order) gets its own straight-line C loop
over the points (the project's cffi JIT), every output a polynomial in the barycentric
coordinates with its zero terms dropped. On first
use for an element the closed form is compared with basix at
random points; any difference above round-off (or any other element) means basix
tabulates. Not collective.

Nothing here communicates: tabulation works on the points it is given.
"""

from __future__ import annotations

import itertools

import basix
import numpy as np
import numpy.typing as npt

__all__ = ["c_basis", "has_closed_form", "tabulate"]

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


def _polynomials(tdim: int, degree: int, ders: list[tuple[int, ...]], nodes) -> list[list[dict]]:
    """Each output as a polynomial in the barycentric coordinates: {monomial: coefficient}.

    ``lambda_0 = 1 - sum X_j`` and ``lambda_{j+1} = X_j`` have the constant gradients
    ``g(v, j)``; a monomial is a sorted tuple of barycentric indices.
    """

    def g(v: int, j: int) -> float:
        return -1.0 if v == 0 else (1.0 if v - 1 == j else 0.0)

    def add(poly: dict, mono: tuple, c: float) -> None:
        if c != 0.0:
            poly[mono] = poly.get(mono, 0.0) + c

    out = []
    for ld in ders:
        axes = [j for j in range(tdim) for _ in range(ld[j])]
        row = []
        for node in nodes:
            poly: dict = {}
            if degree == 1:
                (v,) = node
                if not axes:
                    add(poly, (v,), 1.0)
                elif len(axes) == 1:
                    add(poly, (), g(v, axes[0]))
            elif len(node) == 1:  # lambda_v (2 lambda_v - 1)
                (v,) = node
                if not axes:
                    add(poly, (v, v), 2.0)
                    add(poly, (v,), -1.0)
                elif len(axes) == 1:
                    add(poly, (v,), 4.0 * g(v, axes[0]))
                    add(poly, (), -g(v, axes[0]))
                else:
                    add(poly, (), 4.0 * g(v, axes[0]) * g(v, axes[1]))
            else:  # 4 lambda_a lambda_b
                a, b = node
                if not axes:
                    add(poly, tuple(sorted((a, b))), 4.0)
                elif len(axes) == 1:
                    add(poly, (b,), 4.0 * g(a, axes[0]))
                    add(poly, (a,), 4.0 * g(b, axes[0]))
                else:
                    add(
                        poly,
                        (),
                        4.0 * (g(a, axes[0]) * g(b, axes[1]) + g(a, axes[1]) * g(b, axes[0])),
                    )
            row.append({m: c for m, c in poly.items() if c != 0.0})
        out.append(row)
    return out


def _c_expression(poly: dict) -> str:
    if not poly:
        return "0.0"
    terms = []
    for mono, c in sorted(poly.items()):
        factors = [repr(float(c))] + [f"l{v}" for v in mono]
        terms.append("*".join(factors))
    return " + ".join(terms)


def c_basis(cell: basix.CellType, degree: int, order: int) -> tuple[list[str], list[list[str]]]:
    """The closed form as C.

    Statements defining ``l0..l{tdim}`` from ``Xp`` and one expression per (derivative,
    dof) in basix's orders.

    For code that evaluates the basis inline (e.g. a Function at points, with no table).
    Call only for elements :func:`has_closed_form` accepts.
    """
    tdim = _SIMPLICES[cell]
    ders = _derivatives(tdim, order)
    polys = _polynomials(tdim, degree, ders, _nodes(cell, degree))
    lines = [f"const double l{j + 1} = Xp[{j}];" for j in range(tdim)]
    lines.append("const double l0 = 1.0 - (" + " + ".join(f"Xp[{j}]" for j in range(tdim)) + ");")
    return lines, [[_c_expression(poly) for poly in row] for row in polys]


def _source(cell: basix.CellType, tdim: int, degree: int, order: int) -> tuple[str, str, str]:
    """C source of the straight-line tabulation of one (cell, degree, order)."""
    defs, exprs = c_basis(cell, degree, order)
    nd = len(exprs[0])
    fname = f"mpic_lagrange_t{tdim}_p{degree}_d{order}"
    cdef = f"void {fname}(int64_t n, int64_t stride, const double* X, double* out);"
    lines = [
        "#include <stdint.h>",
        cdef[:-1],
        "{",
        "  for (int64_t p = 0; p < n; ++p)",
        "  {",
        f"    const double* Xp = X + p * {tdim};",
    ]
    lines += ["    " + d for d in defs]
    for k, row in enumerate(exprs):
        lines.append(f"    double* o{k} = out + ({k} * stride + p) * {nd};")
        for i, e in enumerate(row):
            lines.append(f"    o{k}[{i}] = {e};")
    lines += ["  }", "}"]
    return fname, "\n".join(lines) + "\n", cdef


_modules: dict = {}


def _compiled(
    cell: basix.CellType,
    tdim: int,
    degree: int,
    order: int,
    X: np.ndarray,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """The closed form: straight-line C for this (cell, degree, order), one loop over the points.

    ``out`` (nderivatives, capacity >= n, ndofs), if given and of that layout, receives
    the first ``n`` rows of each derivative and a view of them is returned.
    """
    key = (cell, degree, order)
    hit = _modules.get(key)
    if hit is None:
        from mpic_fenicsx.quadrature.jit import compile_module

        fname, source, cdef = _source(cell, tdim, degree, order)
        module = compile_module(None, source, cdef)
        hit = (
            module,
            getattr(module.lib, fname),
            len(_derivatives(tdim, order)),
            len(_nodes(cell, degree)),
        )
        _modules[key] = hit
    module, fn, nder, nd = hit
    n = len(X)
    if (
        out is None
        or out.dtype != np.float64
        or not out.flags.c_contiguous
        or out.ndim != 3
        or out.shape[0] != nder
        or out.shape[2] != nd
        or out.shape[1] < n
    ):
        out = np.empty((nder, n, nd))
    ffi = module.ffi
    fn(n, out.shape[1], ffi.cast("double*", X.ctypes.data), ffi.cast("double*", out.ctypes.data))
    return out[:, :n, :]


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


def tabulate(element, order: int, X: npt.ArrayLike, out: np.ndarray | None = None) -> np.ndarray:
    """The values of ``element.tabulate(order, X)``, in closed form where verified.

    Args:
        element: A basix.ufl element (scalar for the closed form).
        order: Highest total derivative order.
        X: Reference points, shape (n, tdim).
        out: A buffer (nderivatives, capacity >= n, ndofs) of float64 the closed form
            writes into, so that a caller tabulating again and again reuses its memory
            (basix ignores it).

    Returns:
        Array (nderivatives, n, ndofs) in basix's derivative order (with ``out``, a view
        of its first n rows; each derivative's (n, ndofs) block is contiguous).
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    kind = _verified(element, int(order)) if len(X) else None
    if kind is None:
        return element.tabulate(order, X)
    tdim, degree = kind
    return _compiled(element.cell_type, tdim, degree, int(order), X, out)
