"""Orientation of moved cells: which cells a mesh motion inverts.

An updated-Lagrangian step (``mode="follow"``) moves the mesh nodes by the converged
displacement increment. Where the increment is large next to a stiff inclusion or a
corner, a cell can fold over: its Jacobian changes sign at a vertex. The particles'
deformation gradients may still be positive there (they sample the displacement, not the
moved geometry), so nothing else notices, and every later increment integrates over a
tangled mesh. :func:`inverted_cells` finds such cells from the vertex positions before
and after the motion, so that the solver can refuse the increment.

A corner's Jacobian is the matrix of the edges from a vertex to its neighbours in the
cell (the neighbours of vertex ``v`` of a quadrilateral or hexahedron in DOLFINx's
tensor-product order are ``v ^ 1``, ``v ^ 2`` (and ``v ^ 4``); of a simplex, the other
vertices). A cell is inverted when a corner's determinant changes sign or vanishes: no
orientation convention is needed, only the comparison with the same corner before.
Higher-order geometry is judged by its vertices (the affine or multilinear part).

Local: never communicates.
"""

from __future__ import annotations

import numpy as np

__all__ = ["CELL_NAMES", "inverted_cells"]

#: per cell type and dimension: the vertex, then its edge neighbours, of every corner
_CORNERS = {
    "triangle": [(0, 1, 2)],
    "tetrahedron": [(0, 1, 2, 3)],
    "quadrilateral": [(v, v ^ 1, v ^ 2) for v in range(4)],
    "hexahedron": [(v, v ^ 1, v ^ 2, v ^ 4) for v in range(8)],
}


#: the cell types :func:`inverted_cells` knows
CELL_NAMES = tuple(sorted(_CORNERS))


def _corner_dets(x: np.ndarray, corners: list[tuple[int, ...]]) -> np.ndarray:
    """Determinants of the corner edge matrices, shape (ncells, ncorners)."""
    out = np.empty((x.shape[0], len(corners)))
    for k, (v, *nb) in enumerate(corners):
        J = np.stack([x[:, b] - x[:, v] for b in nb], axis=2)
        out[:, k] = np.linalg.det(J)
    return out


def inverted_cells(cell_name: str, x_old: np.ndarray, x_new: np.ndarray) -> np.ndarray:
    """Indices of the cells whose orientation a motion of their vertices changes.

    Not collective.

    Args:
        cell_name: The cell type (``"triangle"``, ``"quadrilateral"``,
            ``"tetrahedron"``, ``"hexahedron"``).
        x_old: Node positions of every cell before the motion, shape (ncells, nnodes,
            gdim), in DOLFINx's geometry order (vertices first; higher-order nodes after
            them are ignored); gdim equals the topological dimension.
        x_new: The same after the motion.

    Returns:
        The (sorted) cell indices where a corner's Jacobian determinant changed sign or
        became 0.

    Raises:
        ValueError: an unknown cell type, or shapes that do not match it.
    """
    corners = _CORNERS.get(cell_name)
    if corners is None:
        raise ValueError(
            f"cell_name must be one of {sorted(_CORNERS)}, got cell_name={cell_name!r}"
        )
    nv, tdim = max(max(c) for c in corners) + 1, len(corners[0]) - 1
    x_old, x_new = np.asarray(x_old, dtype=np.float64), np.asarray(x_new, dtype=np.float64)
    if (
        x_old.shape != x_new.shape
        or x_old.ndim != 3
        or x_old.shape[1] < nv
        or x_old.shape[2] != tdim
    ):
        raise ValueError(
            f"x_old and x_new must both have shape (ncells, {nv}, {tdim}) for "
            f"{cell_name} cells (or more nodes per cell after the vertices), got "
            f"{x_old.shape} and {x_new.shape}"
        )
    before = _corner_dets(x_old[:, :nv], corners)
    after = _corner_dets(x_new[:, :nv], corners)
    bad = (np.sign(after) != np.sign(before)) | (after == 0.0)
    return np.flatnonzero(bad.any(axis=1))
