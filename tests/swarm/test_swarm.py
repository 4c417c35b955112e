"""Seeding, fields and bad input of the Swarm."""

from mpi4py import MPI

import basix
import dolfinx
import numpy as np
import pytest

from mpic_fenicsx import Swarm
from mpic_fenicsx.meshes import box_mesh

CELLS = ["triangle", "quadrilateral", "tetrahedron", "hexahedron"]


def _n(cell):
    return 3 if cell in ("triangle", "quadrilateral") else 2


def _gather_by_id(comm, ids, values):
    ids = np.concatenate(comm.allgather(ids))
    values = np.concatenate(comm.allgather(values))
    order = np.argsort(ids)
    return ids[order], values[order]


@pytest.mark.parametrize("cell", CELLS)
@pytest.mark.parametrize("layout,per_cell", [("random", 5), ("regular", 8)])
def test_fill_counts_and_rank_independence(cell, layout, per_cell):
    comm = MPI.COMM_WORLD
    tdim = 2 if cell in ("triangle", "quadrilateral") else 3
    if layout == "regular":
        per_cell = 4 if tdim == 2 else 8
    mesh = box_mesh(comm, cell, _n(cell))
    swarm = Swarm.fill(mesh, per_cell, layout=layout, seed=7)
    ncells = mesh.topology.index_map(tdim).size_local
    assert np.all(swarm.particles_per_cell == per_cell)
    assert swarm.num_local == ncells * per_cell
    assert swarm.num_global == mesh.topology.index_map(tdim).size_global * per_cell
    # Every particle lies in its cell.
    geom = swarm.locator.geom
    assert np.allclose(geom.push_forward(swarm.cells, swarm.X), swarm.x, atol=1e-14)
    # The same fill on one rank gives the same particles (keyed by original cell).
    serial = Swarm.fill(box_mesh(MPI.COMM_SELF, cell, _n(cell)), per_cell, layout=layout, seed=7)
    ids, x = _gather_by_id(comm, swarm.ids, swarm.x)
    sids, sx = _gather_by_id(MPI.COMM_SELF, serial.ids, serial.x)
    assert np.array_equal(ids, sids)
    assert np.allclose(x, sx, atol=1e-14)
    # A different seed gives different random points.
    if layout == "random":
        other = Swarm.fill(mesh, per_cell, layout=layout, seed=8)
        assert not np.allclose(other.X, swarm.X)


@pytest.mark.parametrize("cell", CELLS)
@pytest.mark.parametrize("degree", [1, 2, 4])
def test_gauss_layout_is_basix_rule(cell, degree):
    mesh = box_mesh(MPI.COMM_WORLD, cell, _n(cell))
    swarm = Swarm.gauss(mesh, degree)
    pts, wts = basix.make_quadrature(basix.CellType[cell], degree)
    nq = len(wts)
    assert np.all(swarm.particles_per_cell == nq)
    X = swarm.X.reshape(-1, nq, pts.shape[1])
    assert np.array_equal(X, np.broadcast_to(pts, X.shape))
    assert np.array_equal(
        swarm.fields["gauss_weight"].reshape(-1, nq), np.broadcast_to(wts, (len(X), nq))
    )


def test_fields_views_and_defaults():
    mesh = box_mesh(MPI.COMM_WORLD, "triangle", 3)
    swarm = Swarm.fill(mesh, 2, seed=1)
    a = swarm.add_field("a", value=2.5)
    t = swarm.add_field("tangent", shape=(3, 3), value=np.eye(3))
    m = swarm.add_field("material", dtype=np.int32, value=4)
    assert a.shape == (swarm.num_local,) and t.shape == (swarm.num_local, 3, 3)
    assert m.dtype == np.int32 and np.all(m == 4)
    swarm.fields["a"][:] = 1.0  # views are writable
    assert np.all(swarm.fields["a"] == 1.0)
    x_new = np.array([[0.5, 0.5]]) if mesh.comm.rank == 0 else np.zeros((0, 2))
    vals = np.full(len(x_new), 9.0)
    swarm.add_particles(x_new, a=vals)
    assert swarm.num_global == 2 * mesh.topology.index_map(2).size_global + 1
    nine = mesh.comm.allreduce(int(np.sum(swarm.fields["a"] == 9.0)))
    assert nine == 1
    # Fields not given take their default.
    assert mesh.comm.allreduce(int(np.sum(swarm.fields["material"] == 4))) == swarm.num_global
    assert np.all(np.diff(swarm.ids)[np.diff(swarm.cells) == 0] > 0)


def test_remove_counts():
    mesh = box_mesh(MPI.COMM_WORLD, "quadrilateral", 3)
    swarm = Swarm.fill(mesh, 3, seed=1)
    n0 = swarm.num_global
    mask = swarm.x[:, 0] < 0.5
    removed = mesh.comm.allreduce(swarm.remove(mask))
    assert removed == mesh.comm.allreduce(int(mask.sum()))
    assert swarm.num_global == n0 - removed
    assert swarm.removed_total == removed


def test_bad_input_errors():
    comm = MPI.COMM_WORLD
    mesh = box_mesh(comm, "triangle", 3)
    with pytest.raises(ValueError, match="non-finite"):
        Swarm(mesh, np.array([[0.5, np.nan]]))
    with pytest.raises(ValueError, match="non-finite"):
        Swarm(mesh, np.array([[np.inf, 0.2]]))
    with pytest.raises(ValueError, match="shape"):
        Swarm(mesh, np.zeros((3, 4)))
    # Outside at creation: error (default) names the position; remove reports the count.
    out = np.array([[1.5, 0.5]]) if comm.rank == 0 else np.zeros((0, 2))
    with pytest.raises(ValueError, match=r"outside the mesh.*1\.5"):
        Swarm(mesh, out)
    s = Swarm(mesh, np.vstack([out, [[0.25, 0.25]]]), policy="remove")
    assert s.creation_counts.removed == 1 and s.num_global == comm.size
    with pytest.raises(ValueError, match="per_cell"):
        Swarm.fill(mesh, 0)
    with pytest.raises(ValueError, match="layout"):
        Swarm.fill(mesh, 2, layout="hexagonal")
    with pytest.raises(ValueError, match="perfect power"):
        Swarm.fill(mesh, 3, layout="regular")
    with pytest.raises(ValueError, match="policy"):
        s.relocate(policy="bounce")
    with pytest.raises(ValueError, match="policy"):
        Swarm(mesh, np.zeros((0, 2)), policy="keep")
    swarm = Swarm.fill(mesh, 2)
    swarm.add_field("a")
    with pytest.raises(ValueError, match="already exists"):
        swarm.add_field("a")
    with pytest.raises(TypeError, match="dtype"):
        swarm.add_field("c", dtype=np.complex128)
    with pytest.raises(ValueError, match="shape"):
        swarm.add_field("d", shape=(0,))
    pts = np.array([[0.5, 0.5]])
    with pytest.raises(ValueError, match=r"field 'a' needs shape \(1,\)"):
        swarm.add_particles(pts, a=np.zeros(2))
    with pytest.raises(ValueError, match="unknown field 'b'"):
        swarm.add_particles(pts, b=np.zeros(1))
    swarm.add_field("m", dtype=np.int32)
    with pytest.raises(TypeError, match="dtype int32"):
        swarm.add_particles(pts, m=np.zeros(1))
    with pytest.raises(ValueError, match="mask"):
        swarm.remove(np.zeros(3, dtype=bool))
    with pytest.raises(TypeError, match="mesh"):
        Swarm("mesh", pts)
    swarm.x[0:1] = np.nan if swarm.num_local else swarm.x[0:1]
    if comm.allreduce(swarm.num_local > 0):
        with pytest.raises(ValueError, match="non-finite"):
            swarm.relocate()


@pytest.mark.parametrize(
    "cell,per_cell", [("triangle", 9), ("tetrahedron", 8), ("quadrilateral", 9), ("hexahedron", 8)]
)
def test_regular_layout_points_stand_for_equal_volumes(cell, per_cell):
    """The mean of a regular layout is the cell centroid: volume weights integrate linears
    exactly."""
    comm = MPI.COMM_WORLD
    mesh = box_mesh(comm, cell, _n(cell))
    swarm = Swarm.fill(mesh, per_cell, layout="regular")
    w = np.full(swarm.num_local, 1.0 / (swarm.num_global))  # unit volume, equal cells
    for d in range(mesh.geometry.dim):
        integral = comm.allreduce(float(np.sum(w * swarm.x[:, d])))
        assert abs(integral - 0.5) < 1e-13
    # and no two particles of a cell coincide
    X = swarm.X[:per_cell]
    assert len(np.unique(np.round(X, 12), axis=0)) == per_cell


def test_rank_without_cells():
    """A mesh with fewer cells than ranks leaves some ranks empty; everything still works."""
    comm = MPI.COMM_WORLD
    mesh = dolfinx.mesh.create_rectangle(
        comm, [[0.0, 0.0], [2.0, 1.0]], [2, 1], dolfinx.mesh.CellType.quadrilateral
    )
    swarm = Swarm.gauss(mesh, 1)
    assert swarm.num_global == 2
    s2 = Swarm.fill(mesh, 3, seed=0)
    s2.x[:] = s2.x[::-1] if s2.num_local else s2.x
    s2.relocate()
    assert s2.num_global == 6
    # particle quadrature and evaluation on ranks without cells
    import ufl

    from mpic_fenicsx import form

    x = swarm.evaluate(ufl.SpatialCoordinate(mesh))
    assert np.allclose(x, swarm.x)
    area = comm.allreduce(
        dolfinx.fem.assemble_scalar(form(dolfinx.fem.Constant(mesh, 1.0) * swarm.dx))
    )
    assert np.isclose(area, 2.0)


def test_bad_points_and_field_values_are_named(tmp_path):
    comm = MPI.COMM_WORLD
    mesh = dolfinx.mesh.create_unit_square(comm, 2, 2)
    # (n, 3) points on a 2D mesh: z = 0 is accepted, z != 0 is not dropped silently
    sw = Swarm(mesh, np.array([[0.25, 0.25, 0.0]]))
    assert sw.num_global == comm.size
    with pytest.raises(ValueError, match=r"off the 2D mesh's plane.*\[0.25, 0.25, 0.5\]"):
        Swarm(mesh, np.array([[0.25, 0.25, 0.5]]))
    # an int32 field is not given a truncated value; a wrong shape is named
    with pytest.raises(ValueError, match=r"int32: value must be integral.*1\.7"):
        sw.add_field("phase", dtype=np.int32, value=1.7)
    assert "phase" not in sw.fields
    sw.add_field("phase", dtype=np.int32, value=2.0)
    assert sw.fields["phase"].dtype == np.int32 and np.all(sw.fields["phase"] == 2)
    with pytest.raises(
        ValueError, match=r"shape \(3,\) does not fit the per-particle shape \(2,\)"
    ):
        sw.add_field("v", shape=(2,), value=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="finite"):
        sw.add_field("eta", value=np.nan)
    with pytest.raises(ValueError, match="MAX_PER_CELL"):
        Swarm.fill(mesh, 10**7)
    # write returns the .pvd path
    path = sw.write(comm.bcast(str(tmp_path / "p") if comm.rank == 0 else None, root=0))
    assert str(path).endswith(".pvd")


@pytest.mark.parametrize("larger_ids", [True, False])
def test_edit_located_equals_remove_then_append(larger_ids):
    """The one-pass removal and insertion keeps the (cell, id) order of a full sort."""
    msh = dolfinx.mesh.create_unit_square(MPI.COMM_WORLD, 4, 4)

    def make():
        sw = Swarm.fill(msh, 5, seed=3)
        sw.add_field("a", value=0.0)
        sw.add_field("m", value=0, dtype=np.int32)
        sw.fields["a"][:] = sw.ids * 0.5
        sw.fields["m"][:] = sw.ids % 7
        return sw

    a, b = make(), make()
    rng = np.random.default_rng(11 + MPI.COMM_WORLD.rank)
    remove = rng.random(a.num_local) < 0.3
    n = 9
    cells = rng.integers(0, a.locator.num_owned, n).astype(np.int32)
    X = rng.random((n, 2)) * 0.3
    x = a.locator.geom.push_forward(cells, X)
    base = int(a.ids.max()) + 1 if (larger_ids and a.num_local) else 0
    ids = base + 1000 * (MPI.COMM_WORLD.rank + 1) + rng.permutation(n).astype(np.int64)
    if not larger_ids:
        ids = -ids  # smaller than every kept id: the merge must fall back to a sort
    fields = {"a": rng.random(n)}  # "m" takes its default
    a._edit_located(remove, x, cells, X, ids, fields)
    b.remove(remove)
    b._append_located(x, cells, X, ids, fields)
    assert np.array_equal(a.ids, b.ids) and np.array_equal(a.cells, b.cells)
    assert np.array_equal(a.cell_offsets, b.cell_offsets)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.X, b.X)
    for k in ("a", "m"):
        assert a.fields[k].dtype == b.fields[k].dtype
        assert np.array_equal(a.fields[k], b.fields[k])
    order = np.lexsort((a.ids, a.cells))
    assert np.array_equal(order, np.arange(a.num_local))
