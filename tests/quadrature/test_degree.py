"""The quadrature degree DOLFINx uses for a form, and Swarm.gauss(mesh, form=...)."""

from mpi4py import MPI

import basix
import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl

import mpic_fenicsx
from mpic_fenicsx import Swarm
from mpic_fenicsx.quadrature.degree import cell_quadrature_degree, quadrature_degrees

comm = MPI.COMM_WORLD
CT = dolfinx.mesh.CellType


def total(form):
    return comm.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(form)), op=MPI.SUM)


def poisson_forms(mesh):
    """DOLFINx's demo_poisson (v0.11): its source f, Neumann datum g and forms."""
    V = dolfinx.fem.functionspace(mesh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    x = ufl.SpatialCoordinate(mesh)
    f = 10 * ufl.exp(-((x[0] - 0.5) ** 2 + (x[1] - 0.5) ** 2) / 0.02)
    g = ufl.sin(5 * x[0])
    return V, u, v, f, g


def test_degrees_of_demo_poisson():
    mesh = dolfinx.mesh.create_unit_square(comm, 4, 4)
    _V, u, v, f, g = poisson_forms(mesh)
    a = ufl.inner(ufl.grad(u), ufl.grad(v)) * ufl.dx
    L = ufl.inner(f, v) * ufl.dx + ufl.inner(g, v) * ufl.ds
    assert quadrature_degrees(a) == {("cell", "otherwise"): [0]}
    # exp of a quadratic: 2 + 2, times the P1 test function
    assert quadrature_degrees(L) == {
        ("cell", "otherwise"): [5],
        ("exterior_facet", "otherwise"): [4],
    }
    assert cell_quadrature_degree([a, L]) == 5
    # the measure's degree wins over the estimate; integrals with it stay separate
    b = a + u * v * ufl.dx(degree=7)
    assert quadrature_degrees(b) == {("cell", "otherwise"): [0, 7]}


@pytest.mark.parametrize(
    "cell",
    [CT.triangle, CT.quadrilateral, CT.tetrahedron, CT.hexahedron],
)
def test_degree_is_the_one_dolfinx_uses(cell):
    # Oracle: DOLFINx's default rule and dx(degree=q) with the helper's q give the same
    # number; the next smaller rule does not (so q is not merely sufficient, it is the one).
    if cell in (CT.triangle, CT.quadrilateral):
        mesh = dolfinx.mesh.create_unit_square(comm, 3, 3, cell)
    else:
        mesh = dolfinx.mesh.create_unit_cube(comm, 2, 2, 2, cell)
    x = ufl.SpatialCoordinate(mesh)
    V = dolfinx.fem.functionspace(mesh, ("Lagrange", 2))
    w = dolfinx.fem.Function(V)
    w.interpolate(lambda y: np.cos(3 * y[0]) + y[1] ** 2)
    for integrand in (ufl.exp(x[0]) * w, ufl.sqrt(1 + w**2), ufl.sin(w) * x[1]):  # not polynomials
        q = cell_quadrature_degree(integrand * ufl.dx)
        default = total(integrand * ufl.dx)
        assert abs(total(integrand * ufl.dx(degree=q)) - default) <= 1e-15 * abs(default)
        lower = q - 1  # Gauss-Jacobi rules of degrees 2n - 2 and 2n - 1 are the same
        while len(basix.make_quadrature(mesh.basix_cell(), lower)[1]) == len(
            basix.make_quadrature(mesh.basix_cell(), q)[1]
        ):
            lower -= 1
        assert abs(total(integrand * ufl.dx(degree=lower)) - default) > 1e-12 * abs(default)


def solve_poisson(mesh, dx, compile_with_mpic):
    V, u, v, f, g = poisson_forms(mesh)
    facets = dolfinx.mesh.locate_entities_boundary(
        mesh, 1, lambda y: np.isclose(y[0], 0.0) | np.isclose(y[0], 2.0)
    )
    bc = dolfinx.fem.dirichletbc(0.0, dolfinx.fem.locate_dofs_topological(V, 1, facets), V)
    a = ufl.inner(ufl.grad(u), ufl.grad(v)) * dx
    L = ufl.inner(f, v) * dx + ufl.inner(g, v) * ufl.ds
    cls = mpic_fenicsx.LinearProblem if compile_with_mpic else dolfinx.fem.petsc.LinearProblem
    problem = cls(
        a, L, bcs=[bc], petsc_options_prefix="degree_poisson_",
        petsc_options={
            "ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"
        },
    )  # fmt: skip
    uh = problem.solve()
    return uh.x.array.copy()


def test_gauss_swarm_of_the_forms_degree_reproduces_demo_poisson():
    mesh = dolfinx.mesh.create_rectangle(comm, [[0.0, 0.0], [2.0, 1.0]], [16, 8], CT.triangle)
    ref = solve_poisson(mesh, ufl.dx, compile_with_mpic=False)
    _V, u, v, f, g = poisson_forms(mesh)
    a = ufl.inner(ufl.grad(u), ufl.grad(v)) * ufl.dx
    L = ufl.inner(f, v) * ufl.dx + ufl.inner(g, v) * ufl.ds
    swarm = Swarm.gauss(mesh, form=[a, L])
    assert swarm.num_global == 7 * mesh.topology.index_map(2).size_global  # basix's degree-5 rule
    got = solve_poisson(mesh, swarm.dx, compile_with_mpic=True)
    scale = comm.allreduce(np.abs(ref).max(), op=MPI.MAX)
    err = comm.allreduce(np.abs(got - ref).max(), op=MPI.MAX)
    assert err <= 1e-13 * scale
    # one degree less is visibly different: the round-off agreement is not vacuous
    swarm4 = Swarm.gauss(mesh, 4)
    low = solve_poisson(mesh, swarm4.dx, compile_with_mpic=True)
    assert comm.allreduce(np.abs(low - ref).max(), op=MPI.MAX) > 1e-9 * scale


def test_gauss_needs_one_of_degree_and_form():
    mesh = dolfinx.mesh.create_unit_square(comm, 2, 2)
    with pytest.raises(ValueError, match="exactly one of degree and form"):
        Swarm.gauss(mesh)
    with pytest.raises(ValueError, match="exactly one of degree and form"):
        Swarm.gauss(mesh, 2, form=ufl.SpatialCoordinate(mesh)[0] * ufl.dx(domain=mesh))
    with pytest.raises(TypeError, match=r"not a compiled dolfinx\.fem\.Form"):
        Swarm.gauss(
            mesh, form=dolfinx.fem.form(ufl.SpatialCoordinate(mesh)[0] * ufl.dx(domain=mesh))
        )
    with pytest.raises(ValueError, match="no cell"):
        Swarm.gauss(mesh, form=ufl.SpatialCoordinate(mesh)[0] * ufl.ds(domain=mesh))
