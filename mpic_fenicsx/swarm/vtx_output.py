"""Particle output as ADIOS2 BP files in the VTX schema, beside DOLFINx's VTX mesh output.

The ``adios2`` wheel on PyPI is built without MPI (``adios2.is_built_with_mpi`` is
False), so ranks cannot write blocks of one shared BP file. :func:`write_vtx` therefore
writes one BP file per rank, ``<path>_r<rank>.bp``, each a complete VTX data set that
ParaView's ADIOS2 VTX reader opens (open the pieces together to see every rank's
particles). Every call appends one step: the particles as VTK_VERTEX cells of an
unstructured grid (``geometry``, count-prefixed ``connectivity``, ``types``), the time
as ``step`` (the ``TIME`` array of the schema), and as point data the global ``id``, the
``rank`` and every field (vectors of length 2 padded to 3, other shapes flattened row by
row), exact in their own dtypes. The schema is the ``vtk.xml`` attribute.

``adios2`` is imported only here, after DOLFINx: the DOLFINx wheel bundles its own
``libadios2`` (built with MPI, used by ``dolfinx.io.VTXWriter``), and a process that
imports the PyPI ``adios2`` before ``dolfinx`` cannot import ``dolfinx`` any more
(``undefined symbol ... HDF5Common_MPI_API``).

A later process writing to the same path appends its steps to the existing files (a
restarted run continues the series; no step is removed). The piece count must then be
the same; a different number of ranks raises.
"""

from __future__ import annotations

import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from mpic_fenicsx.parallel import agreed
from mpic_fenicsx.swarm.vtk_output import point_arrays

__all__ = ["vtx_schema", "write_vtx"]

#: VTK cell type of a particle.
VTK_VERTEX = 1

#: Base paths written in this process (the first write of a process appends or creates).
_OPENED: set[str] = set()


def vtx_schema(names: list[str]) -> str:
    """The ``vtk.xml`` attribute: an unstructured grid of vertices with point data names.

    Not collective.

    Args:
        names: Point-data array names.

    Returns:
        The XML text.
    """
    arrays = "".join(f"        <DataArray Name={quoteattr(n)} />\n" for n in names)
    return (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="UnstructuredGrid" version="0.1">\n  <UnstructuredGrid>\n'
        '    <Piece NumberOfPoints="NumberOfNodes" NumberOfCells="NumberOfCells">\n'
        '      <Points>\n        <DataArray Name="geometry" />\n      </Points>\n'
        '      <Cells>\n        <DataArray Name="connectivity" />\n'
        '        <DataArray Name="types" />\n      </Cells>\n'
        f"      <PointData>\n{arrays}"
        '        <DataArray Name="TIME">step</DataArray>\n      </PointData>\n'
        "    </Piece>\n  </UnstructuredGrid>\n</VTKFile>\n"
    )


def _base(path: str | os.PathLike) -> Path:
    p = Path(path)
    return p.with_suffix("") if p.suffix == ".bp" else p


def write_vtx(swarm, path: str | os.PathLike, t: float = 0.0, engine: str = "BP5") -> list[Path]:
    """Append one step of the particles and all fields to per-rank VTX (ADIOS2) files.

    Collective (every rank writes its own file; the outcome is agreed). A rank that
    cannot write raises on every rank, naming it. Needs the ``adios2`` package
    (``pip install mpic_fenicsx[vtx]``).

    Args:
        swarm: The swarm.
        path: Output path without suffix (or ending in ``.bp``).
        t: Time of this step.
        engine: ADIOS2 engine, ``"BP5"`` (default) or ``"BP4"``.

    Returns:
        The files of all ranks, ``<path>_r<rank>.bp``, the same list on every rank.

    Raises:
        ValueError: unknown engine, or existing files at the path written by another
            number of ranks (on every rank).
        ImportError: (on every rank) adios2 is not installed.
        OSError: (or another error, on every rank) a file could not be written.
    """
    if engine not in ("BP5", "BP4"):
        raise ValueError(f"unknown engine={engine!r}; expected 'BP5' or 'BP4'")
    comm = swarm.comm
    base = _base(path).absolute()
    files = [base.parent / f"{base.name}_r{r}.bp" for r in range(comm.size)]
    mine = files[comm.rank]
    key = str(base)
    arrays = point_arrays(swarm)
    n = swarm.num_local
    what = f"write_vtx({str(path)!r})"
    with agreed(comm, what):
        import adios2

        if key not in _OPENED and comm.rank == 0:
            extra = base.parent / f"{base.name}_r{comm.size}.bp"
            if extra.exists():
                raise ValueError(
                    f"{extra} exists: the VTX files at {base} were written by more than "
                    f"{comm.size} ranks"
                )
        mode = "a" if (key in _OPENED or mine.exists()) else "w"
        if mode == "a" and key not in _OPENED and comm.rank > 0 and not files[0].exists():
            raise ValueError(
                f"{mine} exists but {files[0]} does not: written by another number of ranks"
            )
        pts = np.zeros((n, 3))
        pts[:, : swarm.x.shape[1]] = swarm.x
        conn = np.column_stack([np.ones(n, np.int64), np.arange(n, dtype=np.int64)])
        base.parent.mkdir(parents=True, exist_ok=True)
        io = adios2.Adios().declare_io(f"mpic_fenicsx particles {mine}")
        io.set_engine(engine)
        with adios2.Stream(io, str(mine), mode) as s:
            if mode == "w":
                s.write_attribute("vtk.xml", vtx_schema([a for a, _ in arrays]))
            s.begin_step()
            s.write("step", float(t))
            s.write("NumberOfNodes", np.array([n], np.uint64), [], [], [1])
            s.write("NumberOfCells", np.array([n], np.uint64), [], [], [1])
            s.write("types", np.array([VTK_VERTEX], np.uint32), [], [], [1])
            s.write("geometry", pts, [], [], [n, 3])
            s.write("connectivity", conn, [], [], [n, 2])
            for a, v in arrays:
                v = np.ascontiguousarray(v)
                s.write(a, v, [], [], list(v.shape))
            s.end_step()
    _OPENED.add(key)
    return files
