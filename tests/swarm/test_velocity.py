"""The velocity of advection at reference points of known cells equals Function.eval."""

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest
from dolfinx import fem

from mpic_fenicsx import Swarm
from mpic_fenicsx.swarm.advect import _FunctionVelocity
from mpic_fenicsx.swarm.seeding import random_reference_points

comm = MPI.COMM_WORLD
CT = dolfinx.mesh.CellType

CASES = [
    (CT.triangle, "Lagrange", 1, True),
    (CT.triangle, "Lagrange", 2, True),
    (CT.triangle, "Lagrange", 3, True),  # edge dofs permuted (in the dofmap)
    (CT.quadrilateral, "Lagrange", 2, True),
    (CT.tetrahedron, "Lagrange", 2, True),
    (CT.hexahedron, "Lagrange", 1, True),
    (CT.triangle, "N1curl", 1, False),  # Piola-mapped: Function.eval in the known cells
    (CT.tetrahedron, "RT", 1, False),
]


def velocity(x: np.ndarray, tdim: int) -> np.ndarray:
    """A smooth field that no element of the cases represents exactly."""
    y = [np.sin(3 * x[0]) * x[1] ** 2 + x[0] ** 3, np.cos(2 * x[1]) * x[0] - x[1] ** 2]
    return np.stack([*y, x[2] ** 3 * x[0]] if tdim == 3 else y)


@pytest.mark.parametrize("cell,family,degree,fast", CASES)
def test_tabulated_velocity_equals_function_eval(cell, family, degree, fast):
    tdim = 2 if cell in (CT.triangle, CT.quadrilateral) else 3
    if tdim == 2:
        mesh = dolfinx.mesh.create_unit_square(comm, 5, 4, cell_type=cell)
    else:
        mesh = dolfinx.mesh.create_unit_cube(comm, 3, 2, 3, cell_type=cell)
    s = Swarm.fill(mesh, 4, seed=1)
    shape = (tdim,) if family == "Lagrange" else ()
    V = fem.functionspace(mesh, (family, degree, shape) if shape else (family, degree))
    u = fem.Function(V)
    u.interpolate(lambda x: velocity(x, tdim))
    vel = _FunctionVelocity(s, u)
    assert (vel._fast is not None) == fast
    x3 = np.zeros((s.num_local, 3))
    x3[:, :tdim] = s.x
    ref = u.eval(x3, s.cells)
    assert np.abs(vel.at_particles(0.0) - ref).max() < 1e-13
    assert np.abs(ref).max() > 0.1
    # Ghost cells too (owned by a neighbour rank, present here).
    loc = s.locator
    ghosts = np.arange(loc.num_owned, loc.num_local, dtype=np.int32)
    X = random_reference_points(loc.geom.basix_cell, tdim, 5, np.arange(len(ghosts)))
    xg = np.zeros((len(ghosts), 3))
    xg[:, :tdim] = loc.geom.push_forward(ghosts, X)
    got = vel.at(ghosts, X)
    want = u.eval(xg, ghosts) if len(ghosts) else np.zeros((0, tdim))
    assert np.abs(got - want).max(initial=0.0) < 1e-13
    assert comm.allreduce(len(ghosts)) > 0 or comm.size == 1
