"""Cell geometry on particle arrays: push-forward, pull-back, reference-cell tests.

Everything is vectorised over (particle, cell) pairs. Affine simplices use the exact
inverse of the cell Jacobian (cached per cell); all other cells (quadrilaterals,
hexahedra, degree-2 geometry) pull back by Newton's method on the coordinate map.
"""

from __future__ import annotations

import basix
import dolfinx
import numpy as np
import numpy.typing as npt

__all__ = ["CellGeometry", "clamp_to_reference_cell", "inside_reference_cell"]

_SIMPLICES = (basix.CellType.interval, basix.CellType.triangle, basix.CellType.tetrahedron)


def inside_reference_cell(
    cell_type: basix.CellType, X: npt.NDArray[np.float64], tol: float = 1e-10
) -> npt.NDArray[np.bool_]:
    """Whether reference points lie in the closed reference cell (with tolerance).

    Not collective.

    Args:
        cell_type: basix cell type.
        X: Reference coordinates, shape (n, tdim).
        tol: Absolute tolerance in reference coordinates.

    Returns:
        Boolean array of shape (n,).
    """
    if cell_type in _SIMPLICES:
        return np.all(X >= -tol, axis=1) & (X.sum(axis=1) <= 1.0 + tol)
    return np.all((X >= -tol) & (X <= 1.0 + tol), axis=1)


def clamp_to_reference_cell(cell_type: basix.CellType, X: npt.NDArray[np.float64]) -> npt.NDArray:
    """Closest point of the reference cell to each reference point (simplex: approximate).

    Not collective.

    Args:
        cell_type: basix cell type.
        X: Reference coordinates, shape (n, tdim).

    Returns:
        Clamped reference coordinates, shape (n, tdim).
    """
    Xc = np.clip(X, 0.0, 1.0)
    if cell_type in _SIMPLICES:
        s = Xc.sum(axis=1)
        over = s > 1.0
        Xc[over] /= s[over, None]
    return Xc


class CellGeometry:
    """Geometry of the local cells (owned and ghost) of a mesh, for particle arrays.

    Not collective (construction and every method: rank-local geometry).

    Args:
        mesh: The DOLFINx mesh.
    """

    def __init__(self, mesh: dolfinx.mesh.Mesh):
        """Geometry of ``mesh``'s local cells (Jacobians on first use)."""
        self.mesh = mesh
        self.tdim = mesh.topology.dim
        self.gdim = mesh.geometry.dim
        cmap = mesh.geometry.cmaps[0]
        self.degree = cmap.degree
        self.cell_type = dolfinx.cpp.mesh.to_string(mesh.topology.cell_type)
        self.basix_cell = basix.CellType[self.cell_type]
        self.element = basix.create_element(
            basix.ElementFamily.P, self.basix_cell, cmap.degree, basix.LagrangeVariant(cmap.variant)
        )
        self.affine = self.basix_cell in _SIMPLICES and cmap.degree == 1
        self.update()

    def update(self) -> None:
        """Re-read node coordinates (call after the mesh geometry moved).

        Not collective.
        """
        dofmap = self.mesh.geometry.dofmaps[0]
        #: Node coordinates per local cell, shape (num_cells, num_nodes, gdim).
        self.nodes = self.mesh.geometry.x[dofmap][:, :, : self.gdim].copy()
        # min/max over the nodes of each cell, one node at a time (the same values as
        # .min(axis=1), without numpy's slow reduction over a middle axis)
        lo, hi = self.nodes[:, 0].copy(), self.nodes[:, 0].copy()
        for k in range(1, self.nodes.shape[1]):
            np.minimum(lo, self.nodes[:, k], out=lo)
            np.maximum(hi, self.nodes[:, k], out=hi)
        self.h = float(np.max(hi - lo)) if len(lo) else 1.0
        #: Padding of node bounding boxes: a curved (degree >= 2) cell bulges beyond the
        #: box of its nodes, by a fraction of its size.
        self.bbox_padding = 0.25 * self.h if self.degree > 1 else 1e-12 * self.h
        ext = (hi - lo).max(axis=1, keepdims=True) if len(lo) else np.zeros((0, 1))
        pad = 0.25 * ext if self.degree > 1 else 0.0
        #: Axis-aligned bounding box of each cell (padded for curved cells).
        self.bbox = np.stack([lo - pad, hi + pad], axis=1)
        if self.affine:
            x0 = self.nodes[:, 0, :]
            J = np.swapaxes(self.nodes[:, 1 : self.tdim + 1, :] - x0[:, None, :], 1, 2)
            self.x0 = x0
            self.J = J  # (ncells, gdim, tdim)
            self._K: np.ndarray | None = None  # the inverse, built on first pull-back
            self.detJ = (
                np.abs(np.linalg.det(J))
                if self.gdim == self.tdim
                else np.sqrt(np.abs(np.linalg.det(np.swapaxes(J, 1, 2) @ J)))
            )

    @property
    def K(self) -> np.ndarray:
        """Inverse of each affine cell's Jacobian (pseudo-inverse on manifolds).

        Shape (ncells, tdim, gdim).

        Computed on first use after :meth:`update` (a swarm that is only created and
        integrated never pulls back). Not collective.
        """
        if self._K is None:
            J = self.J
            self._K = np.linalg.pinv(J) if self.gdim != self.tdim else np.linalg.inv(J)
        return self._K

    def push_forward(self, cells: npt.NDArray[np.int32], X: npt.NDArray[np.float64]) -> np.ndarray:
        """Physical coordinates of reference points X in the given cells.

        Not collective.
        """
        if self.affine:
            # x0 + sum_j J[:, :, j] X_j per point, in one compiled loop
            from mpic_fenicsx.swarm.kernels import affine_push_forward

            return affine_push_forward(cells, X, self.J, self.x0)
        phi = self.element.tabulate(0, X)[0, :, :, 0]  # (n, nnodes)
        return np.einsum("pn,pni->pi", phi, self.nodes[cells])

    def jacobian(self, cells: npt.NDArray[np.int32], X: npt.NDArray[np.float64]) -> np.ndarray:
        """Jacobian dx/dX at reference points, shape (n, gdim, tdim).

        Not collective.
        """
        if self.affine:
            return self.J[cells]
        dphi = self.element.tabulate(1, X)[1 : self.tdim + 1, :, :, 0]  # (tdim, n, nnodes)
        return np.einsum("dpn,pni->pid", dphi, self.nodes[cells])

    def abs_det_jacobian(
        self, cells: npt.NDArray[np.int32], X: npt.NDArray[np.float64]
    ) -> np.ndarray:
        """``|det J|`` (or its pseudo-determinant for manifolds) at reference points.

        Not collective.
        """
        if self.affine:
            return self.detJ[cells]
        J = self.jacobian(cells, X)
        if self.gdim == self.tdim:
            return np.abs(np.linalg.det(J))
        return np.sqrt(np.abs(np.linalg.det(np.swapaxes(J, 1, 2) @ J)))

    def pull_back(
        self,
        cells: npt.NDArray[np.int32],
        x: npt.NDArray[np.float64],
        X0: npt.NDArray[np.float64] | None = None,
        maxit: int = 30,
    ) -> npt.NDArray[np.float64]:
        """Reference coordinates of physical points x in the given cells.

        Not collective.

        Exact for affine cells; Newton's method otherwise (started from X0 or the cell
        midpoint). Points outside a cell get the coordinates of the coordinate map's
        extension, which the caller tests with :func:`inside_reference_cell`.

        Args:
            cells: Local cell of each point, shape (n,).
            x: Physical coordinates, shape (n, gdim).
            X0: Optional initial guess, shape (n, tdim).
            maxit: Newton iteration limit.

        Returns:
            Reference coordinates, shape (n, tdim).
        """
        if self.affine:
            return np.einsum("pij,pj->pi", self.K[cells], x - self.x0[cells])
        n = len(cells)
        X = np.full((n, self.tdim), 0.5 if self.basix_cell not in _SIMPLICES else 1.0 / 3.0)
        if X0 is not None:
            X[:] = X0
        todo = np.arange(n)
        tol = 1e-14
        for _ in range(maxit):
            if len(todo) == 0:
                break
            Xt = X[todo]
            tab = self.element.tabulate(1, Xt)[..., 0]
            nodes = self.nodes[cells[todo]]
            r = x[todo] - np.einsum("pn,pni->pi", tab[0], nodes)
            J = np.einsum("dpn,pni->pid", tab[1 : self.tdim + 1], nodes)
            if self.gdim == self.tdim:
                dX = np.linalg.solve(J, r[..., None])[..., 0]
            else:
                dX = np.einsum("pij,pj->pi", np.linalg.pinv(J), r)
            X[todo] = Xt + dX
            # Points far outside the cell cannot converge meaningfully; stop them.
            far = np.abs(X[todo]).max(axis=1) > 10.0
            done = (np.linalg.norm(dX, axis=1) < tol * 10) | far
            todo = todo[~done]
        return X
