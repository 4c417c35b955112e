"""swarm.evaluate: UFL expressions at the particles."""

from mpi4py import MPI

import basix
import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh

from mpic_fenicsx import Swarm


def _mesh(cellname):
    ct = mesh.CellType[cellname]
    if cellname in ("triangle", "quadrilateral"):
        msh = mesh.create_unit_square(MPI.COMM_WORLD, 3, 3, ct)
    else:
        msh = mesh.create_unit_cube(MPI.COMM_WORLD, 2, 2, 2, ct)
    x = msh.geometry.x
    tdim = msh.topology.dim
    b = np.prod([np.sin(np.pi * x[:, i]) for i in range(tdim)], axis=0)
    x[:, 0] += 0.04 * b  # non-affine quadrilaterals/hexahedra
    return msh


def _u(msh):
    V = fem.functionspace(msh, ("Lagrange", 2))
    u = fem.Function(V)
    u.interpolate(lambda x: np.sin(3 * x[0]) * x[1] ** 2 + x[0] * x[-1])
    return u


@pytest.mark.parametrize("cellname", ["triangle", "quadrilateral", "tetrahedron", "hexahedron"])
def test_function_values_match_eval(cellname):
    msh = _mesh(cellname)
    sw = Swarm.fill(msh, 4, seed=3)
    u = _u(msh)
    vals = sw.evaluate(u)
    assert vals.shape == (sw.num_local,)
    x3 = np.zeros((sw.num_local, 3))
    x3[:, : msh.geometry.dim] = sw.x
    ref = u.eval(x3, sw.cells)[:, 0] if sw.num_local else np.zeros(0)
    assert np.allclose(vals, ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("cellname", ["triangle", "quadrilateral", "tetrahedron", "hexahedron"])
def test_gradient_matches_dolfinx_expression(cellname):
    """Gauss swarm: grad(u) at the particles equals dolfinx.fem.Expression at the
    same reference points in every cell."""
    msh = _mesh(cellname)
    q = 2
    sw = Swarm.gauss(msh, q)
    u = _u(msh)
    g = sw.evaluate(ufl.grad(u))
    gdim = msh.geometry.dim
    assert g.shape == (sw.num_local, gdim)
    pts, _ = basix.make_quadrature(basix.CellType[cellname], q)
    nown = msh.topology.index_map(msh.topology.dim).size_local
    e = fem.Expression(ufl.grad(u), pts)
    ref = e.eval(msh, np.arange(nown, dtype=np.int32)).reshape(nown * len(pts), gdim)
    assert np.allclose(g, ref, rtol=0, atol=1e-12)
    # and a composite expression with a Constant and the cell size
    k = fem.Constant(msh, 1.5)
    h = ufl.CellDiameter(msh)
    vals = sw.evaluate(k * u**2 + ufl.inner(ufl.grad(u), ufl.grad(u)) * h)
    e2 = fem.Expression(k * u**2 + ufl.inner(ufl.grad(u), ufl.grad(u)) * h, pts)
    ref2 = e2.eval(msh, np.arange(nown, dtype=np.int32)).reshape(-1)
    assert np.allclose(vals, ref2, rtol=1e-13, atol=1e-13)


def test_gradient_exact_for_quadratic():
    msh = mesh.create_unit_square(MPI.COMM_WORLD, 3, 2)
    sw = Swarm.fill(msh, 5, seed=7)
    V = fem.functionspace(msh, ("Lagrange", 2))
    u = fem.Function(V)
    u.interpolate(lambda x: x[0] ** 2 + 3 * x[0] * x[1] - x[1] ** 2)
    g = sw.evaluate(ufl.grad(u))
    x = sw.x
    ex = np.stack([2 * x[:, 0] + 3 * x[:, 1], 3 * x[:, 0] - 2 * x[:, 1]], axis=1)
    assert np.allclose(g, ex, rtol=0, atol=1e-12)


def test_particle_fields_and_coordinates():
    msh = _mesh("quadrilateral")
    sw = Swarm.fill(msh, 3, seed=2)
    rng = np.random.default_rng(MPI.COMM_WORLD.rank)
    sw.add_field("T", shape=(2, 3))
    sw.fields["T"][:] = rng.random((sw.num_local, 2, 3))
    sw.add_field("phi")
    sw.fields["phi"][:] = rng.random(sw.num_local)
    sw.add_field("mat", dtype=np.int32)
    sw.fields["mat"][:] = rng.integers(0, 5, sw.num_local)
    assert np.array_equal(sw.evaluate(sw.ufl_field("T")), sw.fields["T"])
    assert np.array_equal(sw.evaluate(sw.ufl_field("phi")), sw.fields["phi"])
    assert np.array_equal(sw.evaluate(sw.ufl_field("mat")), sw.fields["mat"].astype(float))
    assert np.allclose(sw.evaluate(ufl.SpatialCoordinate(msh)), sw.x, rtol=0, atol=1e-14)
    # mixed: field times function
    u = _u(msh)
    vals = sw.evaluate(sw.ufl_field("phi") * u + 2.0)
    assert np.allclose(vals, sw.fields["phi"] * sw.evaluate(u) + 2.0, rtol=0, atol=1e-14)
    # values follow in-place edits of a field without any rebinding
    sw.fields["phi"][:] += 1.0
    assert np.array_equal(sw.evaluate(sw.ufl_field("phi")), sw.fields["phi"])
    # and relocation
    sw.x[:] = np.clip(sw.x + 0.05, 0.0, 1.0)
    sw.relocate()
    assert np.allclose(sw.evaluate(ufl.SpatialCoordinate(msh)), sw.x, rtol=0, atol=1e-14)
    assert np.array_equal(sw.evaluate(sw.ufl_field("T")), sw.fields["T"])
