"""Particle output as a VTK time series that ParaView and ``pyvista.read`` open.

:func:`write` produces VTK XML PolyData: every rank writes its own ``.vtp`` piece per
call (no gather) and rank 0 keeps a ``.pvd`` collection that lists, for every time, one
``DataSet`` per piece (``part`` = the rank that wrote it). ParaView opens the ``.pvd``
as a time series of multiblock data sets; ``pyvista.read(pvd)`` (or
``pyvista.get_reader(pvd)``, whose ``time_values`` are the times) returns a
``MultiBlock`` with one block per piece, which ``.combine()`` merges.

Points are VTK_VERTEX cells; every field is PointData (vectors of length 2 padded to
3, tensors flattened row by row), together with the global ``id`` and the ``rank``.
Arrays are base64-encoded binary (``header_type="UInt64"``), so values are exact.

A series continues across processes: the first write of a process to an existing
``.pvd`` keeps its entries with earlier times, drops those at the same or later times
(they belong to the run that was restarted from an earlier state; their files stay on
disk), and numbers its files after the highest number already in the directory, so no
file that the series still lists is overwritten. A process whose first time is at or
before every time of the existing series (a rerun from the start) begins a new series,
numbered from 0 again.
"""

from __future__ import annotations

import base64
import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from mpic_fenicsx.parallel import agreed

__all__ = ["point_arrays", "series_entries", "write"]

_VTK_TYPES = {
    np.dtype(np.float64): "Float64",
    np.dtype(np.int32): "Int32",
    np.dtype(np.int64): "Int64",
    np.dtype(np.uint8): "UInt8",
}

#: (time, part, file) entries of every .pvd written in this process, by absolute base path.
_PVD_ENTRIES: dict[str, list[tuple[float, int, str]]] = {}
#: Next file number of every base path written in this process.
_COUNTERS: dict[str, int] = {}


def _b64(a: np.ndarray) -> str:
    raw = np.ascontiguousarray(a).tobytes()
    return base64.b64encode(np.uint64(len(raw)).tobytes() + raw).decode("ascii")


def _data_array(name: str, a: np.ndarray) -> str:
    ncomp = 1 if a.ndim == 1 else int(np.prod(a.shape[1:]))
    return (
        f'<DataArray type="{_VTK_TYPES[a.dtype]}" Name="{name}" '
        f'NumberOfComponents="{ncomp}" format="binary">'
        f"{_b64(a)}</DataArray>"
    )


def point_arrays(swarm) -> list[tuple[str, np.ndarray]]:
    """The point-data arrays written for the local particles, as VTK shapes them.

    Not collective. ``id`` (int64) and ``rank`` (int32) first, then every field:
    scalars (n,), vectors of length 2 padded with a zero third component, other
    shapes flattened row by row to (n, prod(shape)).

    Args:
        swarm: The swarm.

    Returns:
        (name, array) pairs.
    """
    n = swarm.num_local
    out = [("id", swarm.ids.astype(np.int64)), ("rank", np.full(n, swarm.comm.rank, np.int32))]
    for k, v in swarm.fields.items():
        if v.ndim == 2 and v.shape[1] == 2:
            v = np.concatenate([v, np.zeros((n, 1), v.dtype)], axis=1)
        elif v.ndim > 2:
            v = v.reshape(n, int(np.prod(v.shape[1:])))
        out.append((k, np.ascontiguousarray(v)))
    return out


def _base(path: str | os.PathLike) -> Path:
    p = Path(path)
    return p.with_suffix("") if p.suffix in (".pvd", ".pvtp", ".vtp") else p


def _piece_xml(swarm, arrays) -> str:
    n = swarm.num_local
    pts = np.zeros((n, 3))
    pts[:, : swarm.x.shape[1]] = swarm.x
    return (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian" header_type="UInt64">\n'
        f'<PolyData><Piece NumberOfPoints="{n}" NumberOfVerts="{n}" NumberOfLines="0" '
        'NumberOfStrips="0" NumberOfPolys="0">\n'
        "<PointData>" + "".join(_data_array(a, v) for a, v in arrays) + "</PointData>\n"
        "<Points>" + _data_array("Points", pts) + "</Points>\n"
        "<Verts>"
        + _data_array("connectivity", np.arange(n, dtype=np.int64))
        + _data_array("offsets", np.arange(1, n + 1, dtype=np.int64))
        + "</Verts>\n</Piece></PolyData>\n</VTKFile>\n"
    )


def series_entries(pvd: str | os.PathLike) -> list[tuple[float, int, str]]:
    """The (time, part, file) entries of a ``.pvd`` collection on disk.

    Not collective.

    Args:
        pvd: The ``.pvd`` file.

    Returns:
        The entries in file order.

    Raises:
        ValueError: the file is not a VTK collection (names the file).
    """
    try:
        root = ET.parse(pvd).getroot()
        coll = root.find("Collection")
        if root.tag != "VTKFile" or root.get("type") != "Collection" or coll is None:
            raise ValueError('the root is not <VTKFile type="Collection"> with a <Collection>')
        return [
            (float(e.get("timestep", 0)), int(e.get("part", 0)), str(e.attrib["file"]))
            for e in coll.findall("DataSet")
        ]
    except (ET.ParseError, ValueError, KeyError) as e:
        raise ValueError(
            f"{pvd} is not a VTK .pvd collection ({type(e).__name__}: {e}); "
            "remove it or write to another path"
        ) from e


def _continue_series(base: Path) -> tuple[int, list[tuple[float, int, str]]]:
    """File counter and entries of a series written by an earlier process (rank 0)."""
    pvd = base.with_suffix(".pvd")
    entries = series_entries(pvd) if pvd.exists() else []
    pat = re.compile(re.escape(base.name) + r"_(\d{6,})(?:_r\d+\.vtp|\.pvtp)$")
    used = [
        int(m.group(1))
        for f in (base.parent.iterdir() if base.parent.is_dir() else [])
        if (m := pat.match(f.name))
    ]
    return (max(used) + 1 if used else 0), entries


def write(swarm, path: str | os.PathLike, t: float = 0.0) -> Path:
    """Write the particles and all fields as one time of a VTK series.

    Collective. Every rank writes its own ``.vtp`` piece; rank 0 writes the ``.pvd``
    index (through a temporary file and a rename). A rank that cannot write (an
    unwritable or invalid directory, a full disk) makes every rank raise the same
    exception, naming that rank and the path; the ``.pvd`` index and the call counter
    of ``path`` are then unchanged.

    Args:
        swarm: The swarm.
        path: Output path without suffix (or ending in ``.pvd``); files
            ``<path>.pvd`` and ``<path>_<k>_r<rank>.vtp`` are written, k numbering
            the successful calls with this path (continuing after the files of an
            earlier run in the same directory).
        t: Time of this output; an earlier entry at the same time is replaced (and, at
            the first write of a process to an existing series, entries at later
            times are dropped: see the module docstring).

    Returns:
        The path of the ``.pvd`` file.

    Raises:
        OSError: (or a subclass, on every rank) a file could not be written.
        ValueError: (on every rank) an existing ``.pvd`` at the path is not a VTK
            collection.
    """
    comm = swarm.comm
    base = _base(path).absolute()
    key = str(base)
    t = float(t)
    what = f"write({str(path)!r})"
    first = key not in _COUNTERS
    state = None
    with agreed(comm, what):
        if first and comm.rank == 0:
            state = _continue_series(base)
    if first:
        state = comm.bcast(state, root=0)
        k, old = state
        entries = [e for e in old if e[0] < t]
        if not entries:
            k = 0  # nothing of the earlier series is kept: a new series (a rerun from its start)
    else:
        k = _COUNTERS[key]
        entries = [e for e in _PVD_ENTRIES[key] if e[0] != t]
    stem = f"{base.name}_{k:06d}"
    entries += [(t, r, f"{stem}_r{r}.vtp") for r in range(comm.size)]
    entries.sort(key=lambda e: (e[0], e[1]))
    arrays = point_arrays(swarm)
    with agreed(comm, what):
        base.parent.mkdir(parents=True, exist_ok=True)
        (base.parent / f"{stem}_r{comm.rank}.vtp").write_text(_piece_xml(swarm, arrays))
    with agreed(comm, what):
        if comm.rank == 0:
            ds = "".join(
                f'<DataSet timestep="{tt!r}" part="{p}" file="{f}"/>\n' for tt, p, f in entries
            )
            write_atomically(
                base.with_suffix(".pvd"),
                '<?xml version="1.0"?>\n'
                '<VTKFile type="Collection" version="1.0" byte_order="LittleEndian">\n'
                f"<Collection>\n{ds}</Collection>\n</VTKFile>\n",
            )
    # Only a write that succeeded on every rank advances the counter and the index.
    _COUNTERS[key] = k + 1
    _PVD_ENTRIES[key] = entries
    return base.with_suffix(".pvd")


def write_atomically(path: Path, text: str) -> None:
    """Write a text file through a temporary file and a rename (no half-written index).

    Not collective.
    """
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
