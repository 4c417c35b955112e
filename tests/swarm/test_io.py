"""ParaView output (read back with VTK) and exact checkpoint / restart across rank counts."""

import re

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


# ------------------------------------------------ errors are every rank's errors
def _bad_rank_note(r: int) -> str | None:
    """What the agreed message says about the failing rank (nothing extra serially)."""
    return re.escape(f"rank(s) {r} of {comm.size}: rank {r}: ") if comm.size > 1 else None


def _write_bad_checkpoint(kind: str, good, path) -> None:
    """Rank 0 writes a damaged checkpoint of one kind at path (from the good file)."""
    import json
    import pickle

    if comm.rank != 0:
        return
    raw = good.read_bytes()
    if kind == "truncated":
        path.write_bytes(raw[: len(raw) // 2])
    elif kind == "random_bytes":
        path.write_bytes(np.random.default_rng(3).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "pickle":
        path.write_bytes(pickle.dumps({"x": np.zeros((3, 2))}))
    elif kind == "npy":
        np.save(path.with_suffix(".npy"), np.zeros(3))
        path.with_suffix(".npy").rename(path)
    else:
        with np.load(good) as f:
            arrays = {k: f[k] for k in f.files}
        meta = json.loads(arrays["meta"].tobytes().decode())
        if kind == "no_meta":
            del arrays["meta"]
        elif kind == "object_array":
            arrays["x"] = np.array([{"a": 1}, None], dtype=object)
        elif kind == "meta_not_json":
            arrays["meta"] = np.frombuffer(b"{not json", dtype=np.uint8)
        elif kind == "format_version":
            meta["format_version"] = 99
        elif kind == "no_ids":
            del arrays["ids"]
        elif kind == "bad_cell":
            arrays["orig_cell"] = arrays["orig_cell"].copy()
            arrays["orig_cell"][0] = 10**6
        elif kind == "wrong_shape":
            arrays["field_v"] = arrays["field_v"][:, :1].copy()
        if kind not in ("no_meta", "meta_not_json"):
            arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        with open(path, "wb") as fh:  # np.savez would append .npz to a foreign name
            np.savez(fh, **arrays)


@pytest.mark.parametrize(
    "kind, what",
    [
        ("truncated", "not a readable checkpoint"),
        ("random_bytes", "not a readable checkpoint"),
        ("empty", "not a readable checkpoint"),
        ("pickle", "not a readable checkpoint"),
        ("npy", "not an .npz archive"),
        ("no_meta", "no 'meta' entry"),
        ("object_array", "not a readable checkpoint"),
        ("meta_not_json", "'meta' is not JSON"),
        ("format_version", "format_version=99, this code reads format_version=1"),
        ("no_ids", "no 'ids' entry"),
        ("bad_cell", "cell indices outside"),
        ("wrong_shape", "entry 'field_v' has dtype float64 and shape"),
    ],
)
def test_restart_corrupt_checkpoint_raises_on_every_rank(shared_tmp, kind, what):
    """Rank 0 alone reads the file; whatever is wrong with it, every rank raises the
    same ValueError naming the file and the defect (not BadZipFile, KeyError, ...)."""
    s = make_swarm(comm)
    good = checkpoint(s, shared_tmp / "good")
    bad = shared_tmp / f"bad_{kind}.npz"
    _write_bad_checkpoint(kind, good, bad)
    comm.barrier()
    with pytest.raises(ValueError, match=_bad_rank_note(0)) as e:
        restart(bad, s.mesh)
    msg = str(e.value)
    assert str(bad) in msg and what in msg, msg
    assert "KeyError" not in msg or kind == "no_meta"
    # The good file still restarts (nothing stuck in a collective).
    r = restart(good, s.mesh)
    assert r.num_global == s.num_global


def test_restart_missing_file_on_rank_0_only(shared_tmp):
    """Ranks name different files: rank 0's (missing) is read, and every rank raises."""
    s = make_swarm(comm)
    good = checkpoint(s, shared_tmp / "ck_here")
    mine = shared_tmp / "missing.npz" if comm.rank == 0 else good
    with pytest.raises(FileNotFoundError, match=_bad_rank_note(0)) as e:
        restart(mine, s.mesh)
    assert f"no checkpoint at {shared_tmp / 'missing.npz'}" in str(e.value)


def test_checkpoint_unwritable_path_raises_on_every_rank(shared_tmp):
    s = make_swarm(comm)
    blocker = shared_tmp / "a_file"
    if comm.rank == 0:
        blocker.write_text("not a directory")
    comm.barrier()
    with pytest.raises(OSError, match=_bad_rank_note(0)) as e:
        checkpoint(s, blocker / "sub" / "ck")
    assert "a_file" in str(e.value)
    # The swarm can still be checkpointed elsewhere and restarted.
    f = checkpoint(s, shared_tmp / "ok" / "ck")
    assert restart(f, s.mesh).num_global == s.num_global


def test_failed_savez_on_rank_0_raises_everywhere_and_keeps_old_file(shared_tmp, monkeypatch):
    """np.savez fails on rank 0 (a full disk): the other ranks, which only sent their
    particles, raise too; the earlier checkpoint at that path is intact, no temporary
    file is left behind."""
    s = make_swarm(comm)
    path = shared_tmp / "ck_full"
    f = checkpoint(s, path)
    before = f.read_bytes() if comm.rank == 0 else None
    ref = all_by_id(s)
    if comm.rank == 0:

        def full_disk(file, *args, **kwargs):
            with open(file, "wb") as fh:
                fh.write(b"PK\x03\x04 half")
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(np, "savez", full_disk)
    s.fields["a"][:] += 1.0
    with pytest.raises(OSError, match="No space left on device") as e:
        checkpoint(s, path)
    if comm.size > 1:
        assert f"rank(s) 0 of {comm.size}" in str(e.value)
    monkeypatch.undo()
    if comm.rank == 0:
        assert f.read_bytes() == before
        assert sorted(p.name for p in shared_tmp.iterdir() if p.name.startswith("ck_full")) == ["ck_full.npz"]
    comm.barrier()
    r = restart(f, s.mesh)  # the old state, bitwise
    for a, b in zip(ref, all_by_id(r)):
        assert np.array_equal(a, b)


def test_write_unwritable_path_on_one_rank_raises_on_every_rank(shared_tmp):
    """The last rank is given a path below a regular file; every rank raises."""
    s = make_swarm(comm)
    blocker = shared_tmp / "plain_file"
    if comm.rank == 0:
        blocker.write_text("x")
    comm.barrier()
    bad = comm.size - 1
    mine = blocker / "out" / "p" if comm.rank == bad else shared_tmp / "fine" / "p"
    with pytest.raises(OSError, match=_bad_rank_note(bad)) as e:
        write(s, mine, t=0.0)
    assert "plain_file" in str(e.value)


def test_failed_write_leaves_the_time_series_unchanged(shared_tmp, monkeypatch):
    """A write that fails on one rank (its piece cannot be written) raises on every rank
    and neither advances the file counter nor adds a time to the .pvd index."""
    from pathlib import Path

    s = make_swarm(comm)
    path = shared_tmp / "series" / "p"
    write(s, path, t=0.0)
    bad = comm.size - 1
    real = Path.write_text
    if comm.rank == bad:

        def no_space(self, *args, **kwargs):
            raise OSError(28, "No space left on device", str(self))

        monkeypatch.setattr(Path, "write_text", no_space)
    with pytest.raises(OSError, match="No space left on device") as e:
        write(s, path, t=1.0)
    if comm.size > 1:
        assert f"rank(s) {bad} of {comm.size}" in str(e.value)
    monkeypatch.setattr(Path, "write_text", real)
    pvd = write(s, path, t=2.0)
    if comm.rank == 0:
        text = pvd.read_text()
        assert text.count("<DataSet") == 2
        assert 'timestep="0.0"' in text and 'timestep="2.0"' in text and 'timestep="1.0"' not in text
        assert 'file="p_000001.pvtp"' in text
        assert not (path.parent / "p_000002.pvtp").exists()
    comm.barrier()
