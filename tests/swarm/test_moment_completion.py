"""Moment completion: every cell's moment:k fit feasible, exact moments, rank independence."""

import warnings

from mpi4py import MPI

import basix
import dolfinx
import numpy as np
import pytest

from mpic_fenicsx.quadrature import weights as W
from mpic_fenicsx.swarm import Swarm
from mpic_fenicsx.swarm.population import PopulationControl

comm = MPI.COMM_WORLD


def sparse_swarm(c, tdim, k):
    """Few random particles per cell: many cells cannot carry moment:k weights."""
    mesh = (
        dolfinx.mesh.create_unit_square(c, 6, 5)
        if tdim == 2
        else dolfinx.mesh.create_unit_cube(c, 3, 2, 2)
    )
    s = Swarm.fill(mesh, {(2, 2): 7, (2, 3): 12, (3, 2): 11}[(tdim, k)], seed=3)
    s.add_field("mat", dtype=np.int32, value=0)
    s.add_field("a", shape=(2,))
    s.fields["mat"][:] = (s.ids % 3).astype(np.int32)
    s.fields["a"][:] = np.stack([s.ids * 0.25, s.x[:, 0]], axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        s.set_weights(f"moment:{k}")
    return s


def global_fallbacks(s):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return comm.allreduce(int(W.moment_weights(s, int(W.weight_scheme(s).split(":")[1]))[1]))


@pytest.mark.parametrize("tdim,k", [(2, 2), (2, 3), (3, 2)])
def test_completed_cells_integrate_degree_k_exactly(tdim, k):
    s = sparse_swarm(comm, tdim, k)
    before = global_fallbacks(s)
    assert before > 0  # the test means something: fits fail without completion
    counts = PopulationControl(1, 10**4, seed=5, complete_moments=True).apply(s)
    assert (
        counts["completed"] > 0 and counts["split"] == counts["deleted"] == counts["injected"] == 0
    )
    assert global_fallbacks(s) == 0
    # Every cell integrates every monomial of degree <= k exactly.
    w = W.physical_weights(s)
    geom = s.locator.geom
    pts, wts = basix.make_quadrature(geom.basix_cell, k + 1)
    nown = s.locator.num_owned
    cells = np.repeat(np.arange(nown, dtype=np.int32), len(pts))
    xq = geom.push_forward(cells, np.tile(pts, (nown, 1))).reshape(nown, len(pts), -1)
    dv = geom.detJ[:nown, None] * wts[None, :]
    for e in [
        (i, j, m)
        for i in range(k + 1)
        for j in range(k + 1)
        for m in range(k + 1)
        if i + j + m <= k
    ]:
        e = e[:tdim] if tdim == 3 or e[2] == 0 else None
        if e is None:
            continue
        f = lambda x: np.prod(x[..., :tdim] ** np.array(e), axis=-1)  # noqa: E731
        exact = (f(xq) * dv).sum(axis=1)
        got = np.bincount(s.cells, weights=w * f(s.x), minlength=nown)
        assert np.allclose(got, exact, rtol=0, atol=1e-12 * geom.detJ[:nown].max())


def test_new_particles_copy_the_nearest_particle_of_their_cell():
    s = sparse_swarm(comm, 2, 2)
    ids0, x0, cells0 = s.ids.copy(), s.x.copy(), s.cells.copy()
    mat0, a0 = s.fields["mat"].copy(), s.fields["a"].copy()
    PopulationControl(1, 10**4, seed=5, complete_moments=True).apply(s)
    new = ~np.isin(s.ids, ids0)
    assert comm.allreduce(int(new.sum())) > 0
    assert len(ids0) == 0 or s.ids[new].min() > ids0.max()
    for i in np.flatnonzero(new):
        mine = np.flatnonzero(cells0 == s.cells[i])
        d = np.sum((x0[mine] - s.x[i]) ** 2, axis=1)
        best = mine[np.lexsort((ids0[mine], d))[0]]
        assert s.fields["mat"][i] == mat0[best]
        assert np.array_equal(s.fields["a"][i], a0[best])
    # the survivors are untouched
    old = np.flatnonzero(~new)
    o = np.searchsorted(ids0, s.ids[old]) if np.all(np.diff(ids0) > 0) else None
    if o is not None:
        assert np.array_equal(s.x[old], x0[o])


def test_completion_is_rank_independent():
    def gathered(s, c):
        parts = [s.ids, s.x, s.fields["mat"].astype(float)]
        allp = [np.concatenate(c.allgather(p)) for p in parts]
        o = np.argsort(allp[0])
        return [p[o] for p in allp]

    s = sparse_swarm(comm, 2, 2)
    PopulationControl(1, 10**4, seed=5, complete_moments=True).apply(s)
    got = gathered(s, comm)
    ref = None
    if comm.rank == 0:
        r = sparse_swarm(MPI.COMM_SELF, 2, 2)
        PopulationControl(1, 10**4, seed=5, complete_moments=True).apply(r)
        ref = gathered(r, MPI.COMM_SELF)
    ref = comm.bcast(ref, root=0)
    for u, v in zip(got, ref):
        assert u.shape == v.shape
        assert np.allclose(u, v, rtol=0, atol=1e-14)


def test_off_without_a_moment_scheme_and_bad_flag():
    s = sparse_swarm(comm, 2, 2)
    s.set_weights("voronoi")
    assert PopulationControl(1, 10**4, complete_moments=True).apply(s)["completed"] == 0
    with pytest.raises(ValueError, match="complete_moments"):
        PopulationControl(1, 4, complete_moments="yes")


def test_move_mode_moves_particles_onto_the_rule_and_adds_none():
    from mpic_fenicsx.swarm.moment_completion import completion_rule

    s = sparse_swarm(comm, 2, 2)
    n0 = s.num_global
    ids0, x0 = s.ids.copy(), s.x.copy()
    counts = PopulationControl(1, 10**4, seed=5, complete_moments="move").apply(s)
    assert counts["completed"] > 0
    assert s.num_global == n0  # 7 particles per cell >= 3 rule points: nothing added
    assert global_fallbacks(s) == 0
    assert np.array_equal(np.sort(s.ids), np.sort(ids0))
    o = np.argsort(ids0)
    moved = np.flatnonzero(np.any(s.x != x0[o][np.searchsorted(ids0[o], s.ids)], axis=1))
    assert comm.allreduce(len(moved)) == counts["completed"]
    pts, _ = completion_rule(s.locator.geom, 2)
    # every moved particle sits on a rule point of its cell
    d = np.abs(s.X[moved][:, None, :] - pts[None, :, :]).max(axis=2).min(axis=1)
    assert np.all(d < 1e-14)


def test_no_fallback_where_the_minimal_rule_left_some():
    """moment:3 on triangles and a time loop: with a degree-k rule 1-2 % of the completed
    cells stayed infeasible for the fit's solver; the degree-2k rule leaves none."""
    msh = dolfinx.mesh.create_unit_square(comm, 16, 16)
    s = Swarm.fill(msh, 12, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        s.set_weights("moment:3")
    assert global_fallbacks(s) > 100
    PopulationControl(1, 10**4, complete_moments=True).apply(s)
    assert global_fallbacks(s) == 0
    t = sparse_swarm(comm, 2, 2)
    PopulationControl(5, 30, seed=2, complete_moments=True).attach(t)
    for _ in range(3):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            t.advect(
                lambda x, tt: np.stack([-(x[:, 1] - 0.5), x[:, 0] - 0.5], axis=1),
                0.2,
                order=2,
                policy="clamp",
            )
        assert t.weight_report()["fallbacks"] == 0
