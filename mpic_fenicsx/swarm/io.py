"""Particle output for ParaView, and exact checkpoint / restart.

:func:`write` produces VTK XML PolyData: one ``.vtp`` piece per rank and a ``.pvtp``
per call, plus a ``.pvd`` time index listing every call made with the same path in this
process. Points are VTK_VERTEX cells; every field is PointData (vectors of length 2
padded to 3, tensors flattened), together with the global ``id`` and the ``rank``.
Arrays are base64-encoded binary (``header_type="UInt64"``).

:func:`checkpoint` gathers everything on rank 0 into one ``.npz`` (positions, reference
coordinates, original cell index, ids, fields with dtypes, shapes and defaults, the
next free id, versions, a mesh fingerprint). :func:`restart` reads it on rank 0 and
sends every particle straight to the rank that owns its original cell, so positions,
reference coordinates, ids and fields come back bitwise, on any number of ranks.
"""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path

import dolfinx
import numpy as np
from mpi4py import MPI

from mpic_fenicsx.swarm import seeding
from mpic_fenicsx.swarm.locate import pack_rows, unpack_rows

__all__ = ["write", "checkpoint", "restart", "mesh_fingerprint", "FORMAT_VERSION"]

#: Version of the checkpoint layout.
FORMAT_VERSION = 1

_VTK_TYPES = {np.dtype(np.float64): "Float64", np.dtype(np.int32): "Int32", np.dtype(np.int64): "Int64", np.dtype(np.uint8): "UInt8"}

#: Time entries of every .pvd written in this process, by absolute path.
_PVD_ENTRIES: dict[str, list[tuple[float, str]]] = {}


# ------------------------------------------------------------------ ParaView
def _b64(a: np.ndarray) -> str:
    raw = np.ascontiguousarray(a).tobytes()
    return base64.b64encode(np.uint64(len(raw)).tobytes() + raw).decode("ascii")


def _data_array(name: str, a: np.ndarray) -> str:
    ncomp = 1 if a.ndim == 1 else int(np.prod(a.shape[1:]))
    return (
        f'<DataArray type="{_VTK_TYPES[a.dtype]}" Name="{name}" NumberOfComponents="{ncomp}" format="binary">'
        f"{_b64(a)}</DataArray>"
    )


def _point_arrays(swarm) -> list[tuple[str, np.ndarray]]:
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


def write(swarm, path: str | os.PathLike, t: float = 0.0) -> Path:
    """Write the particles and all fields for ParaView (collective).

    Args:
        swarm: The swarm.
        path: Output path without suffix (or ending in ``.pvd``); files
            ``<path>.pvd``, ``<path>_<k>.pvtp`` and ``<path>_<k>_r<rank>.vtp`` are
            written, k counting the calls with this path.
        t: Time of this output; a repeated time replaces its earlier entry.

    Returns:
        The path of the ``.pvd`` file.
    """
    comm = swarm.comm
    base = _base(path).absolute()
    key = str(base)
    entries = _PVD_ENTRIES.setdefault(key, [])
    t = float(t)
    entries[:] = [e for e in entries if e[0] != t]
    k = _next_index(key)
    stem = f"{base.name}_{k:06d}"
    if comm.rank == 0:
        base.parent.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    n = swarm.num_local
    pts = np.zeros((n, 3))
    pts[:, : swarm.x.shape[1]] = swarm.x
    arrays = _point_arrays(swarm)
    piece = (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian" header_type="UInt64">\n'
        f'<PolyData><Piece NumberOfPoints="{n}" NumberOfVerts="{n}" NumberOfLines="0" NumberOfStrips="0" NumberOfPolys="0">\n'
        "<PointData>" + "".join(_data_array(a, v) for a, v in arrays) + "</PointData>\n"
        "<Points>" + _data_array("Points", pts) + "</Points>\n"
        "<Verts>"
        + _data_array("connectivity", np.arange(n, dtype=np.int64))
        + _data_array("offsets", np.arange(1, n + 1, dtype=np.int64))
        + "</Verts>\n</Piece></PolyData>\n</VTKFile>\n"
    )
    (base.parent / f"{stem}_r{comm.rank}.vtp").write_text(piece)
    comm.barrier()
    if comm.rank == 0:
        pdecl = "".join(
            f'<PDataArray type="{_VTK_TYPES[v.dtype]}" Name="{a}" NumberOfComponents="{1 if v.ndim == 1 else v.shape[1]}"/>'
            for a, v in arrays
        )
        pieces = "".join(f'<Piece Source="{stem}_r{r}.vtp"/>' for r in range(comm.size))
        (base.parent / f"{stem}.pvtp").write_text(
            '<?xml version="1.0"?>\n'
            '<VTKFile type="PPolyData" version="1.0" byte_order="LittleEndian" header_type="UInt64">\n'
            f'<PPolyData GhostLevel="0"><PPointData>{pdecl}</PPointData>'
            '<PPoints><PDataArray type="Float64" NumberOfComponents="3"/></PPoints>'
            f"{pieces}</PPolyData>\n</VTKFile>\n"
        )
        entries.append((t, f"{stem}.pvtp"))
        entries.sort(key=lambda e: e[0])
        ds = "".join(f'<DataSet timestep="{tt!r}" part="0" file="{f}"/>\n' for tt, f in entries)
        base.with_suffix(".pvd").write_text(
            '<?xml version="1.0"?>\n<VTKFile type="Collection" version="1.0" byte_order="LittleEndian">\n'
            f"<Collection>\n{ds}</Collection>\n</VTKFile>\n"
        )
    else:
        entries.append((t, f"{stem}.pvtp"))
    comm.barrier()
    return base.with_suffix(".pvd")


_COUNTERS: dict[str, int] = {}


def _next_index(key: str) -> int:
    k = _COUNTERS.get(key, 0)
    _COUNTERS[key] = k + 1
    return k


# --------------------------------------------------------- checkpoint/restart
def mesh_fingerprint(mesh: dolfinx.mesh.Mesh) -> dict:
    """Partition-independent description of a mesh (collective).

    Global cell and vertex counts, cell type, geometry degree and two geometry sums:
    the sum of all owned cell midpoints (node averages) and the same sum weighted by a
    hash of each cell's original index (which also checks the original numbering).
    """
    comm = mesh.comm
    tdim = mesh.topology.dim
    nown = mesh.topology.index_map(tdim).size_local
    dofmap = mesh.geometry.dofmaps[0][:nown]
    mid = mesh.geometry.x[dofmap].mean(axis=1) if nown else np.zeros((0, 3))
    orig = np.asarray(mesh.topology.original_cell_index[:nown], dtype=np.int64)
    w = seeding.hashed_uniform(12345, orig, 1, 0)
    sums = np.concatenate([mid.sum(axis=0), (w * mid).sum(axis=0)])
    sums = comm.allreduce(sums, op=MPI.SUM)
    return {
        "num_cells": int(mesh.topology.index_map(tdim).size_global),
        "num_vertices": int(mesh.topology.index_map(0).size_global),
        "cell_type": dolfinx.cpp.mesh.to_string(mesh.topology.cell_type),
        "geometry_degree": int(mesh.geometry.cmaps[0].degree),
        "gdim": int(mesh.geometry.dim),
        "geometry_sums": [float(v) for v in sums],
    }


def _compare_fingerprints(saved: dict, now: dict) -> None:
    for k in ("num_cells", "num_vertices", "cell_type", "geometry_degree", "gdim"):
        if saved[k] != now[k]:
            raise ValueError(f"checkpoint is for another mesh: {k} is {saved[k]!r} in the checkpoint, {now[k]!r} here")
    a, b = np.array(saved["geometry_sums"]), np.array(now["geometry_sums"])
    scale = max(1.0, float(np.abs(a).max()))
    if np.abs(a - b).max() > 1e-9 * scale:
        raise ValueError(
            f"checkpoint is for another mesh: geometry checksums {a.tolist()} in the checkpoint, {b.tolist()} here "
            f"(same counts but different node positions or cell numbering)"
        )


def _npz_path(path) -> Path:
    p = Path(path)
    return p if p.suffix == ".npz" else p.with_name(p.name + ".npz")


def checkpoint(swarm, path: str | os.PathLike) -> Path:
    """Save every particle and field exactly to one ``.npz`` (collective; rank 0 writes).

    The weight scheme (:meth:`Swarm.set_weights`) and an attached population control
    (its parameters and its call counter, which keys its random draws) are saved too,
    so that a restarted swarm integrates and repopulates as the saved one would.

    Returns:
        The file written (``path`` with ``.npz`` appended unless present).
    """
    from mpic_fenicsx.compat import versions

    comm = swarm.comm
    fp = mesh_fingerprint(swarm.mesh)
    orig = np.asarray(swarm.mesh.topology.original_cell_index, dtype=np.int64)[swarm.cells]
    names = list(swarm.fields)
    local = [swarm.x, swarm.X, orig, swarm.ids] + [swarm.fields[k] for k in names]
    gathered = comm.gather(local, root=0)
    out = _npz_path(path)
    if comm.rank == 0:
        cols = [np.concatenate([g[i] for g in gathered]) for i in range(len(local))]
        order = np.argsort(cols[3], kind="stable")
        cols = [c[order] for c in cols]
        meta = {
            "format_version": FORMAT_VERSION,
            "fields": [
                {"name": k, "dtype": str(swarm.fields[k].dtype), "shape": list(swarm.fields[k].shape[1:])} for k in names
            ],
            "next_id": int(swarm._next_id),
            "removed_total": int(swarm.removed_total),
            "mesh": fp,
            "versions": versions(),
            "ranks": comm.size,
            "weight_scheme": swarm._attached.get("weight_scheme"),
            "population_control": _population_spec(swarm.population_control),
        }
        arrays = {"x": cols[0], "X": cols[1], "orig_cell": cols[2], "ids": cols[3]}
        for i, k in enumerate(names):
            arrays[f"field_{k}"] = cols[4 + i]
            arrays[f"default_{k}"] = np.asarray(swarm._defaults[k])
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp.npz")
        np.savez(tmp, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
        os.replace(tmp, out)
    comm.barrier()
    return out


def restart(path: str | os.PathLike, mesh: dolfinx.mesh.Mesh):
    """Restore a checkpoint on a mesh, on any number of ranks (collective).

    Raises:
        ValueError: the mesh does not match the checkpoint's mesh fingerprint.
        FileNotFoundError: no such checkpoint.
    """
    from mpic_fenicsx.swarm.swarm import Swarm

    comm = mesh.comm
    p = _npz_path(path)
    meta = data = None
    err = None
    if comm.rank == 0:
        try:
            with np.load(p) as f:
                data = {k: f[k] for k in f.files}
            meta = json.loads(data.pop("meta").tobytes().decode())
        except FileNotFoundError as e:
            err = e
    err = comm.bcast(err, root=0)
    if err is not None:
        raise FileNotFoundError(f"no checkpoint at {p}") from err
    meta = comm.bcast(meta, root=0)
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"checkpoint format_version={meta.get('format_version')}, this code reads {FORMAT_VERSION}")
    _compare_fingerprints(meta["mesh"], mesh_fingerprint(mesh))

    swarm = Swarm.__new__(Swarm)
    swarm._init_empty(mesh)
    loc = swarm.locator
    tdim, gdim = mesh.topology.dim, mesh.geometry.dim
    specs = [(f["name"], np.dtype(f["dtype"]), tuple(f["shape"])) for f in meta["fields"]]
    templates = [np.zeros((0, gdim)), np.zeros((0, tdim)), np.zeros(0, np.int64), np.zeros(0, np.int64)]
    templates += [np.zeros((0, *shape), dt) for _, dt, shape in specs]

    # Owner rank and local index of every original cell.
    nown = loc.num_owned
    orig_own = np.asarray(mesh.topology.original_cell_index[:nown], dtype=np.int64)
    all_orig = comm.gather(orig_own, root=0)
    if comm.rank == 0:
        ncg = meta["mesh"]["num_cells"]
        owner = np.full(ncg, -1, np.int32)
        lidx = np.full(ncg, -1, np.int32)
        for r, o in enumerate(all_orig):
            owner[o] = r
            lidx[o] = np.arange(len(o), dtype=np.int32)
        cols = [data["x"], data["X"], data["orig_cell"], data["ids"]] + [data[f"field_{k}"] for k, _, _ in specs]
        rows = pack_rows(cols)
        dest = owner[data["orig_cell"]]
        defaults = {k: data[f"default_{k}"] for k, _, _ in specs}
    else:
        rows = pack_rows(templates)
        dest = np.zeros(0, np.int32)
        defaults = None
    defaults = comm.bcast(defaults, root=0)
    recv = loc.exchange_global(rows, dest)
    r = unpack_rows(recv, templates)
    x, X, orig, ids = r[0], r[1], r[2], r[3]
    order = np.argsort(orig_own)
    cells = order[np.searchsorted(orig_own, orig, sorter=order)].astype(np.int32) if len(orig) else np.zeros(0, np.int32)
    fields = {k: r[4 + i] for i, (k, _, _) in enumerate(specs)}
    swarm._fields = {k: v for k, v in fields.items()}
    swarm._defaults = {k: np.asarray(defaults[k]) for k, _, _ in specs}
    swarm._set_state(x, cells, X, ids, fields)
    swarm._next_id = int(meta["next_id"])
    swarm.removed_total = int(meta["removed_total"])
    from mpic_fenicsx.swarm.swarm import RelocationCounts

    swarm.creation_counts = RelocationCounts()
    if meta.get("weight_scheme"):
        swarm._attached["weight_scheme"] = str(meta["weight_scheme"])
    spec = meta.get("population_control")
    if spec:
        from mpic_fenicsx.swarm.population import PopulationControl

        pc = PopulationControl(spec["min_per_cell"], spec["max_per_cell"], seed=spec["seed"], jitter=spec["jitter"],
                               rounds=spec["rounds"])
        pc.calls = int(spec["calls"])
        pc.totals = {k: int(v) for k, v in spec["totals"].items()}
        pc.attach(swarm)
    return swarm


def _population_spec(pc) -> dict | None:
    if pc is None:
        return None
    return {"min_per_cell": pc.min_per_cell, "max_per_cell": pc.max_per_cell, "seed": pc.seed, "jitter": pc.jitter,
            "rounds": pc.rounds, "calls": int(pc.calls), "totals": {k: int(v) for k, v in pc.totals.items()}}
