"""Particle output (read back with pyvista) and exact checkpoint / restart across rank counts."""

import re

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest

from mpic_fenicsx.swarm import Swarm
from mpic_fenicsx.swarm.io import checkpoint, read_extra, restart, write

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
    s.fields["v"][:] = s.x**2
    s.fields["T"][:] = s.x[:, :, None] * s.x[:, None, :] + 1 / 7
    return s


def all_by_id(s, c=comm):
    parts = [
        s.ids,
        s.x,
        s.X,
        np.asarray(s.mesh.topology.original_cell_index, dtype=np.int64)[s.cells],
    ]
    parts += [s.fields[k] for k in s.fields]
    allp = [np.concatenate(c.allgather(p)) for p in parts]
    o = np.argsort(allp[0])
    return [p[o] for p in allp]


def _by_id_on_root(s):
    """Ids, positions (padded to 3) and every field as written to VTK, sorted by id, on rank 0."""
    from mpic_fenicsx.swarm.vtk_output import point_arrays

    pts = np.zeros((s.num_local, 3))
    pts[:, : s.x.shape[1]] = s.x
    arrays = dict(point_arrays(s))
    arrays["Points"] = pts
    out = {k: comm.gather(v, root=0) for k, v in arrays.items()}
    if comm.rank:
        return None
    out = {k: np.concatenate(v) for k, v in out.items()}
    o = np.argsort(out["id"])
    return {k: v[o] for k, v in out.items()}


def _read_pyvista(pvd, t):
    """Every point array of the time t of a .pvd, read with pyvista, sorted by id."""
    import pyvista

    rd = pyvista.get_reader(str(pvd))
    rd.set_active_time_value(t)
    blocks = rd.read()
    assert blocks.n_blocks == comm.size  # one piece per rank
    names = blocks[0].point_data.keys()
    out = {k: np.concatenate([np.asarray(b.point_data[k]) for b in blocks]) for k in names}
    out["Points"] = np.concatenate([np.asarray(b.points) for b in blocks])
    assert sum(b.n_cells for b in blocks) == len(out["id"])  # a vertex per particle
    o = np.argsort(out["id"])
    return {k: v[o] for k, v in out.items()}


def _same_arrays(got, want):
    assert sorted(got) == sorted(want)
    for k in want:
        assert got[k].dtype == want[k].dtype, k
        assert np.array_equal(got[k].reshape(want[k].shape), want[k]), k


def test_write_reads_back_with_pyvista(shared_tmp):
    """A parallel time series: pyvista lists the times and reads back every field,
    the ids and the positions exactly (binary arrays), one block per rank."""
    import pyvista

    s = make_swarm(comm)
    path = shared_tmp / "out" / "particles"
    p0 = s.write(str(path), t=0.0)
    want0 = _by_id_on_root(s)
    s.x = s.x * 0.9 + 0.05
    s.relocate()
    pvd = write(s, path, t=0.5)
    want1 = _by_id_on_root(s)
    assert p0 == pvd == path.with_suffix(".pvd").absolute()
    if comm.rank == 0:
        assert pyvista.get_reader(str(pvd)).time_values == [0.0, 0.5]
        for t, want in ((0.0, want0), (0.5, want1)):
            _same_arrays(_read_pyvista(pvd, t), want)
        assert want1["v"].shape[1] == 3 and np.all(want1["v"][:, 2] == 0)
        assert set(np.unique(want1["rank"]).tolist()) == set(range(comm.size))
        # pyvista.read gives the first time, one block per piece, which combine() merges
        m = pyvista.read(str(pvd)).combine()
        assert m.n_points == len(want0["id"]) and np.array_equal(
            np.sort(m.point_data["id"]), want0["id"]
        )
    comm.barrier()


def test_restarted_run_continues_the_series(shared_tmp):
    """A later process writing to an existing series keeps the earlier times, drops the
    times at and after its first one, and overwrites none of the earlier files."""
    from mpic_fenicsx.swarm import vtk_output

    s = make_swarm(comm)
    path = shared_tmp / "run" / "p"
    for t in (0.0, 1.0, 2.0):
        pvd = write(s, path, t=t)
    old = {f.name: f.read_bytes() for f in path.parent.iterdir()} if comm.rank == 0 else None
    # a new process: nothing of the series is known in memory
    key = str(path.absolute())
    del vtk_output._COUNTERS[key], vtk_output._PVD_ENTRIES[key]
    want_old = _by_id_on_root(s)
    s.fields["a"][:] += 10.0
    write(s, path, t=1.5)
    write(s, path, t=2.5)
    want = _by_id_on_root(s)
    if comm.rank == 0:
        import pyvista

        assert pyvista.get_reader(str(pvd)).time_values == [0.0, 1.0, 1.5, 2.5]
        files = {t: f for t, _, f in vtk_output.series_entries(pvd)}
        assert (
            files[1.0] == f"p_000001_r{comm.size - 1}.vtp"
            and files[2.5] == f"p_000004_r{comm.size - 1}.vtp"
        )
        for name, raw in old.items():
            if name != "p.pvd":
                assert (path.parent / name).read_bytes() == raw, name
        _same_arrays(_read_pyvista(pvd, 2.5), want)
        _same_arrays(_read_pyvista(pvd, 1.0), want_old)
    comm.barrier()
    # a rerun from the start (first time at or before every listed time) is a new series
    del vtk_output._COUNTERS[key], vtk_output._PVD_ENTRIES[key]
    write(s, path, t=0.0)
    if comm.rank == 0:
        assert vtk_output.series_entries(pvd) == [
            (0.0, r, f"p_000000_r{r}.vtp") for r in range(comm.size)
        ]
    comm.barrier()


def test_write_refuses_a_foreign_pvd(shared_tmp):
    s = make_swarm(comm)
    path = shared_tmp / "foreign" / "p"
    if comm.rank == 0:
        path.parent.mkdir(parents=True)
        path.with_suffix(".pvd").write_text("<html>not a collection</html>")
    comm.barrier()
    with pytest.raises(ValueError, match=_bad_rank_note(0)) as e:
        write(s, path, t=0.0)
    assert str(path.with_suffix(".pvd").absolute()) in str(
        e.value
    ) and "not a VTK .pvd collection" in str(e.value)


@pytest.mark.parametrize(
    "cell_type", [dolfinx.mesh.CellType.triangle, dolfinx.mesh.CellType.quadrilateral]
)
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
    assert np.array_equal(
        np.concatenate(comm.allgather(r.weights[np.argsort(r.ids)])),
        np.concatenate(comm.allgather(s.weights[np.argsort(s.ids)])),
    )
    pc, rc = s.population_control, r.population_control
    assert rc is not None and (rc.min_per_cell, rc.max_per_cell, rc.seed, rc.calls) == (
        3,
        9,
        4,
        pc.calls,
    )
    # the same move and relocation gives the same particles
    for sw in (s, r):
        sw.x[:] = sw.x + 0.3 * (sw.x - 0.5) ** 2
        sw.relocate()
    for a, b in zip(all_by_id(s), all_by_id(r)):
        assert np.array_equal(a, b)


def test_checkpoint_one_rank_restart_all_ranks(shared_tmp):
    """Written by one rank, read by all (1 -> 3 under mpiexec -n 3), bitwise."""
    path = shared_tmp / "serial_ck"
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


def test_checkpoint_all_ranks_restart_fewer_ranks(shared_tmp, monkeypatch):
    """Written by every rank, read by one rank fewer (3 -> 2 under mpiexec -n 3), bitwise;
    every reading rank reads only its share of the rows, whatever the pieces."""
    from mpic_fenicsx.swarm import checkpoint as ck

    s = make_swarm(comm, n=7)
    s.x = s.x * 0.8 + 0.1
    s.relocate()
    s.remove(s.ids % 7 == 3)
    d = checkpoint(s, shared_tmp / "all_ck")
    ref = all_by_id(s)
    n = s.num_global
    if comm.rank == 0:
        assert sorted(f.name.split("_r")[1] for f in d.glob("*.npy")) == [
            f"{r:05d}.npy" for r in range(comm.size)
        ]
    nsub = max(1, comm.size - 1)
    sub = comm.Split(0 if comm.rank < nsub else MPI.UNDEFINED, comm.rank)
    if sub != MPI.COMM_NULL:
        read = []
        real = ck._read_slice
        monkeypatch.setattr(
            ck, "_read_slice", lambda d, m, lo, hi: read.append(hi - lo) or real(d, m, lo, hi)
        )
        mesh = dolfinx.mesh.create_unit_square(sub, 7, 7)
        r = restart(d, mesh)
        assert read == [-(-n // nsub)] or read == [n // nsub]
        got = all_by_id(r, sub)
        assert r.num_global == n
        for a, b in zip(got, ref):
            assert a.dtype == b.dtype and np.array_equal(a, b)
        assert r._next_id == s._next_id and r.removed_total == s.removed_total
        sub.Free()
    comm.barrier()


def test_checkpoint_replaces_the_previous_one(shared_tmp):
    """A second checkpoint at the same path replaces the first: its pieces are gone,
    the restart gives the new state."""
    s = make_swarm(comm)
    d = checkpoint(s, shared_tmp / "again")
    first = sorted(f.name for f in d.glob("*.npy")) if comm.rank == 0 else None
    s.fields["a"][:] *= 2
    checkpoint(s, shared_tmp / "again")
    if comm.rank == 0:
        now = sorted(f.name for f in d.glob("*.npy"))
        assert len(now) == comm.size and not set(now) & set(first)
    for a, b in zip(all_by_id(restart(d, s.mesh)), all_by_id(s)):
        assert np.array_equal(a, b)


def test_checkpoint_extra_is_in_the_index(shared_tmp):
    """``extra`` comes back from read_extra on every rank; one that JSON cannot hold
    raises TypeError on every rank and leaves the checkpoint as it was."""
    s = make_swarm(comm)
    d = checkpoint(s, shared_tmp / "extra", extra={"state": "s_1.npz", "n": [1, 2]})
    assert read_extra(d) == {"state": "s_1.npz", "n": [1, 2]}
    with pytest.raises(TypeError, match="JSON-serialisable"):
        checkpoint(s, d, extra={"bad": {1, 2}})
    with pytest.raises(TypeError, match="must be a dict"):
        checkpoint(s, d, extra=[1])
    assert read_extra(d) == {"state": "s_1.npz", "n": [1, 2]}
    assert read_extra(checkpoint(s, shared_tmp / "no_extra")) is None


@pytest.mark.parametrize(
    "other, what",
    [
        (lambda: dolfinx.mesh.create_unit_square(comm, 6, 7), "num_cells"),
        (
            lambda: dolfinx.mesh.create_unit_square(
                comm, 6, 6, cell_type=dolfinx.mesh.CellType.quadrilateral
            ),
            "num_cells",
        ),
        (lambda: dolfinx.mesh.create_rectangle(comm, [[0, 0], [2, 1]], [6, 6]), "geometry"),
        (
            lambda: dolfinx.mesh.create_unit_square(
                comm, 6, 6, diagonal=dolfinx.mesh.DiagonalType.left
            ),
            "geometry",
        ),
    ],
)
def test_restart_on_wrong_mesh_raises(shared_tmp, other, what):
    s = make_swarm(comm)
    f = checkpoint(s, shared_tmp / "ck2")
    with pytest.raises(ValueError, match=what):
        restart(f, other())


def test_restart_missing_file(shared_tmp):
    mesh = dolfinx.mesh.create_unit_square(comm, 2, 2)
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        restart(shared_tmp / "nope", mesh)


# ------------------------------------------------ errors are every rank's errors
def _bad_rank_note(r: int) -> str | None:
    """What the agreed message says about the failing rank (nothing extra serially)."""
    return re.escape(f"rank(s) {r} of {comm.size}: rank {r}: ") if comm.size > 1 else None


def _damage(kind: str, good, bad) -> None:
    """Rank 0 makes bad a damaged copy of the checkpoint directory good; returns the
    damaged file's name."""
    import json
    import pickle
    import shutil
    import zlib

    if comm.rank != 0:
        return None
    shutil.copytree(good, bad)
    index = bad / "index.json"
    meta = json.loads(index.read_text())
    last = bad / meta["pieces"][-1]["file"]
    if kind == "old_npz":
        shutil.rmtree(bad)
        np.savez(bad.with_suffix(".npz"), x=np.zeros(3))
        bad.with_suffix(".npz").rename(bad)
        return bad
    if kind == "no_index":
        index.unlink()
        return bad
    if kind in ("index_garbage", "index_empty", "index_truncated"):
        raw = index.read_bytes()
        index.write_bytes(
            {
                "index_garbage": np.random.default_rng(3)
                .integers(0, 256, 512, dtype=np.uint8)
                .tobytes(),
                "index_empty": b"",
                "index_truncated": raw[: len(raw) // 2],
            }[kind]
        )
        return index
    if kind in (
        "no_pieces",
        "format_version",
        "row_bytes",
        "crc_count",
        "field_dtype",
        "path_piece",
        "index_list",
    ):
        if kind == "no_pieces":
            del meta["pieces"]
        elif kind == "format_version":
            meta["format_version"] = 99
        elif kind == "row_bytes":
            meta["row_bytes"] += 8
        elif kind == "crc_count":
            meta["pieces"][-1]["crc32"].append(0)
        elif kind == "field_dtype":
            meta["fields"][0]["dtype"] = "object"
        elif kind == "path_piece":
            meta["pieces"][-1]["file"] = "../../etc/passwd.npy"
        elif kind == "index_list":
            meta = [meta]
        index.write_text(json.dumps(meta))
        return index
    rows = np.load(last)
    if kind == "piece_missing":
        last.unlink()
    elif kind == "piece_truncated":
        raw = last.read_bytes()
        last.write_bytes(raw[: len(raw) - 20])
    elif kind == "piece_garbage":
        last.write_bytes(np.random.default_rng(3).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    elif kind == "piece_pickle":
        last.write_bytes(pickle.dumps({"x": np.zeros((3, 2))}))
    elif kind == "piece_shape":
        np.save(last, rows[:, :-1])
    elif kind == "piece_dtype":
        np.save(last, rows.astype(np.uint16))
    elif kind == "piece_bitflip":
        rows[len(rows) // 2, 3] ^= 4
        np.save(last, rows)
    elif kind in ("bad_cell", "repeated_id"):
        gdim, tdim = meta["gdim"], meta["tdim"]
        c0 = 8 * (gdim + tdim)  # orig_cell column, then ids
        col = rows[:, c0 : c0 + 16].copy().view(np.int64)
        if kind == "bad_cell":
            col[0, 0] = 10**6
        else:
            col[1, 1] = col[0, 1]
        rows[:, c0 : c0 + 16] = col.view(np.uint8)
        np.save(last, rows)
        meta["pieces"][-1]["crc32"] = [
            zlib.crc32(np.ascontiguousarray(rows[i : i + meta["block_rows"]]))
            for i in range(0, len(rows), meta["block_rows"])
        ]
        index.write_text(json.dumps(meta))
    return last


# kind, exception, what the message says; the damaged file is named in it
_BAD = [
    ("old_npz", ValueError, "is a file, not a checkpoint directory"),
    ("no_index", FileNotFoundError, "has no index.json"),
    ("index_garbage", ValueError, "is not a checkpoint index: not JSON text"),
    ("index_empty", ValueError, "is not a checkpoint index: not JSON text"),
    ("index_truncated", ValueError, "is not a checkpoint index: not JSON text"),
    ("index_list", ValueError, "must be a JSON object, got list"),
    ("no_pieces", ValueError, "lacks the entries ['pieces']"),
    ("format_version", ValueError, "format_version=99, this code reads format_version=2"),
    ("row_bytes", ValueError, "row_bytes="),
    ("crc_count", ValueError, "CRC blocks"),
    ("field_dtype", ValueError, "has dtype 'object'"),
    ("path_piece", ValueError, "is not a .npy file name inside the checkpoint directory"),
    ("piece_missing", FileNotFoundError, "is missing"),
    ("piece_truncated", ValueError, "is not a readable checkpoint piece"),
    ("piece_garbage", ValueError, "is not a readable checkpoint piece: not a .npy file"),
    ("piece_pickle", ValueError, "is not a readable checkpoint piece: not a .npy file"),
    ("piece_shape", ValueError, "the index says uint8 of shape"),
    ("piece_dtype", ValueError, "the index says uint8 of shape"),
    ("piece_bitflip", ValueError, "is corrupt: rows 0.."),
    ("bad_cell", ValueError, "cell indices outside"),
    ("repeated_id", ValueError, "repeated particle ids"),
]


@pytest.mark.parametrize("kind, exc, what", _BAD, ids=[b[0] for b in _BAD])
def test_restart_damaged_checkpoint_raises_on_every_rank(shared_tmp, kind, exc, what):
    """Whatever is wrong with the index (read by rank 0) or a piece (read by the rank
    whose rows it holds), every rank raises the same exception naming the file and the
    defect (never BadZipFile, KeyError or a pickle message)."""
    s = make_swarm(comm)
    good = checkpoint(s, shared_tmp / "good")
    bad = comm.bcast(_damage(kind, good, shared_tmp / f"bad_{kind}"), root=0)
    comm.barrier()
    with pytest.raises(exc) as e:
        restart(shared_tmp / f"bad_{kind}", s.mesh)
    msg = str(e.value)
    assert str(bad) in msg and what in msg, msg
    assert "KeyError" not in msg and "pickle" not in msg.replace("piece_pickle", ""), msg
    # The good checkpoint still restarts (nothing stuck in a collective).
    assert restart(good, s.mesh).num_global == s.num_global


def test_restart_missing_file_on_rank_0_only(shared_tmp):
    """Ranks name different paths: rank 0's (missing) is read, and every rank raises."""
    s = make_swarm(comm)
    good = checkpoint(s, shared_tmp / "ck_here")
    mine = shared_tmp / "missing" if comm.rank == 0 else good
    with pytest.raises(FileNotFoundError, match=_bad_rank_note(0)) as e:
        restart(mine, s.mesh)
    assert f"no checkpoint at {shared_tmp / 'missing'}" in str(e.value)


def test_checkpoint_unwritable_path_raises_on_every_rank(shared_tmp):
    s = make_swarm(comm)
    blocker = shared_tmp / "a_file"
    if comm.rank == 0:
        blocker.write_text("not a directory")
    comm.barrier()
    with pytest.raises(OSError) as e:  # every rank fails to write its piece there
        checkpoint(s, blocker / "sub" / "ck")
    assert "a_file" in str(e.value)
    if comm.size > 1:
        assert f"rank(s) {', '.join(map(str, range(comm.size)))} of {comm.size}" in str(e.value)
    # The swarm can still be checkpointed elsewhere and restarted.
    f = checkpoint(s, shared_tmp / "ok" / "ck")
    assert restart(f, s.mesh).num_global == s.num_global


def test_failed_piece_write_raises_everywhere_and_keeps_old_checkpoint(shared_tmp, monkeypatch):
    """np.save fails on the last rank (a full disk): every rank raises, the earlier
    checkpoint at that path is intact and restarts bitwise, no new piece is left."""
    s = make_swarm(comm)
    path = shared_tmp / "ck_full"
    d = checkpoint(s, path)
    before = {f.name: f.read_bytes() for f in d.iterdir()} if comm.rank == 0 else None
    ref = all_by_id(s)
    bad = comm.size - 1
    if comm.rank == bad:

        def full_disk(file, *args, **kwargs):
            with open(file, "wb") as fh:
                fh.write(b"\x93NUMPY half")
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(np, "save", full_disk)
    s.fields["a"][:] += 1.0
    with pytest.raises(OSError, match="No space left on device") as e:
        checkpoint(s, path)
    if comm.size > 1:
        assert f"rank(s) {bad} of {comm.size}" in str(e.value)
    monkeypatch.undo()
    comm.barrier()
    if comm.rank == 0:
        assert {f.name: f.read_bytes() for f in d.iterdir()} == before
    comm.barrier()
    r = restart(d, s.mesh)  # the old state, bitwise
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
        assert text.count("<DataSet") == 2 * comm.size  # a piece per rank and time
        assert (
            'timestep="0.0"' in text and 'timestep="2.0"' in text and 'timestep="1.0"' not in text
        )
        assert f'file="p_000001_r{comm.size - 1}.vtp"' in text
        assert not (path.parent / "p_000002_r0.vtp").exists()
    comm.barrier()


def test_repeat_check_by_count_table_and_by_sort():
    from mpic_fenicsx.swarm.checkpoint import _has_repeats

    keys = np.array([5, 0, 3, 9, 1], dtype=np.int64)
    for bound in (10, 10**12):  # a count table, a sort
        assert not _has_repeats(keys, bound)
        assert _has_repeats(np.append(keys, 3), bound)
    assert not _has_repeats(keys[:1], 10) and not _has_repeats(keys[:0], 10)
