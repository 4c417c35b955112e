"""3D RVEs (cube [0, 1]^3, 2x2x2 cells): one phase returns the phase's own stress and
tangent; the tangent of a two-phase cell (3x3x3 hexahedra) matches central differences,
and periodic BCs are blind to a periodic shift of the phase layout (linear BCs are not)."""

from mpi4py import MPI  # noqa: F401

import numpy as np
import pytest

from mpic_fenicsx.materials.j2 import J2Material, J2Phase, SwiftHardening
from mpic_fenicsx.multiscale import RVE, dp_unit_cell

E, NU = 210.0, 0.3
FERRITE = J2Phase(E, NU, SwiftHardening(0.500, 93.0, 0.21))
MARTENSITE = J2Phase(E, NU, SwiftHardening(2.550, 800.0, 0.20))
F_EL = np.array([[1.001, 0.0004, 0.0001], [0.0002, 0.9995, 0.0003], [0.0, -0.0002, 1.0004]])
F_PL = np.array([[1.02, 0.004, 0.001], [0.002, 0.99, 0.0], [0.0, 0.001, 0.995]])


def rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


def pointwise(mat, F):
    r = mat.update(F[None], np.eye(3)[None], np.zeros(1))
    tau, c = r.tau[0], r.tangent[0]
    Fi = np.linalg.inv(F)
    A = np.einsum("ijkm,Jj,Lm->iJkL", c + np.einsum("ik,jm->ijkm", np.eye(3), tau), Fi, Fi)
    return tau @ Fi.T, A, bool(r.yielded[0])


@pytest.mark.parametrize("bc", ["linear", "periodic"])
@pytest.mark.parametrize("cell", ["hexahedron", "tetrahedron"])
def test_one_phase_3d_is_the_phase(cell, bc):
    mat = J2Material([FERRITE])
    rve = RVE(mat, n=2, cell=cell, bc=bc, particles="gauss", per_cell=2)
    assert rve.dim == 3 and rve.num_prescribed == (78 if bc == "linear" else 12)
    for F, tol in ((F_EL, 1e-10), (F_PL, 1e-9)):
        res = rve.solve(F, commit=False)
        P0, A0, yielded = pointwise(mat, F)
        assert res.yielded == yielded == (F is F_PL)
        assert rel(res.P, P0) < tol
        assert rel(res.P_volume, P0) < tol
        assert res.A.shape == (3, 3, 3, 3) and rel(res.A, A0) < tol


def two_phase(bc, shift=0.0):
    dp = dp_unit_cell()
    return RVE(
        J2Material([FERRITE, MARTENSITE]),
        phase=lambda X: dp(np.mod(X + shift, 1.0)),
        n=3,
        cell="hexahedron",
        bc=bc,
        particles="regular",
        per_cell=8,
    )


@pytest.mark.parametrize("bc", ["linear", "periodic"])
def test_tangent_3d_vs_central_differences(bc):
    rve = two_phase(bc)
    res = rve.solve(F_PL, commit=False)
    assert res.yielded and res.iterations >= 2
    h = 1e-6
    A = np.zeros((3, 3, 3, 3))
    for k in range(3):
        for L in range(3):
            dF = np.zeros((3, 3))
            dF[k, L] = h
            A[:, :, k, L] = (
                rve.solve(F_PL + dF, tangent=False, commit=False).P
                - rve.solve(F_PL - dF, tangent=False, commit=False).P
            ) / (2 * h)
    assert rel(res.A, A) <= 1e-6, rel(res.A, A)


def test_periodic_3d_invariant_under_periodic_shift_of_the_phases():
    """Shifting the layout by whole cells in x and y (wrapping around) is the same periodic
    medium: the periodic RVE gives the same P to round-off; the linear one does not."""
    out = {}
    for bc in ("periodic", "linear"):
        a = two_phase(bc).solve(F_PL, tangent=False, commit=False).P
        b = (
            two_phase(bc, shift=np.array([1.0, 2.0, 0.0]) / 3)
            .solve(F_PL, tangent=False, commit=False)
            .P
        )
        out[bc] = rel(b, a)
    assert out["periodic"] < 1e-9, out
    assert out["linear"] > 1e-4, out


def test_3d_bad_input():
    rve = RVE(
        J2Material([FERRITE]), n=1, cell="hexahedron", bc="linear", particles="gauss", per_cell=1
    )
    with pytest.raises(ValueError, match="3x3 F_macro"):
        rve.solve(np.eye(2))
    with pytest.raises(ValueError, match="F_macro"):
        rve.solve(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="cell="):
        RVE(J2Material([FERRITE]), cell="prism")
    with pytest.raises(ValueError, match="tangent="):
        rve.solve(np.eye(3), tangent="sometimes")
