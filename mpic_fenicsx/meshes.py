"""Mesh factories: box meshes of any cell type, with affine or curved degree-2 geometry."""

from __future__ import annotations

from collections.abc import Callable

from mpi4py import MPI

import basix.ufl
import dolfinx
import numpy as np
import ufl

__all__ = ["box_mesh", "with_geometry_degree"]

_CELLS = {
    "triangle": dolfinx.mesh.CellType.triangle,
    "quadrilateral": dolfinx.mesh.CellType.quadrilateral,
    "tetrahedron": dolfinx.mesh.CellType.tetrahedron,
    "hexahedron": dolfinx.mesh.CellType.hexahedron,
}


def box_mesh(
    comm: MPI.Comm,
    cell: str,
    n: int | tuple[int, ...],
    degree: int = 1,
    transform: Callable[[np.ndarray], np.ndarray] | None = None,
) -> dolfinx.mesh.Mesh:
    """Unit square or cube mesh of any cell type, optionally with degree-2 geometry.

    Collective on ``comm`` (DOLFINx creates and partitions the mesh).

    Args:
        comm: Communicator.
        cell: ``"triangle"``, ``"quadrilateral"``, ``"tetrahedron"`` or ``"hexahedron"``.
        n: Cells per direction (int or tuple).
        degree: Geometry degree, 1 or 2.
        transform: Optional map x -> x' applied to all geometry nodes (shape (n, gdim));
            with degree 2 this bends the cells.

    Returns:
        The mesh.
    """
    if cell not in _CELLS:
        raise ValueError(f"unknown cell={cell!r}; expected one of {sorted(_CELLS)}")
    ct = _CELLS[cell]
    tdim = 2 if cell in ("triangle", "quadrilateral") else 3
    nn = (n,) * tdim if isinstance(n, (int, np.integer)) else tuple(n)
    if tdim == 2:
        mesh = dolfinx.mesh.create_unit_square(comm, nn[0], nn[1], ct)
    else:
        mesh = dolfinx.mesh.create_unit_cube(comm, nn[0], nn[1], nn[2], ct)
    if degree == 1 and transform is None:
        return mesh
    return with_geometry_degree(mesh, degree, transform)


def with_geometry_degree(
    mesh: dolfinx.mesh.Mesh,
    degree: int,
    transform: Callable[[np.ndarray], np.ndarray] | None = None,
) -> dolfinx.mesh.Mesh:
    """A new mesh with the same cells and Lagrange geometry of the given degree.

    The geometry nodes are the dof coordinates of a vector Lagrange space of that degree
    on the input mesh, optionally mapped by ``transform``. Collective on the mesh's
    communicator.

    Args:
        mesh: Input mesh (degree-1 geometry).
        degree: New geometry degree (1 or 2).
        transform: Optional node map x -> x', shape (n, gdim) -> (n, gdim).
    """
    if degree not in (1, 2):
        raise ValueError(f"geometry degree must be 1 or 2, got degree={degree}")
    gdim = mesh.geometry.dim
    tdim = mesh.topology.dim
    V = dolfinx.fem.functionspace(mesh, ("Lagrange", degree))
    imap = V.dofmap.index_map
    nown_dofs = imap.size_local
    ncells = mesh.topology.index_map(tdim).size_local
    cell_dofs = V.dofmap.list[:ncells]
    glob = imap.local_to_global(cell_dofs.reshape(-1)).reshape(cell_dofs.shape).astype(np.int64)
    x = V.tabulate_dof_coordinates()[:nown_dofs, :gdim].copy()
    if transform is not None:
        x = np.asarray(transform(x), dtype=np.float64)
    cell_name = dolfinx.cpp.mesh.to_string(mesh.topology.cell_type)
    element = basix.ufl.element("Lagrange", cell_name, degree, shape=(gdim,))
    # create_mesh numbers node i of rank r as (offset of r) + i: exactly the dof index
    # map's ownership ranges, so the owned dof coordinates can be passed as they are.
    return dolfinx.mesh.create_mesh(mesh.comm, glob, ufl.Mesh(element), x)
