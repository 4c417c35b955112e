"""Body-fitted unit cells from the gmsh sources in meshes/: exact phase fractions,
periodic node pairs for the periodic RVE, one-material cells return the material's
stress, and the Gauss-point FEM RVE on them is close to the MPIC RVE on a grid."""

from mpi4py import MPI

import numpy as np
import pytest

from mpic_fenicsx.materials.j2 import J2Material, J2Phase, SwiftHardening
from mpic_fenicsx.multiscale import (
    DP_FRACTIONS,
    MESHES_DIR,
    RVE,
    TRIP_FRACTIONS,
    dp_unit_cell,
    mesh_from_geo,
)

E, NU = 210.0, 0.3
FERRITE = J2Phase(E, NU, SwiftHardening(0.500, 93.0, 0.21))
MARTENSITE = J2Phase(E, NU, SwiftHardening(2.550, 800.0, 0.20))
F_PL = np.array([[1.02, 0.003], [0.001, 0.99]])


@pytest.mark.parametrize(
    "name, fractions", [("dp_unit_cell", DP_FRACTIONS), ("trip_unit_cell", TRIP_FRACTIONS)]
)
@pytest.mark.parametrize("quad", [False, True], ids=["tri", "quad"])
def test_body_fitted_fractions_are_exact(name, fractions, quad):
    msh, phase = mesh_from_geo(name, h=0.2, quad=quad)
    assert msh.comm.size == 1
    assert msh.topology.cell_name() == ("quadrilateral" if quad else "triangle")
    mat = J2Material([FERRITE] * len(fractions))
    rve = RVE(
        mat,
        mesh=msh,
        cell_phase=phase,
        bc="periodic",
        particles="gauss",
        per_cell=2,
        fractions=fractions,
    )
    # Gauss weights integrate the cell areas exactly: fractions to round-off
    assert np.allclose(rve.fractions, fractions, rtol=0, atol=1e-12), rve.fractions


@pytest.mark.parametrize("bc", ["linear", "periodic"])
def test_body_fitted_one_material_is_the_material(bc):
    """All phases the same material: the homogenized P is the pointwise one."""
    msh, phase = mesh_from_geo("dp_unit_cell", h=0.25)
    mat = J2Material([FERRITE, FERRITE])
    res = RVE(mat, mesh=msh, cell_phase=phase, bc=bc, particles="gauss", per_cell=2).solve(
        F_PL, commit=False
    )
    F = np.eye(3)
    F[:2, :2] = F_PL
    r = mat.update(F[None], np.eye(3)[None], np.zeros(1))
    P0 = r.tau[0] @ np.linalg.inv(F).T
    assert res.yielded
    assert np.abs(res.P - P0).max() < 1e-9 * np.abs(P0).max()


def test_body_fitted_fem_close_to_mpic_grid():
    """DP cell, periodic BCs: the body-fitted Gauss FEM RVE and the MPIC RVE (random
    particles on an 8x8 grid, phases per particle) agree to a few per cent in P11,
    and the two-phase cell is stiffer than pure ferrite."""
    mat = J2Material([FERRITE, MARTENSITE])
    msh, phase = mesh_from_geo(MESHES_DIR / "dp_unit_cell.geo", h=0.1)
    fem = RVE(mat, mesh=msh, cell_phase=phase, bc="periodic", particles="gauss", per_cell=2).solve(
        F_PL, tangent=False
    )
    mpic = RVE(mat, phase=dp_unit_cell(), n=8, bc="periodic", per_cell=9, seed=2).solve(
        F_PL, tangent=False
    )
    pure = RVE(J2Material([FERRITE]), n=1, bc="periodic", particles="gauss", per_cell=1).solve(
        F_PL, tangent=False
    )
    assert abs(mpic.P[0, 0] / fem.P[0, 0] - 1) < 0.03, (mpic.P[0, 0], fem.P[0, 0])
    assert fem.P[0, 0] > 1.05 * pure.P[0, 0]


def test_mesh_from_geo_bad_input(tmp_path):
    with pytest.raises(ValueError, match="geo="):
        mesh_from_geo(tmp_path / "missing.geo")
    with pytest.raises(ValueError, match="h="):
        mesh_from_geo("dp_unit_cell", h=0.0)
    geo = tmp_path / f"untagged_{MPI.COMM_WORLD.rank}.geo"
    geo.write_text(
        "Point(1) = {0, 0, 0, 0.5}; Point(2) = {1, 0, 0, 0.5}; Point(3) = {1, 1, 0, 0.5};\n"
        "Point(4) = {0, 1, 0, 0.5}; Point(5) = {2, 0, 0, 0.5}; Point(6) = {2, 1, 0, 0.5};\n"
        "Line(1) = {1, 2}; Line(2) = {2, 3}; Line(3) = {3, 4}; Line(4) = {4, 1};\n"
        "Line(5) = {2, 5}; Line(6) = {5, 6}; Line(7) = {6, 3};\n"
        "Curve Loop(1) = {1, 2, 3, 4}; Plane Surface(1) = {1};\n"
        "Curve Loop(2) = {5, 6, 7, -2}; Plane Surface(2) = {2};\n"
        'Physical Surface("one", 1) = {1};\n'
    )
    with pytest.raises(ValueError, match="lie in no physical surface"):
        mesh_from_geo(geo)
