"""StokesSolver(schur="al"): the augmented-Lagrangian preconditioner on discontinuous
pressures and (lumped mass) on P2-P1 against MUMPS on the same discrete system, its
exact block-diagonal and lumped mass inverses, and the refusal of unstable pairs and bad
arguments."""

from mpi4py import MPI

import dolfinx.fem.petsc  # noqa: F401  (fem.petsc below)
import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.solvers import StokesSolver, bcs
from mpic_fenicsx.solvers.stokes_al import block_diagonal_inverse

COMM = MPI.COMM_WORLD


def _rel(a, b) -> float:
    d = COMM.allreduce(
        float(
            np.sum(
                (
                    a.x.array[: a.x.index_map.size_local * a.x.block_size]
                    - b.x.array[: b.x.index_map.size_local * b.x.block_size]
                )
                ** 2
            )
        )
    )
    nb = COMM.allreduce(float(np.sum(b.x.array[: b.x.index_map.size_local * b.x.block_size] ** 2)))
    return float(np.sqrt(d / nb))


def _sinkers(
    solver, contrast, elements="P2-P0", cell=mesh.CellType.triangle, n=8, walls=None, **kw
):
    """Two particle-carried sinkers of viscosity ``contrast`` (density 1), closed box."""
    msh = mesh.create_unit_square(COMM, n, n, cell_type=cell)
    sw = Swarm.fill(msh, 12, seed=5)
    sw.set_weights("moment:1")
    c = np.array([[0.3, 0.6], [0.7, 0.35]])
    d2 = (
        np.min(np.sum((sw.x[:, None, :2] - c[None]) ** 2, axis=2), axis=1)
        if sw.num_local
        else np.zeros(0)
    )
    inside = d2 < 0.15**2
    sw.add_field("eta_eff")
    sw.add_field("rho")
    sw.fields["eta_eff"][:] = np.where(inside, contrast, 1.0)
    sw.fields["rho"][:] = inside.astype(float)
    spec = walls if walls is not None else [bcs.no_slip("all")]
    opts = {"ksp_rtol": 1e-12, "ksp_atol": 0.0} if solver == "fieldsplit" else None
    S = StokesSolver(sw, bcs=spec, solver=solver, elements=elements, petsc_options=opts, **kw)
    info = S.solve()
    return S, info


@pytest.mark.parametrize("contrast", [1.0, 1e6])
def test_al_equals_mumps_on_p2p0(contrast):
    """The augmented system has the solution of the original one: AL (the default of a
    discontinuous pressure, direct velocity solve) equals MUMPS on the same discrete
    problem, at low and high contrast, in a handful of outer iterations."""
    Sd, _ = _sinkers("direct", contrast)
    Sa, info = _sinkers("fieldsplit", contrast)
    assert info["schur"] == "al" and info["capped_inner_solves"] == 0
    assert info["ksp_iterations"] <= 12
    assert _rel(Sa.u, Sd.u) < 1e-8
    assert _rel(Sa.p, Sd.p) < 1e-8


@pytest.mark.parametrize("gamma, weight", [(1.0, "viscosity"), (1e4, "viscosity"), (100.0, "unit")])
def test_penalty_does_not_change_the_solution(gamma, weight):
    """An inflow through the left wall and outflow at the top (a nonzero divergence
    right-hand side after the lifting): the penalty g B^T W^{-1} (B u - b_p) vanishes at
    the solution whatever g and W, so every AL variant returns the MUMPS solution."""

    def inflow(x):
        return np.vstack([x[1] * (1 - x[1]), np.zeros_like(x[0])])

    walls = [bcs.prescribed_velocity("left", inflow), bcs.no_slip(["right", "bottom"])]
    Sd, _ = _sinkers("direct", 1e3, walls=walls)
    Sa, info = _sinkers("fieldsplit", 1e3, walls=walls, al_gamma=gamma, al_weight=weight)
    assert info["true_residual"] < 1e-7  # FGMRES estimate 1e-12; round-off with g = 1e4
    assert _rel(Sa.u, Sd.u) < 1e-8
    assert _rel(Sa.p, Sd.p) < 1e-8
    # the solution is discretely divergence-free (int_K div u = 0 in every cell) although
    # 1/6 flows in through the left wall: the penalty acts on nothing at the solution
    div = fem.petsc.assemble_vector(fem.form(ufl.div(Sa.u) * ufl.TestFunction(Sa.Q) * ufl.dx)).array
    assert COMM.allreduce(float(np.abs(div).max(initial=0.0)), op=MPI.MAX) < 1e-9 / 6


@pytest.mark.parametrize("contrast", [1.0, 1e6])
def test_al_equals_mumps_on_p2p1(contrast):
    """A continuous pressure: W is the lumped pressure mass (diagonal); the augmented
    system still has the solution of the original one, in a handful of iterations."""
    Sd, _ = _sinkers("direct", contrast, elements="P2-P1")
    Sa, info = _sinkers("fieldsplit", contrast, elements="P2-P1", schur="al")
    assert info["schur"] == "al" and info["capped_inner_solves"] == 0
    assert info["ksp_iterations"] <= 12
    assert _rel(Sa.u, Sd.u) < 1e-8
    assert _rel(Sa.p, Sd.p) < 1e-8


def test_al_on_p2p1_in_a_periodic_shear_box():
    """Periodic pressure dofs are constrained: the lumped mass is that of the reduced
    pressure space (its entries sum to the integral of 1/eta over the box), and the
    AL solution equals MUMPS'."""
    res = {}
    for solver in ("direct", "fieldsplit"):
        msh = mesh.create_rectangle(COMM, [[0, 0], [2, 1]], [8, 4])
        sw = Swarm.fill(msh, 12, seed=3)
        sw.set_weights("moment:1")
        sw.add_field("eta_eff")
        sw.fields["eta_eff"][:] = np.where(np.abs(sw.x[:, 1] - 0.5) < 0.2, 100.0, 1.0)
        kw = {"schur": "al"} if solver == "fieldsplit" else {}
        opts = {"ksp_rtol": 1e-12, "ksp_atol": 0.0} if solver == "fieldsplit" else None
        S = StokesSolver(
            sw,
            [bcs.simple_shear(0.5), bcs.periodic_x()],
            elements="P2-P1",
            solver=solver,
            petsc_options=opts,
            **kw,
        )
        info = S.solve()
        res[solver] = S
    assert info["ksp_iterations"] <= 12
    assert _rel(res["fieldsplit"].u, res["direct"].u) < 1e-8
    W = res["fieldsplit"]._al._Winv_pen
    d = W.getDiagonal()
    # int 1/eta_K over the box, eta_K the cell mean of the particles' viscosity
    eta_cell = res["fieldsplit"].eta_cell
    expect = fem.assemble_scalar(
        fem.form((1.0 / eta_cell) * ufl.dx(domain=eta_cell.function_space.mesh))
    )
    total = COMM.allreduce(float(np.sum(1.0 / d.array)))
    assert total == pytest.approx(COMM.allreduce(expect), rel=1e-12)
    assert d.getSize() == res["fieldsplit"].constraint.reduced_is(1).getSize()


def test_al_gamg_velocity_and_q2p1disc():
    """CG + GAMG on the augmented velocity block (P2-P0), and Q2-P1disc on
    quadrilaterals (3 x 3 pressure blocks per cell): both equal MUMPS."""
    Sd, _ = _sinkers("direct", 1e2)
    Sg, info = _sinkers("fieldsplit", 1e2, al_velocity="gamg", al_gamma=10.0)
    assert info["capped_inner_solves"] == 0 and info["inner_iterations"] > info["inner_solves"]
    assert _rel(Sg.u, Sd.u) < 1e-8
    q4 = mesh.CellType.quadrilateral
    Sd, _ = _sinkers("direct", 1e4, elements="Q2-P1disc", cell=q4, n=6)
    Sq, info = _sinkers("fieldsplit", 1e4, elements="Q2-P1disc", cell=q4, n=6)
    assert info["ksp_iterations"] <= 12
    assert _rel(Sq.u, Sd.u) < 1e-8 and _rel(Sq.p, Sd.p) < 1e-8


@pytest.mark.parametrize(
    "family, degree, cell",
    [
        ("DG", 1, mesh.CellType.triangle),
        ("DPC", 1, mesh.CellType.quadrilateral),
        ("DG", 0, mesh.CellType.triangle),
    ],
)
def test_block_diagonal_inverse_is_exact(family, degree, cell):
    msh = mesh.create_unit_square(COMM, 5, 4, cell_type=cell)
    Q = fem.functionspace(msh, (family, degree))
    p, q = ufl.TrialFunction(Q), ufl.TestFunction(Q)
    X = ufl.SpatialCoordinate(msh)
    M = fem.petsc.assemble_matrix(fem.form((1 + X[0] ** 2 + 10 * X[1]) * p * q * ufl.dx))
    M.assemble()
    Minv = block_diagonal_inverse(M)
    x = M.createVecRight()
    x.setRandom()
    y, z = M.createVecLeft(), M.createVecLeft()
    M.mult(x, y)
    Minv.mult(y, z)
    z.axpy(-1.0, x)
    assert z.norm() < 1e-11 * x.norm()


def test_block_diagonal_inverse_refuses_a_continuous_mass():
    msh = mesh.create_unit_square(COMM, 4, 4)
    Q = fem.functionspace(msh, ("Lagrange", 1))
    p, q = ufl.TrialFunction(Q), ufl.TestFunction(Q)
    M = fem.petsc.assemble_matrix(fem.form(p * q * ufl.dx))
    M.assemble()
    with pytest.raises(ValueError, match="block"):
        block_diagonal_inverse(M)


def test_unstable_pairs_and_bad_al_arguments_are_refused():
    msh = mesh.create_unit_square(COMM, 4, 4)
    sw = Swarm.fill(msh, 6, seed=1)
    sw.add_field("eta_eff", value=1.0)
    walls = [bcs.no_slip("all")]
    for pair, match in (
        ((("Lagrange", 2), ("DG", 1)), "not inf-sup stable"),  # P2-P1disc on triangles
        ((("Lagrange", 1), ("DG", 0)), "not inf-sup stable"),  # P1-P0
    ):
        with pytest.raises(ValueError, match=match):
            StokesSolver(sw, bcs=walls, elements=pair, solver="direct")
    with pytest.raises(ValueError, match="al_gamma=-1"):
        StokesSolver(sw, bcs=walls, elements="P2-P0", schur="al", al_gamma=-1.0)
    with pytest.raises(ValueError, match="al_velocity='hypre'"):
        StokesSolver(sw, bcs=walls, elements="P2-P0", schur="al", al_velocity="hypre")
    with pytest.raises(ValueError, match="al_weight='mass'"):
        StokesSolver(sw, bcs=walls, elements="P2-P0", schur="al", al_weight="mass")
    msq = mesh.create_unit_square(COMM, 4, 4, cell_type=mesh.CellType.quadrilateral)
    swq = Swarm.fill(msq, 6, seed=1)
    swq.add_field("eta_eff", value=1.0)
    with pytest.raises(ValueError, match="not inf-sup stable"):
        StokesSolver(swq, bcs=walls, elements=(("Lagrange", 1), ("DPC", 0)), solver="direct")


@pytest.mark.parametrize("elements", ["P2-P0", "P2-P1"])
def test_time_loop_runs_the_augmented_lagrangian(elements):
    """A TimeLoop step with schur="al" (its outer PC is not PCFieldSplit) gives the
    direct solver's velocity."""
    import warnings

    from mpic_fenicsx.materials.composite import Material, Rheology
    from mpic_fenicsx.solvers.timestepping import TimeLoop

    msh = mesh.create_unit_square(COMM, 6, 6)
    sw = Swarm.fill(msh, 8, seed=4)
    rh = Rheology([Material("matrix", eta=1.0, rho=0.0), Material("blob", eta=10.0, rho=1.0)])
    sw.add_field("material", dtype=np.int32)
    sw.fields["material"][:] = (np.hypot(sw.x[:, 0] - 0.4, sw.x[:, 1] - 0.6) < 0.25).astype(
        np.int32
    )
    rh.allocate(sw)
    u = {}
    for solver, kw in (("direct", {}), ("fieldsplit", {"schur": "al"})):
        opts = {"ksp_rtol": 1e-12, "ksp_atol": 0.0} if solver == "fieldsplit" else None
        S = StokesSolver(
            sw,
            bcs=[bcs.free_slip("all")],
            solver=solver,
            elements=elements,
            petsc_options=opts,
            **kw,
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            info = TimeLoop(S, rh, dt_max=0.01, progress=False).solve(0.01)
        assert info["picard_converged"]
        u[solver] = S.u
    assert _rel(u["fieldsplit"], u["direct"]) < 1e-7
