"""FE² in 3D: a macro bar [0, 2] x [0, 1]^2 of 12 tetrahedra, one macro particle per cell
(P1: one point integrates exactly; a one-point hexahedron has hourglass modes), each
owning a hexahedral RVE (2x2x2 or 3x3x3 cells).

Oracles: a one-phase RVE (linear and periodic BCs) reproduces the direct J2 macro solve
to round-off, also through yield; the homogenized tangent of a mesh-aligned laminate is
the exact laminate stiffness, and the FE² macro bar in uniaxial tension made of it has
the Voigt modulus along the layers and the Reuss modulus across them; the response of a
plastic two-phase FE² bar does not depend on the number of ranks."""

from mpi4py import MPI

import numpy as np
import pytest
from dolfinx import mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials.j2 import J2Material, J2Phase, SwiftHardening
from mpic_fenicsx.multiscale import RVE, dp_unit_cell
from mpic_fenicsx.multiscale.fe2 import FE2Material, FE2Solver
from mpic_fenicsx.solvers.solid import DisplacementBC, SolidSolver

comm = MPI.COMM_WORLD
FERRITE = J2Phase(210.0, 0.3, SwiftHardening(0.500, 93.0, 0.21))
MARTENSITE = J2Phase(210.0, 0.3, SwiftHardening(2.550, 800.0, 0.20))
STRAINS = [0.001, 0.004]  # elastic, then ferrite yields (sigma_y / E = 0.0024)


def _pull(x, t0, t1):
    n = x.shape[1]
    return np.vstack([np.full(n, 2.0 * (t1 - t0)), np.zeros(n), np.zeros(n)])


def clamped_bcs():
    """x = 0 clamped, x = 2 pulled in x (free in y, z): a non-homogeneous macro field."""
    return [
        DisplacementBC(lambda x: np.isclose(x[0], 0.0), None, name="left"),
        DisplacementBC(lambda x: np.isclose(x[0], 2.0), _pull, components=[0], name="right"),
    ]


def uniaxial_bcs():
    """Symmetry planes x = 0, y = 0, z = 0 and x = 2 pulled: homogeneous uniaxial stress."""
    return [
        DisplacementBC(lambda x: np.isclose(x[0], 0.0), None, components=[0], name="left"),
        DisplacementBC(lambda x: np.isclose(x[1], 0.0), None, components=[1], name="y0"),
        DisplacementBC(lambda x: np.isclose(x[2], 0.0), None, components=[2], name="z0"),
        DisplacementBC(lambda x: np.isclose(x[0], 2.0), _pull, components=[0], name="right"),
    ]


def macro_bar(material_factory, bcs, strains, fe2=True, c=comm):
    """Run the macro bar; reactions at x = 2 and particle stresses in id order."""
    msh = mesh.create_box(c, [[0.0] * 3, [2.0, 1.0, 1.0]], [2, 1, 1], mesh.CellType.tetrahedron)
    sw = Swarm.gauss(msh, 1)
    assert sw.num_global == 12
    mat = material_factory(sw)
    cls = FE2Solver if fe2 else SolidSolver
    solver = cls(sw, mat, degree=1, mode="follow", bcs=bcs(), rtol=1e-10)
    R = []
    for s in strains:
        assert solver.step(s).converged
        R.append(solver.history[-1].reactions["right"][0])
    ids = np.concatenate(c.allgather(sw.ids))
    S = np.concatenate(c.allgather(sw.fields["stress"]))[np.argsort(ids)]
    return np.array(R), S, solver


@pytest.mark.parametrize("bc", ["linear", "periodic"])
def test_one_phase_fe2_3d_equals_direct_j2(bc):
    def one_phase(sw):
        rve = RVE(
            J2Material([FERRITE]), n=2, cell="hexahedron", bc=bc, particles="gauss", per_cell=2
        )
        return FE2Material(rve, sw)

    R, S, solver = macro_bar(one_phase, clamped_bcs, STRAINS)
    Rd, Sd, _ = macro_bar(lambda sw: J2Material([FERRITE]), clamped_bcs, STRAINS, fe2=False)
    assert np.allclose(R, Rd, rtol=1e-8, atol=0)
    assert np.allclose(S, Sd, rtol=0, atol=1e-8 * np.abs(Sd).max())
    # the comparison passes through plasticity, and the field is not homogeneous
    plastic = comm.allreduce(int(np.sum(solver.swarm.fields["rve_plastic"] > 0)))
    assert 0 < plastic
    assert np.ptp(Sd, axis=0).max() > 0.05 * np.abs(Sd).max()
    assert comm.allreduce(solver.material.stats["solves"]) > 0


# ---------------------------------------------------------------- laminate
def isotropic(E, nu):
    """Isotropic stiffness C_ijkl (3, 3, 3, 3)."""
    lam, mu = E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))
    d = np.eye(3)
    return lam * np.einsum("ij,kl->ijkl", d, d) + mu * (
        np.einsum("ik,jl->ijkl", d, d) + np.einsum("il,jk->ijkl", d, d)
    )


def laminate_stiffness(C1, C2, f1, n):
    """Exact effective stiffness of a two-phase laminate with layer normal n.

    Layer strains eps_i = eps + sym(a_i x n) with f1 a_1 + f2 a_2 = 0 and continuous
    traction sigma_i n: (K1 + f1/f2 K2) a_1 = -(C1 - C2) : eps . n, K_i the acoustic
    tensors n.C_i.n.
    """
    f2 = 1.0 - f1
    K1, K2 = (np.einsum("l,jlkm,m->jk", n, C, n) for C in (C1, C2))
    M = K1 + f1 / f2 * K2
    Ceff = np.zeros((3, 3, 3, 3))
    for k in range(3):
        for m in range(3):
            eps = np.zeros((3, 3))
            eps[k, m] = 1.0
            a1 = np.linalg.solve(M, -np.einsum("jlpq,pq,l->j", C1 - C2, eps, n))
            a2 = -f1 / f2 * a1
            for f, C, a in ((f1, C1, a1), (f2, C2, a2)):
                e = eps + 0.5 * (np.outer(a, n) + np.outer(n, a))
                Ceff[:, :, k, m] += f * np.einsum("ijpq,pq->ij", C, e)
    return Ceff


def laminate_rve(phases, axis, bc="periodic"):
    """Layer X_axis < 1/3 is phase 1 (one cell layer of the 3x3x3 grid: mesh-aligned)."""
    return RVE(
        J2Material(phases),
        phase=lambda X: (X[:, axis] < 1.0 / 3.0).astype(np.int32),
        n=3,
        cell="hexahedron",
        bc=bc,
        particles="gauss",
        per_cell=2,
    )


def test_laminate_tangent_is_the_exact_laminate():
    """At F = I, dP/dF is the small-strain stiffness; for layers normal to e3 the periodic
    RVE gives the exact laminate tensor (piecewise affine fields are in the P1/Q1 space);
    linear BCs constrain the layers' fluctuation on the lateral faces and are stiffer."""
    phases = [J2Phase(210.0, 0.3, 1e3), J2Phase(70.0, 0.2, 1e3)]
    exact = laminate_stiffness(
        isotropic(70.0, 0.2), isotropic(210.0, 0.3), 1.0 / 3.0, np.array([0.0, 0.0, 1.0])
    )
    A = laminate_rve(phases, 2).solve(np.eye(3)).A
    assert np.abs(A - exact).max() < 1e-9 * np.abs(exact).max()
    voigt = (isotropic(70.0, 0.2) + 2 * isotropic(210.0, 0.3)) / 3
    assert np.abs(voigt - exact).max() > 0.05 * np.abs(exact).max()  # a real oracle
    A_lin = laminate_rve(phases, 2, bc="linear").solve(np.eye(3)).A
    assert A_lin[0, 0, 0, 0] > exact[0, 0, 0, 0] * (1 + 1e-6)
    assert A_lin[0, 0, 0, 0] <= voigt[0, 0, 0, 0]


@pytest.mark.parametrize("axis, bound", [(2, "voigt"), (0, "reuss")])
def test_fe2_3d_laminate_bar_has_the_voigt_or_reuss_modulus(axis, bound):
    """Phases with nu = 0: uniaxial stress along the layers is Voigt's f1 E1 + f2 E2,
    across them Reuss's 1 / (f1 / E1 + f2 / E2), exactly (to O(strain) at finite strain)."""
    E1, E2, f1 = 210.0, 70.0, 1.0 / 3.0
    phases = [J2Phase(E1, 0.0, 1e3), J2Phase(E2, 0.0, 1e3)]
    strain = 1e-6
    R, _, solver = macro_bar(
        lambda sw: FE2Material(laminate_rve(phases, axis), sw), uniaxial_bcs, [strain]
    )
    modulus = {"voigt": f1 * E2 + (1 - f1) * E1, "reuss": 1 / (f1 / E2 + (1 - f1) / E1)}
    # reaction = P11 * (unit cross-section)
    assert abs(R[0] / strain / modulus[bound] - 1) < 1e-5
    other = modulus["reuss" if bound == "voigt" else "voigt"]
    assert abs(R[0] / strain / other - 1) > 0.1
    assert comm.allreduce(solver.material.stats["solves"]) > 0


# ---------------------------------------------------------------- rank count
def dp_fe2(sw):
    rve = RVE(
        J2Material([FERRITE, MARTENSITE]),
        phase=dp_unit_cell(),
        n=3,
        cell="hexahedron",
        bc="periodic",
        particles="gauss",
        per_cell=2,
    )
    return FE2Material(rve, sw)


def test_fe2_3d_same_response_on_any_rank_count():
    strains = [0.004]
    R, S, solver = macro_bar(dp_fe2, clamped_bcs, strains)
    data = None
    if comm.rank == 0:
        R1, S1, _ = macro_bar(dp_fe2, clamped_bcs, strains, c=MPI.COMM_SELF)
        data = (R1, S1)
    R1, S1 = comm.bcast(data, root=0)
    assert np.allclose(R, R1, rtol=1e-10, atol=0)
    assert np.allclose(S, S1, rtol=0, atol=1e-10 * np.abs(S1).max())
    assert comm.allreduce(int(np.any(solver.swarm.fields["rve_plastic"] > 0)), op=MPI.MAX) == 1
