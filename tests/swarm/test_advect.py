"""Runge-Kutta advection: accuracy, convergence order, Function vs callable, MPI."""

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest
from dolfinx import fem

from mpic_fenicsx.swarm import Swarm
from mpic_fenicsx.swarm.advect import advect

comm = MPI.COMM_WORLD


def gather_by_id(swarm, arr):
    """All values of a per-particle array on every rank, sorted by global id."""
    ids = np.concatenate(comm.allgather(swarm.ids))
    vals = np.concatenate(comm.allgather(arr))
    order = np.argsort(ids)
    return ids[order], vals[order]


def disk_swarm(mesh, r=0.3, n=12):
    """Particles on a polar grid in the disk of radius r around (0.5, 0.5), on rank 0."""
    if comm.rank == 0:
        rr, th = np.meshgrid(
            np.linspace(0.02, r, n), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)
        )
        pts = np.stack([0.5 + (rr * np.cos(th)).ravel(), 0.5 + (rr * np.sin(th)).ravel()], axis=1)
    else:
        pts = np.zeros((0, 2))
    return Swarm(mesh, pts)


def rotation(x, t):
    return 2 * np.pi * np.stack([-(x[:, 1] - 0.5), x[:, 0] - 0.5], axis=1)


def test_rigid_rotation_full_turn_returns_to_start():
    mesh = dolfinx.mesh.create_unit_square(comm, 8, 8)
    s = disk_swarm(mesh)
    ids0, x0 = gather_by_id(s, s.x)
    nsteps = 40
    migrated = 0
    for i in range(nsteps):
        c = s.advect(rotation, 1.0 / nsteps, order=4, t=i / nsteps)
        migrated += c.migrated
    ids1, x1 = gather_by_id(s, s.x)
    assert np.array_equal(ids0, ids1)
    err = np.abs(x1 - x0).max()
    # RK4 on a rotation: per-turn error ~ r (2 pi / N)^5 / 120 * N ~ 2e-6 here.
    assert err < 1e-5
    assert err > 1e-12  # the particles really moved and came back
    if comm.size > 1:
        assert migrated > 0
    # Cells and reference coordinates are consistent with the positions.
    xp = s.locator.geom.push_forward(s.cells, s.X)
    assert np.allclose(xp, s.x, atol=1e-12)
    assert np.all(s.cells < s.locator.num_owned)


def vortex(x, t, T=2.0):
    """LeVeque's single-vortex flow: nonlinear in space and time."""
    px, py = np.pi * x[:, 0], np.pi * x[:, 1]
    f = np.cos(np.pi * t / T)
    return np.stack(
        [-(np.sin(px) ** 2) * np.sin(2 * py) * f, np.sin(2 * px) * np.sin(py) ** 2 * f], axis=1
    )


def integrate(order, nsteps, T=0.6):
    mesh = dolfinx.mesh.create_unit_square(comm, 4, 4)
    s = disk_swarm(mesh, r=0.25, n=4)
    dt = T / nsteps
    for i in range(nsteps):
        s.advect(vortex, dt, order=order, t=i * dt)
    return gather_by_id(s, s.x)


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_order_of_convergence(order):
    ids_ref, x_ref = integrate(4, 240)
    steps = {1: [12, 24, 48], 2: [6, 12, 24], 3: [6, 12, 24], 4: [6, 12, 24]}[order]
    errs = []
    for n in steps:
        ids, x = integrate(order, n)
        assert np.array_equal(ids, ids_ref)
        errs.append(np.abs(x - x_ref).max())
    slopes = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(slopes - order) < 0.3), (errs, slopes)


def p2_velocity(x, t=0.0):
    """A velocity exactly representable in P2 (quadratic in x, y)."""
    X, Y = x[:, 0], x[:, 1]
    return np.stack([-(Y - 0.5) + 0.3 * X**2, (X - 0.5) - 0.4 * X * Y], axis=1)


@pytest.mark.parametrize(
    "cell_type", [dolfinx.mesh.CellType.triangle, dolfinx.mesh.CellType.quadrilateral]
)
def test_function_equals_callable(cell_type):
    mesh = dolfinx.mesh.create_unit_square(comm, 6, 5, cell_type=cell_type)
    V = fem.functionspace(mesh, ("Lagrange", 2, (2,)))
    u = fem.Function(V)
    u.interpolate(lambda x: p2_velocity(x[:2].T).T)
    a = disk_swarm(mesh, r=0.25, n=6)
    b = disk_swarm(mesh, r=0.25, n=6)
    for i in range(5):
        advect(a, u, 0.05, order=4)
        advect(b, p2_velocity, 0.05, order=4)
    ia, xa = gather_by_id(a, a.x)
    ib, xb = gather_by_id(b, b.x)
    assert np.array_equal(ia, ib)
    assert np.abs(xa - xb).max() < 1e-12
    assert (
        np.abs(xa - gather_by_id(disk_swarm(mesh, 0.25, 6), disk_swarm(mesh, 0.25, 6).x)[1]).max()
        > 0.05
    )


def test_function_large_step_stage_points_cross_ranks():
    """A step of several cells: RK stages leave the ghost layer and need the global route."""
    mesh = dolfinx.mesh.create_unit_square(comm, 12, 12)
    V = fem.functionspace(mesh, ("Lagrange", 1, (2,)))
    u = fem.Function(V)
    u.interpolate(lambda x: np.stack([-(x[1] - 0.5), x[0] - 0.5]) * 2 * np.pi)
    a = disk_swarm(mesh, r=0.3, n=8)
    b = disk_swarm(mesh, r=0.3, n=8)
    n0 = a.num_global
    for i in range(4):
        ca = advect(a, u, 0.25 / 4 * 2, order=4)  # an eighth of a turn per step
        advect(b, rotation, 0.25 / 4 * 2, order=4)
    assert a.num_global == n0 and ca.removed == 0
    ia, xa = gather_by_id(a, a.x)
    ib, xb = gather_by_id(b, b.x)
    assert np.array_equal(ia, ib)
    # P1 interpolates the linear rotation exactly: same path as the callable.
    assert np.abs(xa - xb).max() < 1e-12


def test_outside_stage_points_are_clamped_not_nan():
    mesh = dolfinx.mesh.create_unit_square(comm, 4, 4)
    V = fem.functionspace(mesh, ("Lagrange", 1, (2,)))
    u = fem.Function(V)
    u.interpolate(lambda x: np.stack([np.ones_like(x[0]), np.zeros_like(x[0])]))
    pts = np.array([[0.95, 0.5], [0.5, 0.5]]) if comm.rank == 0 else np.zeros((0, 2))
    s = Swarm(mesh, pts)
    c = advect(s, u, 0.2, order=4, policy="clamp")
    assert c.clamped == 1
    _, x = gather_by_id(s, s.x)
    assert np.all(np.isfinite(x))
    assert np.allclose(x, [[1.0, 0.5], [0.7, 0.5]])
    c = advect(s, u, 0.2, order=2, policy="remove")
    assert c.removed == 1 and s.num_global == 1


def test_particle_count_conserved_with_migration():
    mesh = dolfinx.mesh.create_unit_square(comm, 10, 10)
    s = Swarm.fill(mesh, 4, seed=3)
    s.add_field("tag", dtype=np.int32, value=0)
    s.fields["tag"][:] = (s.ids % 7).astype(np.int32)
    n0 = s.num_global
    migrated = 0
    for i in range(10):
        c = s.advect(vortex, 0.05, order=3, t=0.05 * i)
        migrated += c.migrated
        assert c.removed == 0
    assert s.num_global == n0
    ids, tag = gather_by_id(s, s.fields["tag"])
    assert np.array_equal(ids, np.arange(n0))
    assert np.array_equal(tag, (ids % 7).astype(np.int32))
    if comm.size > 1:
        assert migrated > 0


@pytest.mark.parametrize("bad", [0, 5, 2.0, "4", True])
def test_invalid_order(bad):
    mesh = dolfinx.mesh.create_unit_square(comm, 2, 2)
    s = Swarm.fill(mesh, 1)
    with pytest.raises(ValueError, match="order"):
        s.advect(rotation, 0.1, order=bad)


@pytest.mark.parametrize("bad", [0.0, -1.0, np.nan, np.inf, "x"])
def test_invalid_dt(bad):
    mesh = dolfinx.mesh.create_unit_square(comm, 2, 2)
    s = Swarm.fill(mesh, 1)
    with pytest.raises(ValueError, match="dt"):
        s.advect(rotation, bad)


def test_wrong_velocity_shape():
    mesh = dolfinx.mesh.create_unit_square(comm, 2, 2)
    s = Swarm.fill(mesh, 1)
    V = fem.functionspace(mesh, ("Lagrange", 1))
    with pytest.raises(ValueError, match="value size"):
        s.advect(fem.Function(V), 0.1)
    with pytest.raises(ValueError, match="shape"):
        s.advect(lambda x, t: np.zeros(len(x)), 0.1)
