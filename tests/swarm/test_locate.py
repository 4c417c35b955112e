"""Location against brute force, conservation through random moves with migration."""

from mpi4py import MPI

import numpy as np
import pytest

from mpic_fenicsx import Swarm
from mpic_fenicsx.meshes import box_mesh
from mpic_fenicsx.swarm.geometry import inside_reference_cell

CASES = [(c, d) for c in ["triangle", "quadrilateral", "tetrahedron", "hexahedron"] for d in (1, 2)]


def _bend(x):
    """Bends interior cells and keeps the unit square/cube as the domain."""
    y = x.copy()
    y[:, 0] += 0.15 * np.sin(np.pi * x[:, 1]) * x[:, 0] * (1 - x[:, 0])
    y[:, 1] += 0.1 * np.sin(np.pi * x[:, 0]) * x[:, 1] * (1 - x[:, 1])
    return y


def _mesh(comm, cell, degree):
    n = 4 if cell in ("triangle", "quadrilateral") else 2
    return box_mesh(comm, cell, n, degree, _bend if degree == 2 else None)


@pytest.mark.parametrize("cell,degree", CASES)
def test_location_matches_brute_force(cell, degree):
    comm = MPI.COMM_WORLD
    mesh = _mesh(comm, cell, degree)
    gdim = mesh.geometry.dim
    rng = np.random.default_rng(100 + comm.rank)
    pts = rng.uniform(-0.2, 1.2, size=(60, gdim))
    swarm = Swarm(mesh, pts, policy="remove")
    inside = np.all((pts >= 0) & (pts <= 1), axis=1)
    # The domain is exactly the unit box: every point inside it, and nothing else, is kept.
    assert swarm.num_global == comm.allreduce(int(inside.sum()))
    assert swarm.creation_counts.removed == comm.allreduce(int((~inside).sum()))
    # Each particle's cell contains it, judged by DOLFINx's own pull-back.
    cmap = mesh.geometry.cmaps[0]
    nodes = mesh.geometry.x[mesh.geometry.dofmaps[0]][:, :, :gdim]
    geom = swarm.locator.geom
    for p in range(swarm.num_local):
        c = swarm.cells[p]
        X = cmap.pull_back(swarm.x[p : p + 1], nodes[c], tol=1e-14, maxit=50)
        assert np.allclose(X, swarm.X[p], atol=1e-9)
    assert np.all(inside_reference_cell(geom.basix_cell, swarm.X, 1e-10))
    assert np.all(swarm.cells < mesh.topology.index_map(mesh.topology.dim).size_local)
    # Brute force: the number of owned cells containing each kept point, summed over ranks, is >= 1.
    allx = np.concatenate(comm.allgather(swarm.x))
    hits = np.zeros(len(allx), dtype=np.int64)
    nown = mesh.topology.index_map(mesh.topology.dim).size_local
    for c in range(nown):
        ok, _ = swarm.locator.test_pairs(allx, np.full(len(allx), c, dtype=np.int32))
        hits += ok
    total = np.empty_like(hits)
    comm.Allreduce(hits, total, op=MPI.SUM)
    assert np.all(total >= 1)


@pytest.mark.parametrize("cell", ["triangle", "tetrahedron", "quadrilateral"])
def test_conservation_through_random_moves(cell):
    comm = MPI.COMM_WORLD
    mesh = _mesh(comm, cell, 1)
    gdim = mesh.geometry.dim
    swarm = Swarm.fill(mesh, 2, seed=3)
    rng = np.random.default_rng(11)
    # Integer-valued fields: sums are exact whatever the summation order.
    swarm.add_field("a", value=0.0)[:] = np.floor(1000 * rng.random(swarm.num_local))
    swarm.add_field("v", shape=(2, 2), value=0.0)[:] = np.floor(
        100 * rng.random((swarm.num_local, 2, 2))
    )
    swarm.add_field("m", dtype=np.int32)[:] = swarm.ids % 7

    def snapshot():
        ids = np.concatenate(comm.allgather(swarm.ids))
        order = np.argsort(ids)
        vals = [np.concatenate(comm.allgather(swarm.fields[k]))[order] for k in ("a", "v", "m")]
        return ids[order], vals

    ids0, vals0 = snapshot()
    sums0 = [comm.allreduce(float(swarm.fields[k].sum())) for k in ("a", "v", "m")]
    n0 = swarm.num_global
    migrated = 0
    steps = 1000 if gdim == 2 else 300
    h = 1.0 / (4 if gdim == 2 else 2)
    for step in range(steps):
        r = np.random.default_rng([step, comm.rank])
        y = swarm.x + r.normal(0.0, 0.3 * h, swarm.x.shape)
        y = np.abs(y)
        y = np.where(y > 1.0, 2.0 - y, y)
        swarm.x[:] = y
        counts = swarm.relocate(policy="error")
        migrated += counts.migrated
    assert swarm.num_global == n0
    assert [comm.allreduce(float(swarm.fields[k].sum())) for k in ("a", "v", "m")] == sums0
    ids1, vals1 = snapshot()
    assert np.array_equal(ids0, ids1)
    for a, b in zip(vals0, vals1):
        assert np.array_equal(a, b)
    if comm.size > 1:
        assert migrated > 0
    geom = swarm.locator.geom
    assert np.allclose(geom.push_forward(swarm.cells, swarm.X), swarm.x, atol=1e-13)


def test_clamp_and_error_policies():
    comm = MPI.COMM_WORLD
    mesh = _mesh(comm, "triangle", 1)
    swarm = Swarm.fill(mesh, 3, seed=5)
    n0 = swarm.num_global
    right = swarm.x[:, 0] > 0.875
    nright = comm.allreduce(int(right.sum()))
    swarm.x[right, 0] += 0.2
    with pytest.raises(ValueError, match="outside the mesh"):
        swarm.relocate(policy="error")
    counts = swarm.relocate(policy="clamp")
    assert counts.clamped == nright and swarm.num_global == n0
    assert np.all(swarm.x[:, 0] <= 1.0 + 1e-12)
    assert comm.allreduce(int(np.sum(np.isclose(swarm.x[:, 0], 1.0)))) >= nright
    swarm.x[swarm.x[:, 1] > 0.875, 1] = 5.0
    nout = comm.allreduce(int(np.sum(swarm.x[:, 1] > 1)))
    counts = swarm.relocate(policy="remove")
    assert counts.removed == nout and swarm.num_global == n0 - nout
