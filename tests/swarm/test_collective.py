"""An error in a collective swarm operation is every rank's error, and changes nothing.

The bad input is given to one rank only (the last); every rank must raise the same
exception type, and the swarm must be exactly as it was before the call.
"""

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest
from dolfinx import fem

from mpic_fenicsx import Swarm
from mpic_fenicsx.swarm import PopulationControl
from mpic_fenicsx.swarm import population as population_module

comm = MPI.COMM_WORLD
BAD = comm.size - 1


def snapshot(s: Swarm) -> dict:
    """Everything a failed call must leave as it was (copies)."""
    return {
        "x": s.x.copy(),
        "cells": s.cells.copy(),
        "X": s.X.copy(),
        "ids": s.ids.copy(),
        "offsets": s.cell_offsets.copy(),
        "fields": {k: v.copy() for k, v in s.fields.items()},
        "version": s.version,
        "next_id": s._next_id,
    }


def assert_unchanged(s: Swarm, snap: dict) -> None:
    assert s.version == snap["version"]
    assert s._next_id == snap["next_id"]
    for k in ("x", "cells", "X", "ids", "offsets"):
        assert np.array_equal(getattr(s, "cell_offsets" if k == "offsets" else k), snap[k]), k
    assert sorted(s.fields) == sorted(snap["fields"])
    for k, v in snap["fields"].items():
        assert np.array_equal(s.fields[k], v), k


def named(info) -> None:
    """The agreed message names the failing rank (on more than one rank)."""
    if comm.size > 1:
        assert f"rank(s) {BAD} of {comm.size}" in str(info.value)


def swarm_with_fields(n=6, per_cell=3):
    mesh = dolfinx.mesh.create_unit_square(comm, n, n)
    s = Swarm.fill(mesh, per_cell, seed=2)
    s.add_field("a", value=0.0)[:] = s.ids * 0.5
    s.add_field("m", dtype=np.int32)[:] = s.ids % 5
    return s


def rotation(x, t):
    return 2 * np.pi * np.stack([-(x[:, 1] - 0.5), x[:, 0] - 0.5], axis=1)


@pytest.mark.parametrize("order", [1, 2, 4])
def test_nan_velocity_callable_on_one_rank(order):
    s = swarm_with_fields()
    snap = snapshot(s)

    def u(x, t):
        v = rotation(x, t)
        if comm.rank == BAD and len(v):
            v[len(v) // 2] = np.nan
        return v

    with pytest.raises(ValueError, match="non-finite velocity") as info:
        s.advect(u, 0.01, order=order)
    named(info)
    assert_unchanged(s, snap)
    # The same swarm advects normally afterwards, and moves.
    c = s.advect(rotation, 0.01, order=order)
    assert s.version == snap["version"] + 1
    assert c.moved > 0 and c.removed > 0  # the corners of the square rotate out
    assert s.num_global == comm.allreduce(len(snap["ids"])) - c.removed


def test_nan_velocity_function_on_one_rank():
    """A NaN dof on one rank (not scattered): only that rank sees it; all raise."""
    s = swarm_with_fields()
    V = fem.functionspace(s.mesh, ("Lagrange", 2, (2,)))
    u = fem.Function(V)
    u.interpolate(lambda x: np.stack([-(x[1] - 0.5), x[0] - 0.5]))
    if comm.rank == BAD and s.num_local:
        dof = V.dofmap.cell_dofs(int(s.cells[0]))[0]
        u.x.array[2 * dof] = np.nan
    snap = snapshot(s)
    with pytest.raises(ValueError, match="non-finite velocity") as info:
        s.advect(u, 0.01, order=2)
    named(info)
    assert_unchanged(s, snap)


def test_callable_raising_on_one_rank():
    s = swarm_with_fields()
    snap = snapshot(s)

    def u(x, t):
        if comm.rank == BAD and t > 0.0:  # fails in the second stage only
            raise KeyError("no velocity here")
        return rotation(x, t)

    with pytest.raises(KeyError, match="no velocity here") as info:
        s.advect(u, 0.01, order=2)
    named(info)
    assert_unchanged(s, snap)


def test_outside_with_policy_error_on_one_rank():
    s = swarm_with_fields()
    if comm.rank == BAD:
        s.x[0] = [1.5, 0.25]
    snap = snapshot(s)
    with pytest.raises(
        ValueError, match=r"outside the mesh, e.g. at position \[1\.5, 0\.25\]"
    ) as info:
        s.relocate(policy="error")
    named(info)
    assert_unchanged(s, snap)
    # The same particle is removed (and counted) with policy="remove".
    n0 = s.num_global
    c = s.relocate(policy="remove")
    assert c.removed == 1 and s.num_global == n0 - 1 and s.removed_total == 1


def test_advect_out_of_domain_with_policy_error_on_one_rank():
    s = swarm_with_fields()
    snap = snapshot(s)
    pid = int(s.ids[0]) if comm.rank == BAD and s.num_local else -1
    pid = comm.allreduce(pid, op=MPI.MAX)

    def u(x, t):
        v = np.zeros_like(x)
        v[:, 0] = 10.0 * (s.ids == pid)  # only one particle (on the last rank) moves
        return v

    with pytest.raises(ValueError, match="outside the mesh") as info:
        s.advect(u, 0.5, order=1, policy="error")
    named(info)
    assert_unchanged(s, snap)


def test_nonfinite_positions_on_one_rank():
    s = swarm_with_fields()
    snap0 = snapshot(s)
    if comm.rank == BAD and s.num_local:
        s.x[-1] = [np.inf, 0.5]
    snap = snapshot(s)
    with pytest.raises(ValueError, match="non-finite") as info:
        s.relocate()
    named(info)
    assert_unchanged(s, snap)
    s.x[:] = snap0["x"]
    assert_unchanged(s, snap0)
    pts = np.array([[0.5, np.nan]]) if comm.rank == BAD else np.array([[0.5, 0.5]])
    with pytest.raises(ValueError, match="non-finite") as info:
        Swarm(s.mesh, pts)
    named(info)
    with pytest.raises(ValueError, match="non-finite") as info:
        s.add_particles(pts)
    named(info)
    assert_unchanged(s, snap0)
    # A field value of the wrong shape on one rank: nothing added anywhere.
    good = np.array([[0.5, 0.5]])
    vals = np.zeros(2 if comm.rank == BAD else 1)
    with pytest.raises(ValueError, match="needs shape") as info:
        s.add_particles(good, a=vals)
    named(info)
    assert_unchanged(s, snap0)
    s.add_particles(good, a=np.full(1, 7.0))
    assert s.num_global == comm.allreduce(len(snap0["ids"])) + comm.size


def test_population_control_failure_on_one_rank(monkeypatch):
    s = swarm_with_fields(per_cell=2)
    control = PopulationControl(3, 6, seed=1).attach(s)
    # Empty some cells everywhere, so that injection (with a nearest-donor search) runs.
    s.remove(np.isin(s.cells, np.arange(0, s.locator.num_owned, 3)))
    nearest = population_module._nearest

    def failing(*args, **kwargs):
        if comm.rank == BAD:
            raise FloatingPointError("donor search failed")
        return nearest(*args, **kwargs)

    monkeypatch.setattr(population_module, "_nearest", failing)
    snap = snapshot(s)
    calls, totals = control.calls, dict(control.totals)
    with pytest.raises(FloatingPointError, match="donor search failed") as info:
        s.relocate()
    named(info)
    assert_unchanged(s, snap)
    assert control.calls == calls and control.totals == totals
    with pytest.raises(FloatingPointError, match="donor search failed"):
        control.apply(s)
    assert_unchanged(s, snap)
    assert control.calls == calls and control.totals == totals
    # Without the failure the same relocation fills every cell to the minimum.
    monkeypatch.setattr(population_module, "_nearest", nearest)
    s.relocate()
    assert np.all(s.particles_per_cell >= 3)
    assert s.version == snap["version"] + 1
    assert (
        control.calls == calls + 1
        and control.totals["split"] > 0
        and control.totals["injected"] > 0
    )


def test_global_search_failure_on_one_rank():
    """An error of the owner's evaluation inside the global search is raised everywhere."""
    mesh = dolfinx.mesh.create_unit_square(comm, 6, 6)
    s = Swarm.fill(mesh, 1)
    loc = s.locator
    # Points spread over the whole square, given by every rank: most are off-rank.
    g = np.linspace(0.05, 0.95, 5)
    pts = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)

    def evaluate(cells, X):
        if comm.rank == BAD and len(cells):
            raise ArithmeticError("evaluation failed")
        return X[:, :1] * 0 + 1.0

    if comm.size == 1:
        hits = loc.locate_global(pts, evaluate=evaluate, value_template=np.zeros((0, 1)))
        assert np.all(hits.owner == -1)  # one rank: the local search was complete
        return
    with pytest.raises(ArithmeticError, match="evaluation failed") as info:
        loc.locate_global(
            pts, evaluate=evaluate, value_template=np.zeros((0, 1)), what="the search"
        )
    named(info)
    assert "the search failed" in str(info.value)
    # Without the failure each point another rank owns is answered by the lowest such rank.
    hits = loc.locate_global(
        pts, evaluate=lambda c, X: np.ones((len(c), 1)), value_template=np.zeros((0, 1))
    )
    owned = np.array(comm.allgather(loc.search(pts, "owned").cells >= 0))  # (size, npts)
    assert np.all(owned.any(axis=0))
    others = owned.copy()
    others[comm.rank] = False
    want = np.where(others.any(axis=0), np.argmax(others, axis=0), -1)
    assert np.array_equal(hits.owner, want)
    assert np.all(hits.values[want >= 0] == 1.0)
    assert np.all(hits.gcell[want >= 0] >= 0)


def test_fields_differing_between_ranks_raise_everywhere():
    s = swarm_with_fields()
    if comm.rank == BAD:
        s.add_field("only_here", value=1.0)
    snap = snapshot(s)
    if comm.size == 1:
        s.relocate()  # one rank: nothing to differ from
        return
    with pytest.raises(ValueError, match="different particle fields") as info:
        s.relocate()
    assert "only_here" in str(info.value)
    assert_unchanged(s, snap)
    if comm.rank == BAD:
        s.remove_field("only_here")
    s.relocate()


def test_local_operations_do_not_communicate():
    """remove, add_field and remove_field on one rank alone (a hang would time out)."""
    s = swarm_with_fields()
    n0 = s.num_global
    k = 0
    if comm.rank == BAD:
        k = s.remove(s.ids % 4 == 0)
        s.add_field("tmp", shape=(2,), value=1.0)
        _ = s.fields["tmp"].sum()
        s.remove_field("tmp")
        assert s.removed_total == 0  # counted at the next collective operation
    k = comm.allreduce(k)
    assert k > 0
    assert s.num_global == n0 - k
    assert s.removed_total == k
    c = s.relocate()
    assert c.removed == 0 and s.removed_total == k


def test_one_version_step_per_relocation_with_population_control():
    s = swarm_with_fields(per_cell=2)
    PopulationControl(3, 4, seed=0).attach(s)
    v = s.version
    s.advect(rotation, 0.02, order=2)
    assert s.version == v + 1
    assert np.all(s.particles_per_cell >= 3) and np.all(s.particles_per_cell <= 4)
