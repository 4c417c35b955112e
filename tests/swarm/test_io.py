"""ParaView output (read back with VTK) and exact checkpoint / restart across rank counts."""

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest

from mpic_fenicsx.swarm import Swarm
from mpic_fenicsx.swarm.io import checkpoint, restart, write

comm = MPI.COMM_WORLD


@pytest.fixture
def shared_tmp(tmp_path):
    """A temporary directory shared by all ranks (rank 0's)."""
    return comm.bcast(tmp_path, root=0)


def make_swarm(c, n=6, cell_type=dolfinx.mesh.CellType.triangle):
    mesh = dolfinx.mesh.create_unit_square(c, n, n, cell_type=cell_type)
    s = Swarm.fill(mesh, 5, seed=4)
    s.add_field("a")
    s.add_field("mat", dtype=np.int32, value=3)
    s.add_field("v", shape=(2,), value=[1.0, -1.0])
    s.add_field("T", shape=(2, 2))
    s.fields["a"][:] = np.sin(7 * s.x[:, 0]) * np.exp(s.x[:, 1]) / 3  # non-trivial bits
    s.fields["mat"][:] = (s.ids % 3).astype(np.int32)
    s.fields["v"][:] = s.x ** 2
    s.fields["T"][:] = s.x[:, :, None] * s.x[:, None, :] + 1 / 7
    return s


def all_by_id(s, c=comm):
    parts = [s.ids, s.x, s.X, np.asarray(s.mesh.topology.original_cell_index, dtype=np.int64)[s.cells]]
    parts += [s.fields[k] for k in s.fields]
    allp = [np.concatenate(c.allgather(p)) for p in parts]
    o = np.argsort(allp[0])
    return [p[o] for p in allp]


def test_write_reads_back_in_vtk(shared_tmp):
    import pyvista

    s = make_swarm(comm)
    path = shared_tmp / "out" / "particles"
    s.write(str(path), t=0.0)
    s.x = s.x * 0.9 + 0.05
    s.relocate()
    pvd = write(s, path, t=0.5)
    n = s.num_global
    sum_a = comm.allreduce(float(s.fields["a"].sum()))
    sum_v = comm.allreduce(s.fields["v"].sum(axis=0))
    sum_T = comm.allreduce(s.fields["T"].reshape(-1, 4).sum(axis=0))
    sum_x = comm.allreduce(s.x.sum(axis=0))
    ids = np.sort(np.concatenate(comm.allgather(s.ids)))
    if comm.rank == 0:
        assert pvd.exists()
        text = pvd.read_text()
        assert text.count("<DataSet") == 2 and 'timestep="0.5"' in text
        # pyvista has no .pvtp reader registered: use VTK's and wrap it.
        from vtkmodules.vtkIOXML import vtkXMLPPolyDataReader

        rd = vtkXMLPPolyDataReader()
        rd.SetFileName(str(path.parent / "particles_000001.pvtp"))
        rd.Update()
        m = pyvista.wrap(rd.GetOutput())
        assert m.n_points == n
        assert m.n_cells == n
        assert np.isclose(m.point_data["a"].sum(), sum_a, rtol=1e-12)
        assert m.point_data["v"].shape == (n, 3)
        assert np.allclose(m.point_data["v"][:, :2].sum(axis=0), sum_v, rtol=1e-12)
        assert np.all(m.point_data["v"][:, 2] == 0)
        assert np.allclose(m.point_data["T"].sum(axis=0), sum_T, rtol=1e-12)
        assert np.allclose(np.asarray(m.points)[:, :2].sum(axis=0), sum_x, rtol=1e-12)
        assert np.array_equal(np.sort(m.point_data["id"]), ids)
        assert set(np.unique(m.point_data["rank"]).tolist()) == set(range(comm.size))
        assert m.point_data["mat"].dtype == np.int32
        # The time series lists both outputs, each readable (pyvista's PVD reader
        # does not know .pvtp, so read the index as XML and each entry with VTK).
        import xml.etree.ElementTree as ET

        sets = ET.parse(pvd).getroot().findall("./Collection/DataSet")
        assert [float(d.get("timestep")) for d in sets] == [0.0, 0.5]
        for d in sets:
            rd = vtkXMLPPolyDataReader()
            rd.SetFileName(str(pvd.parent / d.get("file")))
            rd.Update()
            assert rd.GetOutput().GetNumberOfPoints() == n
    comm.barrier()


@pytest.mark.parametrize("cell_type", [dolfinx.mesh.CellType.triangle, dolfinx.mesh.CellType.quadrilateral])
def test_checkpoint_roundtrip_same_ranks(shared_tmp, cell_type):
    s = make_swarm(comm, cell_type=cell_type)
    s.remove(s.ids % 5 == 0)
    f = checkpoint(s, shared_tmp / "ck")
    r = restart(f, s.mesh)
    for a, b in zip(all_by_id(s), all_by_id(r)):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    assert list(r.fields) == list(s.fields)
    assert r._next_id == s._next_id
    assert np.array_equal(r.particles_per_cell, s.particles_per_cell)
    # Defaults survive: a particle added later takes them.
    r.add_particles(np.array([[0.5, 0.5]]) if comm.rank == 0 else np.zeros((0, 2)))
    new = r.ids == s._next_id
    assert comm.allreduce(int(new.sum())) == 1
    assert np.all(r.fields["v"][new] == [1.0, -1.0]) and np.all(r.fields["mat"][new] == 3)


def test_checkpoint_keeps_weight_scheme_and_population_control(shared_tmp):
    """The restarted swarm integrates with the saved weight scheme and repopulates with
    the same control (same bounds, same next random draws)."""
    from mpic_fenicsx import PopulationControl
    from mpic_fenicsx.quadrature.weights import weight_scheme

    s = make_swarm(comm)
    s.set_weights("moment:1")
    PopulationControl(3, 9, seed=4).attach(s)
    s.population_control.apply(s)
    f = checkpoint(s, shared_tmp / "ck_pc")
    r = restart(f, s.mesh)
    assert weight_scheme(r) == "moment:1"
    assert np.array_equal(np.concatenate(comm.allgather(r.weights[np.argsort(r.ids)])),
                          np.concatenate(comm.allgather(s.weights[np.argsort(s.ids)])))
    pc, rc = s.population_control, r.population_control
    assert rc is not None and (rc.min_per_cell, rc.max_per_cell, rc.seed, rc.calls) == (3, 9, 4, pc.calls)
    # the same move and relocation gives the same particles
    for sw in (s, r):
        sw.x[:] = sw.x + 0.3 * (sw.x - 0.5) ** 2
        sw.relocate()
    for a, b in zip(all_by_id(s), all_by_id(r)):
        assert np.array_equal(a, b)


def test_checkpoint_one_rank_restart_all_ranks(shared_tmp):
    path = shared_tmp / "serial_ck.npz"
    ref = None
    if comm.rank == 0:
        s1 = make_swarm(MPI.COMM_SELF, n=7)
        s1.x = s1.x * 0.8 + 0.1
        s1.relocate()
        checkpoint(s1, path)
        ref = all_by_id(s1, MPI.COMM_SELF)
    ref = comm.bcast(ref, root=0)
    mesh = dolfinx.mesh.create_unit_square(comm, 7, 7)
    r = restart(path, mesh)
    got = all_by_id(r)
    assert len(got[0]) == len(ref[0]) == 7 * 7 * 2 * 5
    for a, b in zip(got, ref):
        assert a.dtype == b.dtype and np.array_equal(a, b)  # bitwise
    # Every particle sits in its cell.
    assert np.allclose(r.locator.geom.push_forward(r.cells, r.X), r.x, atol=1e-14)
    # And a restarted swarm moves on like any other.
    r.x = r.x * 0.5 + 0.25
    c = r.relocate()
    assert c.removed == 0 and r.num_global == len(ref[0])


@pytest.mark.parametrize(
    "other, what",
    [
        (lambda: dolfinx.mesh.create_unit_square(comm, 6, 7), "num_cells"),
        (lambda: dolfinx.mesh.create_unit_square(comm, 6, 6, cell_type=dolfinx.mesh.CellType.quadrilateral), "num_cells"),
        (lambda: dolfinx.mesh.create_rectangle(comm, [[0, 0], [2, 1]], [6, 6]), "geometry"),
        (lambda: dolfinx.mesh.create_unit_square(comm, 6, 6, diagonal=dolfinx.mesh.DiagonalType.left), "geometry"),
    ],
)
def test_restart_on_wrong_mesh_raises(shared_tmp, other, what):
    s = make_swarm(comm)
    f = checkpoint(s, shared_tmp / "ck2")
    with pytest.raises(ValueError, match=what):
        restart(f, other())


def test_restart_missing_file(shared_tmp):
    mesh = dolfinx.mesh.create_unit_square(comm, 2, 2)
    with pytest.raises(FileNotFoundError):
        restart(shared_tmp / "nope.npz", mesh)
