"""The locator's vertex-neighbour graph: built on first use, locally, and equal to the
brute-force set of local cells sharing a vertex (the cell itself first, then ascending)."""

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest

from mpic_fenicsx import Swarm
from mpic_fenicsx.swarm.locate import Locator

comm = MPI.COMM_WORLD


def _brute_force(mesh):
    top = mesh.topology
    tdim = top.dim
    top.create_connectivity(tdim, 0)
    c2v = top.connectivity(tdim, 0)
    imap = top.index_map(tdim)
    nc = imap.size_local + imap.num_ghosts
    verts = [set(c2v.links(c).tolist()) for c in range(nc)]
    rows = []
    for c in range(nc):
        others = sorted(d for d in range(nc) if d != c and verts[c] & verts[d])
        rows.append([c, *others])
    return rows


@pytest.mark.parametrize(
    "make",
    [
        lambda: dolfinx.mesh.create_unit_square(comm, 5, 4),
        lambda: dolfinx.mesh.create_unit_square(
            comm, 4, 3, cell_type=dolfinx.mesh.CellType.quadrilateral
        ),
        lambda: dolfinx.mesh.create_unit_cube(comm, 3, 2, 2),
        lambda: dolfinx.mesh.create_unit_square(
            comm, 6, 6, ghost_mode=dolfinx.mesh.GhostMode.shared_facet
        ),
    ],
)
def test_vertex_neighbours_equal_brute_force(make):
    mesh = make()
    loc = Locator(mesh)
    assert loc._nbr_csr is None  # nothing built yet
    off, nbr = loc.nbr_offsets, loc.nbr
    rows = _brute_force(mesh)
    assert off.dtype == np.int64 and nbr.dtype == np.int32
    assert len(off) == len(rows) + 1
    assert [nbr[off[c] : off[c + 1]].tolist() for c in range(len(rows))] == rows


def test_neighbours_not_built_by_fill():
    mesh = dolfinx.mesh.create_unit_square(comm, 6, 6)
    s = Swarm.fill(mesh, 4, seed=1)
    assert s.locator._nbr_csr is None  # filling a mesh needs no walk
    s.x = np.clip(s.x + 0.3 / 6, 0, 1)
    s.relocate()
    assert s.num_global == 6 * 6 * 2 * 4
    if comm.rank == 0:  # one rank alone builds it: no communication (else a hang)
        off = s.locator.nbr_offsets
        assert s.locator._nbr_csr is not None and off[-1] == len(s.locator.nbr)
    comm.barrier()
