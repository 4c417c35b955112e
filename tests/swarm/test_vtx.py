"""VTX (ADIOS2 BP) particle output: per-rank files read back exactly with adios2."""

from mpi4py import MPI

# after dolfinx: the DOLFINx wheel bundles its own libadios2 (with MPI), and the PyPI
# adios2 loaded first would shadow it (``import dolfinx`` then fails)
import adios2  # the `test` extra installs it
import dolfinx
import numpy as np
import pytest

from mpic_fenicsx.swarm import Swarm
from mpic_fenicsx.swarm.vtk_output import point_arrays
from mpic_fenicsx.swarm.vtx_output import write_vtx

comm = MPI.COMM_WORLD


@pytest.fixture
def shared_tmp(tmp_path):
    return comm.bcast(tmp_path, root=0)


def _swarm():
    mesh = dolfinx.mesh.create_unit_square(comm, 5, 5)
    s = Swarm.fill(mesh, 4, seed=2)
    s.add_field("a")
    s.add_field("mat", dtype=np.int32)
    s.add_field("T", shape=(2, 2))
    s.fields["a"][:] = np.sin(9 * s.x[:, 0]) / 7
    s.fields["mat"][:] = (s.ids % 5).astype(np.int32)
    s.fields["T"][:] = s.x[:, :, None] * s.x[:, None, :] - 1 / 3
    return s


def _local_arrays(s):
    pts = np.zeros((s.num_local, 3))
    pts[:, :2] = s.x
    return {"geometry": pts, **dict(point_arrays(s))}


def _read_step(f, k):
    out = {}
    for name in ("geometry", "id", "rank", "a", "mat", "T", "connectivity"):
        v = f.inquire_variable(name)
        v.set_step_selection([k, 1])
        v.set_block_selection(0)
        out[name] = f.read(v)
    st = f.inquire_variable("step")
    st.set_step_selection([k, 1])
    out["step"] = float(np.asarray(f.read(st)).ravel()[0])
    return out


def test_vtx_series_reads_back_exactly_and_continues_after_restart(shared_tmp):
    from mpic_fenicsx.swarm import vtx_output

    s = _swarm()
    path = shared_tmp / "vtx" / "particles"
    want = []
    for t in (0.0, 0.5):
        files = write_vtx(s, path, t=t)
        want.append(_local_arrays(s))
        s.x = s.x * 0.95 + 0.02
        s.relocate()
    vtx_output._OPENED.discard(str(path.absolute()))  # a new process continues the files
    files = write_vtx(s, path, t=1.0)
    want.append(_local_arrays(s))
    assert files == [path.absolute().parent / f"particles_r{r}.bp" for r in range(comm.size)]
    with adios2.FileReader(str(files[comm.rank])) as f:  # every rank reads its own file
        assert f.num_steps() == 3
        schema = f.read_attribute("vtk.xml")
        assert 'NumberOfCells="NumberOfCells"' in schema and '<DataArray Name="T" />' in schema
        for k, t in enumerate((0.0, 0.5, 1.0)):
            got = _read_step(f, k)
            assert got["step"] == t
            for name, arr in want[k].items():
                assert got[name].dtype == arr.dtype, name
                assert np.array_equal(got[name].reshape(arr.shape), arr), name
            n = len(want[k]["id"])
            assert np.array_equal(
                got["connectivity"].reshape(n, 2), np.column_stack([np.ones(n), np.arange(n)])
            )


def test_vtx_bad_engine():
    with pytest.raises(ValueError, match="unknown engine='HDF5'"):
        write_vtx(_swarm(), "unused", engine="HDF5")
