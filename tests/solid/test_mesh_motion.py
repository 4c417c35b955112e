"""Cells a mesh motion inverts (solvers.mesh_motion), and follow-mode solvers refusing
an increment whose mesh motion folds a cell."""

import numpy as np
import pytest

from mpic_fenicsx.solvers.mesh_motion import inverted_cells

TRI = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]])
QUAD = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]])  # tensor-product order
TET = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])
HEX = np.array([[[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)]], dtype=float)


@pytest.mark.parametrize(
    "name, x, vertex, to",
    [
        ("triangle", TRI, 2, [0.5, -0.5]),  # apex through the base
        ("quadrilateral", QUAD, 3, [0.2, 0.2]),  # a corner pushed past the diagonal
        ("tetrahedron", TET, 3, [0.2, 0.2, -0.5]),
        ("hexahedron", HEX, 7, [0.2, 0.2, 0.2]),
    ],
)
def test_folded_cells_are_found_and_rigid_motions_are_not(name, x, vertex, to):
    cells = np.concatenate([x, x + 5.0])  # cell 1 only translates
    moved = cells.copy()
    moved[0, vertex] = to
    assert inverted_cells(name, cells, moved).tolist() == [0]
    # a rotation by 90 degrees and a stretch keep every orientation
    d = x.shape[2]
    R = np.eye(d)
    R[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    S = np.diag([3.0] + [1.0 / 3.0] * (d - 1))
    assert inverted_cells(name, cells, cells @ (R @ S).T).size == 0
    # a collapsed corner (zero determinant) counts as inverted
    flat = cells.copy()
    flat[0, :, -1] = 0.0
    assert 0 in inverted_cells(name, cells, flat)


def test_bad_input_names_the_problem():
    with pytest.raises(ValueError, match="cell_name='prism'"):
        inverted_cells("prism", TRI, TRI)
    with pytest.raises(ValueError, match=r"shape \(ncells, 4, 2\)"):
        inverted_cells("quadrilateral", TRI, TRI)


def test_follow_mode_refuses_a_folding_increment():
    """A P2 body-fitted TRIP cell (h = 0.1, linear BC) stretched isochorically to 90 %:
    before the check its P1 geometry folded a cell near an inclusion corner at about 87 %
    (smallest corner determinant relative to the affine image -0.20 at 100 %) while the
    Gauss-point deformation gradients stayed positive, and the solve went on over the
    tangled mesh. Now every cut-back is refused for that reason, the solve raises, and
    the mesh left behind has no inverted cell."""
    from mpic_fenicsx.materials.j2 import J2Material, J2Phase, SwiftHardening
    from mpic_fenicsx.multiscale import RVE, mesh_from_geo

    mat = J2Material(
        [
            J2Phase(210.0, 0.3, SwiftHardening(0.500, 93.0, 0.21)),
            J2Phase(210.0, 0.3, SwiftHardening(0.780, 50.0, 0.22)),
            J2Phase(210.0, 0.3, SwiftHardening(2.550, 800.0, 0.20)),
        ]
    )
    msh, cell_phase = mesh_from_geo("trip_unit_cell", h=0.1)
    rve = RVE(mat, mesh=msh, cell_phase=cell_phase, bc="linear", degree=2, particles="gauss")
    dm = rve.mesh.geometry.dofmaps[0][:, :3]
    x_start = rve.mesh.geometry.x[dm][:, :, :2].copy()
    for e in (0.3, 0.6):
        rve.solve(np.diag([1 + e, 1 / (1 + e)]), tangent=False, nsteps=6)
    assert inverted_cells("triangle", x_start, rve.mesh.geometry.x[dm][:, :, :2]).size == 0
    with pytest.raises(RuntimeError, match=r"mesh motion of the converged increment inverts"):
        rve.solve(np.diag([1.9, 1 / 1.9]), tangent=False, nsteps=6)
    assert inverted_cells("triangle", x_start, rve.mesh.geometry.x[dm][:, :, :2]).size == 0


def test_one_particle_per_hexahedron_fails_naming_the_particle_count():
    """One point per trilinear hexahedron leaves hourglass modes; when such a step fails
    (here forced by one Newton iteration per attempt: whether the hourglass modes fold
    cells depends on the factorisation's ordering, so on the partition), the error says
    which cells hold too few particles for the element."""
    from mpi4py import MPI

    from dolfinx import mesh

    from mpic_fenicsx import Swarm
    from mpic_fenicsx.materials.j2 import J2Material, J2Phase
    from mpic_fenicsx.solvers.solid import DisplacementBC, IncrementFailed, SolidSolver

    msh = mesh.create_box(
        MPI.COMM_WORLD, [[0, 0, 0], [1, 1, 1]], [3, 3, 3], mesh.CellType.hexahedron
    )

    def pull(x, t0, t1):
        return np.vstack([np.full(x.shape[1], (t1 - t0) * 0.01), *np.zeros((2, x.shape[1]))])

    bcs = [
        DisplacementBC(lambda x: np.isclose(x[0], 0.0), None, name="left"),
        DisplacementBC(lambda x: np.isclose(x[0], 1.0), pull, components=[0], name="right"),
    ]
    s = SolidSolver(
        Swarm.gauss(msh, 1),
        J2Material(J2Phase(1.0, 0.3, 1e-3)),
        bcs=bcs,
        max_cutbacks=1,
        max_iterations=1,
    )
    with pytest.raises(IncrementFailed, match=r"27 cell\(s\) hold fewer than 3 particle"):
        s.step(1.0)
