"""Rebinding after particle changes, empty cells, problems, shared modules."""

from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh

import mpic_fenicsx
from mpic_fenicsx import Swarm
from mpic_fenicsx.quadrature import jit
from mpic_fenicsx.quadrature.forms import form as pform


def _dense_norm_diff(a, b):
    A = fem.assemble_matrix(a)
    A.scatter_reverse()
    B = fem.assemble_matrix(b)
    B.scatter_reverse()
    # owned rows only; compare squared Frobenius norms across ranks
    d = MPI.COMM_WORLD.allreduce(float(np.sum((A.data - B.data) ** 2)), op=MPI.SUM)
    n = MPI.COMM_WORLD.allreduce(float(np.sum(B.data**2)), op=MPI.SUM)
    return np.sqrt(d / n)


def _forms(sw, V):
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    eta = sw.ufl_field("eta")
    a = eta * ufl.inner(ufl.grad(u), ufl.grad(v)) * sw.dx + u * v * sw.dx
    L = eta * v * sw.dx
    return a, L


def test_reassembly_after_relocation_without_recompiling():
    msh = mesh.create_unit_square(MPI.COMM_WORLD, 4, 4, mesh.CellType.quadrilateral)
    sw = Swarm.fill(msh, 6, seed=1)
    sw.add_field("eta")
    sw.fields["eta"][:] = 1.0 + sw.x[:, 0]
    V = fem.functionspace(msh, ("Lagrange", 2))
    a, L = _forms(sw, V)
    A_form, L_form = pform(a), pform(L)
    fem.assemble_matrix(A_form)
    n0 = jit.num_compilations()

    # move all particles randomly and relocate
    rng = np.random.default_rng(10 + MPI.COMM_WORLD.rank)
    sw.x[:] = np.clip(sw.x + 0.08 * (rng.random(sw.x.shape) - 0.5), 0.0, 1.0)
    sw.relocate()
    assert np.all(np.diff(sw.cell_offsets) > 0)

    # fresh build from the new positions: a new swarm at the same points
    sw2 = Swarm(msh, sw.x) if sw.num_global else None
    sw2.add_field("eta")
    # the new swarm sorts its particles itself: set the field from positions
    sw.fields["eta"][:] = 1.0 + sw.x[:, 0] ** 2
    sw2.fields["eta"][:] = 1.0 + sw2.x[:, 0] ** 2
    a2, L2 = _forms(sw2, V)
    assert _dense_norm_diff(A_form, pform(a2)) < 1e-12
    b1 = fem.assemble_vector(L_form)
    b1.scatter_reverse(dolfinx.la.InsertMode.add)
    b2 = fem.assemble_vector(pform(L2))
    b2.scatter_reverse(dolfinx.la.InsertMode.add)
    nl = V.dofmap.index_map.size_local
    err = MPI.COMM_WORLD.allreduce(float(np.sum((b1.array[:nl] - b2.array[:nl]) ** 2)), op=MPI.SUM)
    assert np.sqrt(err) < 1e-12
    # same signature: the second swarm's forms reuse the compiled modules
    assert jit.num_compilations() == n0


def test_two_swarms_share_one_module():
    msh = mesh.create_unit_square(MPI.COMM_WORLD, 3, 3)
    s1 = Swarm.fill(msh, 3, seed=1)
    s2 = Swarm.gauss(msh, 2)
    V = fem.functionspace(msh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    f1 = pform(u * v * s1.dx)
    n0 = jit.num_compilations()
    f2 = pform(u * v * s2.dx)
    assert jit.num_compilations() == n0
    assert f1.module is f2.module
    ref = fem.form(u * v * ufl.dx(metadata={"quadrature_degree": 2}))
    assert _dense_norm_diff(f2, ref) < 1e-12
    # the first form still integrates with its own swarm: total mass = area
    M1 = pform(fem.Constant(msh, 1.0) * s1.dx)
    assert np.isclose(MPI.COMM_WORLD.allreduce(fem.assemble_scalar(M1), op=MPI.SUM), 1.0)


def test_empty_cell_raises():
    msh = mesh.create_unit_square(MPI.COMM_WORLD, 3, 3)
    sw = Swarm.fill(msh, 2, seed=0)
    V = fem.functionspace(msh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    a = pform(u * v * sw.dx)
    # empty every owned cell whose index is 0 (rank-local cell 0 exists on all ranks)
    sw.remove(sw.cells == 0)
    with pytest.raises(ValueError, match="no particles"):
        fem.assemble_matrix(a)
    with pytest.raises(ValueError, match="local cells 0"):
        pform(u * v * sw.dx)


def test_population_control_is_applied():
    msh = mesh.create_unit_square(MPI.COMM_WORLD, 3, 3)
    sw = Swarm.fill(msh, 2, seed=0)
    V = fem.functionspace(msh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    a = pform(u * v * sw.dx)

    class Refill:
        def apply(self, swarm):
            counts = np.diff(swarm.cell_offsets)
            empty = np.flatnonzero(counts == 0)
            geom = swarm.mesh.geometry
            xs = [geom.x[geom.dofmaps[0][c]].mean(axis=0)[: geom.dim] for c in empty]
            swarm.add_particles(np.array(xs).reshape(-1, geom.dim))

    sw.remove(sw.cells == 0)  # every rank owns a local cell 0
    sw.population_control = Refill()
    # An assembly never runs population control (a collective) from inside a getter:
    # the empty cell is an error until a collective operation refills it.
    with pytest.raises(ValueError, match="have no particles"):
        fem.assemble_matrix(a)
    sw.population_control.apply(sw)
    A = fem.assemble_matrix(a)
    A.scatter_reverse()
    assert np.all(np.diff(sw.cell_offsets) > 0)
    # the mass matrix integrates 1 exactly with volume weights: sum of entries = |domain|
    total = msh.comm.allreduce(
        A.to_scipy().sum() if msh.comm.size == 1 else _owned_sum(A, V), op=MPI.SUM
    )
    assert abs(total - 1.0) < 1e-12


def _owned_sum(A, V) -> float:
    """Sum of the entries of the owned rows of a DOLFINx matrix."""
    n = V.dofmap.index_map.size_local * V.dofmap.index_map_bs
    return float(A.to_scipy()[:n].sum())


def test_linear_and_nonlinear_problem():
    msh = mesh.create_unit_square(MPI.COMM_WORLD, 4, 4)
    sw = Swarm.gauss(msh, 2)
    V = fem.functionspace(msh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    fdim = msh.topology.dim - 1
    facets = mesh.locate_entities_boundary(
        msh, fdim, lambda x: np.isclose(x[0], 0.0) | np.isclose(x[0], 1.0)
    )
    bc = fem.dirichletbc(0.0, fem.locate_dofs_topological(V, fdim, facets), V)
    a = ufl.inner(ufl.grad(u), ufl.grad(v)) * sw.dx
    L = fem.Constant(msh, 1.0) * v * sw.dx
    opts = {"ksp_type": "preonly", "pc_type": "lu"}
    problem = mpic_fenicsx.LinearProblem(
        a, L, bcs=[bc], petsc_options=opts, petsc_options_prefix="mpic_lp_"
    )
    uh = problem.solve()
    dxq = ufl.dx(metadata={"quadrature_degree": 2})
    ref = dolfinx.fem.petsc.LinearProblem(
        ufl.inner(ufl.grad(u), ufl.grad(v)) * dxq,
        fem.Constant(msh, 1.0) * v * dxq,
        bcs=[bc],
        petsc_options=opts,
        petsc_options_prefix="mpic_ref_",
    ).solve()
    assert np.allclose(uh.x.array, ref.x.array, rtol=0, atol=1e-12)

    # nonlinear: -div((1 + w^2) grad w) = 1 with a ufl.derivative Jacobian
    w = fem.Function(V)
    F = (1 + w**2) * ufl.inner(ufl.grad(w), ufl.grad(v)) * sw.dx - v * sw.dx
    nl_opts = {"snes_type": "newtonls", "snes_rtol": 1e-12, "snes_atol": 1e-12, **opts}
    problem = mpic_fenicsx.NonlinearProblem(
        F, w, bcs=[bc], petsc_options=nl_opts, petsc_options_prefix="mpic_nl_"
    )
    problem.solve()
    assert problem.solver.getConvergedReason() > 0
    w_ref = fem.Function(V)
    F_ref = (1 + w_ref**2) * ufl.inner(ufl.grad(w_ref), ufl.grad(v)) * dxq - v * dxq
    ref = dolfinx.fem.petsc.NonlinearProblem(
        F_ref, w_ref, bcs=[bc], petsc_options=nl_opts, petsc_options_prefix="mpic_nlref_"
    )
    ref.solve()
    assert np.allclose(w.x.array, w_ref.x.array, rtol=0, atol=1e-10)
    assert isinstance(PETSc.ScalarType(1.0), (float, np.floating))


def test_empty_cell_on_one_rank_raises_on_every_rank():
    from mpic_fenicsx import PopulationControl

    comm = MPI.COMM_WORLD
    msh = mesh.create_unit_square(comm, 4, 4)
    sw = Swarm.fill(msh, 3, seed=0)
    V = fem.functionspace(msh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    a = pform(u * v * sw.dx)
    sw.remove((sw.cells == 1) if comm.rank == 0 else np.zeros(sw.num_local, dtype=bool))
    # remove is local: a collective operation (here relocate) agrees on the new layout,
    # then every rank raises (no rank is left waiting in a collective), naming the count
    sw.relocate()
    with pytest.raises(ValueError, match="1 owned cell"):
        fem.assemble_matrix(a)
    # with the real population control attached, the next relocation refills the cell
    sw.population_control = PopulationControl(2, 6, seed=1)
    sw.relocate()
    A = fem.assemble_matrix(a)
    A.scatter_reverse()
    assert comm.allreduce(int(np.sum(np.diff(sw.cell_offsets) == 0))) == 0
    ref = fem.assemble_matrix(fem.form(u * v * ufl.dx))
    ref.scatter_reverse()
    # P1 mass with volume weights is not exact, but all cells contribute: the total mass is
    total = comm.allreduce(fem.assemble_scalar(pform(fem.Constant(msh, 1.0) * sw.dx)))
    assert np.isclose(total, 1.0)


def test_interior_facet_terms_with_particle_volume_terms():
    """A DG2 symmetric interior-penalty operator: the volume term at Gauss particles plus
    dS and ds terms, in one form, equals the same form with a Gauss dx, applied to a
    random vector (the two matrices may differ in their sparsity patterns) and as a
    functional; serial and on several ranks (interior facets shared between ranks)."""
    msh = mesh.create_unit_square(MPI.COMM_WORLD, 6, 5, ghost_mode=mesh.GhostMode.shared_facet)
    V = fem.functionspace(msh, ("DG", 2))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    sw = Swarm.gauss(msh, 2)
    n = ufl.FacetNormal(msh)
    h = ufl.CellDiameter(msh)
    alpha = 8.0

    def sipg(dxv):
        return (
            ufl.inner(ufl.grad(u), ufl.grad(v)) * dxv
            - ufl.inner(ufl.avg(ufl.grad(u)), ufl.jump(v, n)) * ufl.dS
            - ufl.inner(ufl.jump(u, n), ufl.avg(ufl.grad(v))) * ufl.dS
            + alpha / ufl.avg(h) * ufl.inner(ufl.jump(u, n), ufl.jump(v, n)) * ufl.dS
            + alpha / h * u * v * ufl.ds
        )

    Ap = dolfinx.fem.petsc.assemble_matrix(pform(sipg(sw.dx)))
    Ap.assemble()
    Ag = dolfinx.fem.petsc.assemble_matrix(fem.form(sipg(ufl.dx(degree=2))))
    Ag.assemble()
    x = Ap.createVecRight()
    w = fem.Function(V)
    w.interpolate(lambda X: np.sin(3 * X[0]) * np.cos(2 * X[1]) + X[0] ** 3)
    x.array[:] = w.x.array[: len(x.array)]
    y1, y2 = Ap.createVecLeft(), Ag.createVecLeft()
    Ap.mult(x, y1)
    Ag.mult(x, y2)
    y1.axpy(-1.0, y2)
    assert y2.norm() > 1.0
    assert y1.norm() < 1e-12 * y2.norm(), y1.norm() / y2.norm()
    # the rank-0 form: energy of w
    ep = MPI.COMM_WORLD.allreduce(
        fem.assemble_scalar(pform(ufl.replace(sipg(sw.dx), {u: w, v: w})))
    )
    eg = MPI.COMM_WORLD.allreduce(
        fem.assemble_scalar(fem.form(ufl.replace(sipg(ufl.dx(degree=2)), {u: w, v: w})))
    )
    assert abs(ep - eg) < 1e-12 * abs(eg)


def _poisson_problem(degree, per_cell, **kwargs):
    msh = mesh.create_unit_square(MPI.COMM_WORLD, 8, 8)
    sw = Swarm.fill(msh, per_cell, layout="regular")
    V = fem.functionspace(msh, ("Lagrange", degree))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    facets = mesh.locate_entities_boundary(msh, 1, lambda x: np.full(x.shape[1], True))
    bc = fem.dirichletbc(0.0, fem.locate_dofs_topological(V, 1, facets), V)
    opts = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}
    return mpic_fenicsx.LinearProblem(
        ufl.inner(ufl.grad(u), ufl.grad(v)) * sw.dx,
        fem.Constant(msh, 1.0) * v * sw.dx,
        bcs=[bc],
        petsc_options=opts,
        petsc_options_prefix=f"sing{degree}{per_cell}_",
        **kwargs,
    )


def test_linear_problem_refuses_a_singular_particle_stiffness():
    # one centroid particle per triangle: the P2 gradient has rank 2 of 5 in every cell,
    # the matrix is singular and MUMPS returns a "solution" of size 1e17 without an error
    with pytest.raises(RuntimeError, match=r"singular.*128 cell\(s\) hold fewer than 3"):
        _poisson_problem(2, 1).solve()
    # the result is still there for whoever asks for it
    uh = _poisson_problem(2, 1, residual_tol=None).solve()
    assert np.all(np.isfinite(uh.x.array))
    # P1 needs one point per cell: solved, and max u near the square's 0.0737
    uh = _poisson_problem(1, 1).solve()
    umax = MPI.COMM_WORLD.allreduce(float(np.abs(uh.x.array).max()), op=MPI.MAX)
    assert 0.06 < umax < 0.08
    # four particles per triangle suffice for P2
    uh = _poisson_problem(2, 4).solve()
    umax = MPI.COMM_WORLD.allreduce(float(np.abs(uh.x.array).max()), op=MPI.MAX)
    assert abs(umax - 0.0737) < 2e-3
    for bad in (0.0, -1.0, True, "1e-6"):
        with pytest.raises(ValueError, match="residual_tol must be a positive number"):
            _poisson_problem(1, 1, residual_tol=bad)
