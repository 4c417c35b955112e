"""Compiled swarm loops against their numpy definitions."""

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest

from mpic_fenicsx import Swarm
from mpic_fenicsx.swarm.kernels import affine_walk, contract, lagrange_values
from mpic_fenicsx.swarm.locate import INSIDE_TOL, inside_reference_cell


@pytest.mark.parametrize("tdim", [2, 3])
def test_affine_walk_finds_the_containing_cell(tdim):
    comm = MPI.COMM_WORLD
    msh = (
        dolfinx.mesh.create_unit_square(comm, 8, 8)
        if tdim == 2
        else dolfinx.mesh.create_unit_cube(comm, 4, 4, 4)
    )
    sw = Swarm.fill(msh, 5, seed=2)
    loc = sw.locator
    geom = loc.geom
    rng = np.random.default_rng(comm.rank)
    x = sw.x + rng.normal(
        scale=0.15, size=sw.x.shape
    )  # some points several cells away, some outside
    cells, X = affine_walk(
        x, sw.cells, geom.K, geom.x0, loc.facet_a, loc.facet_b, loc.facet_nbr, INSIDE_TOL
    )
    found = cells >= 0
    assert found.mean() > 0.5
    # where it found a cell, the cell contains the point by the locator's rule, and X is its
    # pull-back
    assert np.all(inside_reference_cell(geom.basix_cell, X[found], INSIDE_TOL))
    assert np.allclose(X[found], geom.pull_back(cells[found], x[found]), atol=1e-13)
    # the full walk (kernel, then the fallbacks) agrees with the bounding-box search
    res = loc.walk(x, sw.cells)
    ref = loc.search(x, "local")
    both = (res.cells >= 0) & (ref.cells >= 0)
    assert np.array_equal(res.cells >= 0, ref.cells >= 0)
    same = res.cells[both] == ref.cells[both]
    # a point on a shared facet may be claimed by either neighbour: then both contain it
    assert np.all(
        inside_reference_cell(
            geom.basix_cell, geom.pull_back(ref.cells[both][~same], x[both][~same]), INSIDE_TOL
        )
    )


def test_contract_equals_gathered_sum():
    rng = np.random.default_rng(1)
    n, ndofs, bs, ncells = 1000, 6, 2, 50
    phi = rng.random((n, ndofs))
    cells = rng.integers(0, ncells, n).astype(np.int32)
    dofmap = rng.integers(0, 80, (ncells, ndofs)).astype(np.int32)
    u = rng.random(80 * bs)
    ref = np.einsum("pi,pib->pb", phi, u.reshape(-1, bs)[dofmap[cells]])
    assert np.allclose(contract(phi, cells, dofmap, u, bs), ref, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("tdim,degree,bs", [(2, 1, 1), (2, 2, 2), (3, 1, 3), (3, 2, 3), (2, 2, 1)])
def test_lagrange_values_equal_function_eval(tdim, degree, bs):
    import basix.ufl

    comm = MPI.COMM_WORLD
    msh = (
        dolfinx.mesh.create_unit_square(comm, 5, 4)
        if tdim == 2
        else dolfinx.mesh.create_unit_cube(comm, 3, 2, 2)
    )
    shape = (bs,) if bs > 1 else ()
    V = dolfinx.fem.functionspace(msh, ("Lagrange", degree, shape))
    u = dolfinx.fem.Function(V)
    rng = np.random.default_rng(3 + comm.rank)
    u.x.array[:] = rng.random(len(u.x.array))  # any dof values, ghosts included
    sw = Swarm.fill(msh, 7, seed=4)
    el = basix.ufl.element("Lagrange", msh.basix_cell(), degree)
    got = lagrange_values(el, sw.cells, sw.X, V.dofmap.list, u.x.array, bs)
    x3 = np.zeros((sw.num_local, 3))
    x3[:, :tdim] = sw.x
    ref = u.eval(x3, sw.cells).reshape(sw.num_local, bs)
    assert got.shape == (sw.num_local, bs)
    assert np.allclose(got, ref, rtol=1e-12, atol=1e-12)


def test_cell_id_order_equals_lexsort():
    from mpic_fenicsx.swarm.kernels import cell_id_order

    rng = np.random.default_rng(5)
    ncells, n = 40, 2000
    ids = rng.permutation(10 * n)[:n].astype(np.int64)
    cells = rng.integers(0, ncells - 3, n).astype(np.int32)  # the last cells are empty
    order, offsets = cell_id_order(cells, ids, ncells)
    assert np.array_equal(order, np.lexsort((ids, cells)))
    assert np.array_equal(
        offsets, np.concatenate([[0], np.cumsum(np.bincount(cells, minlength=ncells))])
    )
    assert cell_id_order(np.array([0, ncells], np.int32), np.array([1, 2]), ncells) is None
    assert cell_id_order(np.array([-1], np.int32), np.array([1]), ncells) is None
    o, off = cell_id_order(np.zeros(0, np.int32), np.zeros(0, np.int64), 3)
    assert len(o) == 0 and np.array_equal(off, [0, 0, 0, 0])


@pytest.mark.parametrize("tdim", [2, 3])
def test_affine_push_forward_is_the_numpy_form_bitwise(tdim):
    from mpic_fenicsx.swarm.kernels import affine_push_forward

    comm = MPI.COMM_WORLD
    msh = (
        dolfinx.mesh.create_unit_square(comm, 5, 3)
        if tdim == 2
        else dolfinx.mesh.create_unit_cube(comm, 3, 2, 2)
    )
    sw = Swarm.fill(msh, 6, seed=1)
    geom = sw.locator.geom
    J, x0 = geom.J, geom.x0
    ref = np.take(J[:, :, 0], sw.cells, axis=0) * sw.X[:, 0:1]
    for j in range(1, tdim):
        ref += np.take(J[:, :, j], sw.cells, axis=0) * sw.X[:, j : j + 1]
    ref += np.take(x0, sw.cells, axis=0)
    got = affine_push_forward(sw.cells, sw.X, J, x0)
    assert np.array_equal(got, ref)
    assert np.allclose(got, sw.x, atol=1e-14)
