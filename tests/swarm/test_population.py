"""Population control: counts within bounds, copied fields, determinism, rank independence."""

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest

from mpic_fenicsx.swarm import Swarm
from mpic_fenicsx.swarm.population import PopulationControl

comm = MPI.COMM_WORLD
MIN, MAX = 3, 6


def scenario(c):
    """A swarm with crowded, sparse and empty cells, built the same on any partition."""
    mesh = dolfinx.mesh.create_unit_square(c, 8, 8)
    s = Swarm.fill(mesh, 4, seed=1)
    # An empty band (several cells wide, so injection needs more than one round) ...
    x = s.x
    empty = (x[:, 0] > 0.3) & (x[:, 0] < 0.7) & (x[:, 1] > 0.55) & (x[:, 1] < 0.95)
    # ... sparse cells: keep one particle in 4 in the bottom-left corner ...
    sparse = (x[:, 0] < 0.35) & (x[:, 1] < 0.35) & (s.ids % 4 != 0)
    s.remove(empty | sparse)
    # ... and a crowd near (0.8, 0.2), added by rank 0 only (rank-independent ids).
    if c.rank == 0:
        rng = np.random.default_rng(5)
        pts = np.array([0.8, 0.2]) + 0.05 * rng.random((40, 2))
    else:
        pts = np.zeros((0, 2))
    s.add_particles(pts)
    s.add_field("a")
    s.add_field("mat", dtype=np.int32, value=-1)
    s.add_field("v", shape=(2,))
    s.add_field("T", shape=(2, 2))
    s.fields["a"][:] = s.x[:, 0] + np.pi * s.x[:, 1]
    s.fields["mat"][:] = (s.ids % 5).astype(np.int32)
    s.fields["v"][:] = s.x[:, ::-1]
    s.fields["T"][:] = s.x[:, :, None] * s.x[:, None, :]
    return s


def gathered(s, c=comm):
    """ids, x, original cell and fields of all particles, sorted by id, on every rank."""
    orig = np.asarray(s.mesh.topology.original_cell_index, dtype=np.int64)[s.cells]
    parts = [s.ids, s.x, orig] + [
        s.fields[k].reshape(s.num_local, -1).astype(float) for k in ("a", "mat", "v", "T")
    ]
    allp = [np.concatenate(c.allgather(p)) for p in parts]
    o = np.argsort(allp[0])
    return [p[o] for p in allp]


def check_counts(s):
    ppc = s.particles_per_cell
    lo = comm.allreduce(int(ppc.min()) if len(ppc) else MIN, op=MPI.MIN)
    hi = comm.allreduce(int(ppc.max()) if len(ppc) else MAX, op=MPI.MAX)
    return lo, hi


def test_apply_bounds_and_fields():
    s = scenario(comm)
    before = gathered(s)
    lo0, hi0 = check_counts(s)
    assert lo0 == 0 and hi0 > MAX  # the scenario really has empty and crowded cells
    counts = PopulationControl(MIN, MAX, seed=7).apply(s)
    assert counts["split"] > 0 and counts["deleted"] > 0 and counts["injected"] > 0
    lo, hi = check_counts(s)
    assert MIN <= lo and hi <= MAX
    after = gathered(s)
    n_new = counts["split"] + counts["injected"]
    assert len(after[0]) == len(before[0]) - counts["deleted"] + n_new
    # Survivors are unchanged.
    old = np.isin(after[0], before[0])
    assert int((~old).sum()) == n_new
    idx = np.searchsorted(before[0], after[0][old])
    for a, b in zip(after[1:], before[1:]):
        assert np.array_equal(a[old], b[idx])
    # Every new particle carries exactly the fields of an existing particle.
    fb = np.concatenate(before[3:], axis=1)
    fa = np.concatenate(after[3:], axis=1)[~old]
    match = (fa[:, None, :] == fb[None, :, :]).all(axis=2)
    assert match.any(axis=1).all()
    # Split children copy a parent in their own cell; injected ones copy a neighbour.
    donor = np.argmax(match, axis=1)
    same_cell = after[2][~old] == before[2][donor]
    assert same_cell.sum() == counts["split"]
    # New ids are unique and above the old ones.
    assert len(np.unique(after[0])) == len(after[0])
    assert after[0][~old].min() > before[0].max()
    # New particles lie in their cells (reference coordinates inside).
    xp = s.locator.geom.push_forward(s.cells, s.X)
    assert np.allclose(xp, s.x, atol=1e-13)


def test_deterministic_and_rank_independent():
    a, b = scenario(comm), scenario(comm)
    PopulationControl(MIN, MAX, seed=11).apply(a)
    PopulationControl(MIN, MAX, seed=11).apply(b)
    ga, gb = gathered(a), gathered(b)
    for u, v in zip(ga, gb):
        assert np.array_equal(u, v)
    c = scenario(comm)
    PopulationControl(MIN, MAX, seed=12).apply(c)
    gc = gathered(c)
    assert len(gc[0]) != len(ga[0]) or not np.array_equal(gc[1], ga[1])
    # The same result on a single rank.
    ref = None
    if comm.rank == 0:
        r = scenario(MPI.COMM_SELF)
        PopulationControl(MIN, MAX, seed=11).apply(r)
        ref = gathered(r, MPI.COMM_SELF)
    ref = comm.bcast(ref, root=0)
    for u, v in zip(ga, ref):
        assert u.shape == v.shape
        assert np.allclose(u, v, rtol=0, atol=1e-14)


def test_attached_runs_after_relocation():
    s = scenario(comm)
    pc = PopulationControl(MIN, MAX, seed=0).attach(s)
    assert s.population_control is pc
    s.x = s.x + 0.01
    s.relocate()
    lo, hi = check_counts(s)
    assert MIN <= lo and hi <= MAX
    assert pc.calls == 1 and pc.totals["injected"] > 0
    # A second pass has nothing to do.
    assert PopulationControl(MIN, MAX).apply(s) == {
        "split": 0,
        "deleted": 0,
        "injected": 0,
        "completed": 0,
    }


def test_isolated_empty_mesh_gets_defaults():
    mesh = dolfinx.mesh.create_unit_square(comm, 3, 3)
    s = Swarm(mesh, np.zeros((0, 2)))
    s.add_field("m", dtype=np.int32, value=4)
    counts = PopulationControl(2, 2, seed=0, rounds=1).apply(s)
    assert counts["injected"] == 2 * 18
    assert s.num_global == 36
    assert np.all(s.fields["m"] == 4)
    assert np.all(s.particles_per_cell == 2)


@pytest.mark.parametrize("args", [(0, 3), (4, 3), (2.0, 3), (1, "3"), (True, 2)])
def test_invalid(args):
    with pytest.raises(ValueError, match="min_per_cell"):
        PopulationControl(*args)
