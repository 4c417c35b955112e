"""Particles to mesh (L2 projection by particle quadrature) and mesh to particles."""

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest
import ufl

from mpic_fenicsx.swarm import Swarm
from mpic_fenicsx.swarm.transfer import interpolate, project

comm = MPI.COMM_WORLD


def poly2(x):
    """A quadratic in x, y (in P2, not in P1)."""
    return 1.0 + x[0] - 2.0 * x[1] + 3.0 * x[0] ** 2 - x[0] * x[1] + 0.5 * x[1] ** 2


def max_err(u, exact) -> float:
    w = dolfinx.fem.Function(u.function_space)
    w.interpolate(exact)
    n = u.function_space.dofmap.index_map.size_local * u.function_space.dofmap.index_map_bs
    return comm.allreduce(float(np.abs(u.x.array[:n] - w.x.array[:n]).max(initial=0.0)), op=MPI.MAX)


@pytest.fixture(scope="module")
def mesh():
    return dolfinx.mesh.create_unit_square(comm, 5, 4)


@pytest.mark.parametrize("scheme", ["volume", "voronoi"])
def test_particle_mass_reproduces_a_function_of_the_space(mesh, scheme):
    """mass='particles': a P2 function sampled at random particles comes back to
    round-off, whatever the weights (the least-squares fit is exact)."""
    s = Swarm.fill(mesh, 12, seed=3)
    s.set_weights(scheme)
    s.add_field("f")
    s.fields["f"][:] = poly2(s.x.T)
    V = dolfinx.fem.functionspace(mesh, ("Lagrange", 2))
    u = project(s, "f", V)
    assert max_err(u, poly2) < 1e-11
    # the same through a UFL expression, and the Swarm method
    x = ufl.SpatialCoordinate(mesh)
    assert max_err(s.project(poly2(x), V), poly2) < 1e-11


def test_vector_projection_on_quadrilaterals():
    msh = dolfinx.mesh.create_unit_square(comm, 4, 3, cell_type=dolfinx.mesh.CellType.quadrilateral)
    s = Swarm.fill(msh, 9, seed=5)
    s.add_field("v", shape=(2,))
    s.fields["v"][:] = np.stack([s.x[:, 0] * s.x[:, 1] - 2.0, 3.0 * s.x[:, 1] + s.x[:, 0]], axis=1)
    V = dolfinx.fem.functionspace(msh, ("Lagrange", 1, (2,)))  # Q1 holds x*y
    u = project(s, "v", V)
    assert max_err(u, lambda x: np.stack([x[0] * x[1] - 2.0, 3.0 * x[1] + x[0]])) < 1e-11


def test_gauss_mass_exact_only_with_exact_weights(mesh):
    """mass='gauss': exact with Gauss particles (weights exact for the P2 x P2
    integrand), not with volume weights at random particles."""
    V = dolfinx.fem.functionspace(mesh, ("Lagrange", 2))
    x = ufl.SpatialCoordinate(mesh)
    g = Swarm.gauss(mesh, 4)
    assert max_err(project(g, poly2(x), V, mass="gauss"), poly2) < 1e-11
    s = Swarm.fill(mesh, 12, seed=3)
    s.set_weights("volume")
    assert max_err(project(s, poly2(x), V, mass="gauss"), poly2) > 1e-3


def test_singular_particle_mass_raises_and_gauss_mass_works(mesh):
    """Two particles per cell cannot fit DG1 (3 dofs per triangle)."""
    s = Swarm.fill(mesh, 2, seed=1)
    s.add_field("f", value=2.5)
    V = dolfinx.fem.functionspace(mesh, ("DG", 1))
    with pytest.raises(ValueError, match="singular"):
        project(s, "f", V)
    u = project(s, "f", V, mass="gauss")
    # V holds the constants, so the integral of u is the particle integral of f
    integral = comm.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(u * ufl.dx)))
    assert np.isclose(integral, comm.allreduce(float((2.5 * s.weights).sum())), rtol=1e-13, atol=0)
    assert np.isclose(integral, 2.5, rtol=1e-13)


def test_project_bad_input(mesh):
    s = Swarm.fill(mesh, 6, seed=1)
    s.add_field("v", shape=(2,))
    V = dolfinx.fem.functionspace(mesh, ("Lagrange", 1))
    with pytest.raises(ValueError, match=r"f has shape \(2,\), V has value shape \(\)"):
        project(s, "v", V)
    with pytest.raises(ValueError, match="unknown mass='lumped'"):
        project(s, "v", V, mass="lumped")
    with pytest.raises(ValueError, match="no particle field 'w'"):
        project(s, "w", V)
    other = dolfinx.fem.functionspace(dolfinx.mesh.create_unit_square(comm, 2, 2), ("Lagrange", 1))
    with pytest.raises(ValueError, match="another mesh"):
        project(s, "v", other)


def test_interpolate_p2_function_matches_analytic_values():
    msh = dolfinx.mesh.create_unit_square(comm, 4, 4)
    s = Swarm.fill(msh, 7, seed=2)
    V = dolfinx.fem.functionspace(msh, ("Lagrange", 2))
    u = dolfinx.fem.Function(V)
    u.interpolate(poly2)
    vals = interpolate(s, u, "u")
    assert vals is s.fields["u"] and vals.shape == (s.num_local,)
    assert np.allclose(vals, poly2(s.x.T), rtol=0, atol=1e-13)
    # a vector P2 function and the Swarm method; an existing field is overwritten
    W = dolfinx.fem.functionspace(msh, ("Lagrange", 2, (2,)))
    w = dolfinx.fem.Function(W)
    w.interpolate(lambda x: np.stack([poly2(x), x[0] * x[1]]))
    s.add_field("w", shape=(2,), value=7.0)
    got = s.interpolate(w, "w")
    assert np.allclose(
        got, np.stack([poly2(s.x.T), s.x[:, 0] * s.x[:, 1]], axis=1), rtol=0, atol=1e-13
    )
    # the gradient (a UFL expression) of the P2 function is exact too
    s.interpolate(ufl.grad(u), "du")
    gx = 1.0 + 6.0 * s.x[:, 0] - s.x[:, 1]
    gy = -2.0 - s.x[:, 0] + s.x[:, 1]
    assert np.allclose(s.fields["du"], np.stack([gx, gy], axis=1), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match=r"field 'w' is float64 with per-particle shape \(2,\)"):
        s.interpolate(u, "w")


def test_project_then_interpolate_roundtrip(mesh):
    """Particles -> P2 -> particles gives back particle values of a P2 function."""
    s = Swarm.fill(mesh, 10, seed=8)
    s.add_field("f")
    s.fields["f"][:] = poly2(s.x.T)
    V = dolfinx.fem.functionspace(mesh, ("Lagrange", 2))
    s.interpolate(s.project("f", V), "g")
    assert np.allclose(s.fields["g"], s.fields["f"], rtol=0, atol=1e-11)
