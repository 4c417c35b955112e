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

from mpic_fenicsx.parallel import agreed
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
    """Write the particles and all fields for ParaView.

    Collective. Every rank writes its own piece; rank 0 writes the ``.pvtp`` and the
    ``.pvd`` index. A rank that cannot write (an unwritable or invalid directory, a
    full disk) makes every rank raise the same exception, naming that rank and the
    path; the ``.pvd`` index and the call counter of ``path`` are then unchanged.

    Args:
        swarm: The swarm.
        path: Output path without suffix (or ending in ``.pvd``); files
            ``<path>.pvd``, ``<path>_<k>.pvtp`` and ``<path>_<k>_r<rank>.vtp`` are
            written, k counting the successful calls with this path.
        t: Time of this output; a repeated time replaces its earlier entry.

    Returns:
        The path of the ``.pvd`` file.

    Raises:
        OSError: (or a subclass, on every rank) a file could not be written.
    """
    comm = swarm.comm
    base = _base(path).absolute()
    key = str(base)
    t = float(t)
    k = _COUNTERS.get(key, 0)
    stem = f"{base.name}_{k:06d}"
    entries = [e for e in _PVD_ENTRIES.get(key, []) if e[0] != t]
    entries.append((t, f"{stem}.pvtp"))
    entries.sort(key=lambda e: e[0])
    arrays = _point_arrays(swarm)
    with agreed(comm, f"write({str(path)!r})"):
        n = swarm.num_local
        pts = np.zeros((n, 3))
        pts[:, : swarm.x.shape[1]] = swarm.x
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
        base.parent.mkdir(parents=True, exist_ok=True)
        (base.parent / f"{stem}_r{comm.rank}.vtp").write_text(piece)
    with agreed(comm, f"write({str(path)!r})"):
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
            ds = "".join(f'<DataSet timestep="{tt!r}" part="0" file="{f}"/>\n' for tt, f in entries)
            _write_atomically(
                base.with_suffix(".pvd"),
                '<?xml version="1.0"?>\n<VTKFile type="Collection" version="1.0" byte_order="LittleEndian">\n'
                f"<Collection>\n{ds}</Collection>\n</VTKFile>\n",
            )
    # Only a write that succeeded on every rank advances the counter and the index.
    _COUNTERS[key] = k + 1
    _PVD_ENTRIES[key] = entries
    return base.with_suffix(".pvd")


def _write_atomically(path: Path, text: str) -> None:
    """Write a text file through a temporary file and a rename (no half-written index)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


_COUNTERS: dict[str, int] = {}


# --------------------------------------------------------- checkpoint/restart
def mesh_fingerprint(mesh: dolfinx.mesh.Mesh) -> dict:
    """Partition-independent description of a mesh.

    Collective (one allreduce).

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
    """Save every particle and field exactly to one ``.npz``.

    Collective. Every rank sends its particles to rank 0, which writes the file
    (through a temporary file and a rename, so an existing checkpoint is never left
    half-written). The weight scheme (:meth:`Swarm.set_weights`) and an attached
    population control (its parameters and its call counter, which keys its random
    draws) are saved too, so that a restarted swarm integrates and repopulates as the
    saved one would.

    Args:
        swarm: The swarm.
        path: The file to write (``.npz`` is appended unless present). Rank 0's path
            is the one written.

    Returns:
        The file written, the same on every rank.

    Raises:
        OSError: (or a subclass, on every rank) rank 0 could not write the file, e.g.
            its directory cannot be created or is not writable.
    """
    from mpic_fenicsx.compat import versions

    comm = swarm.comm
    fp = mesh_fingerprint(swarm.mesh)
    vers = versions()
    orig = np.asarray(swarm.mesh.topology.original_cell_index, dtype=np.int64)[swarm.cells]
    names = list(swarm.fields)
    local = [swarm.x, swarm.X, orig, swarm.ids] + [swarm.fields[k] for k in names]
    gathered = comm.gather(local, root=0)
    out = comm.bcast(_npz_path(path), root=0)
    with agreed(comm, f"checkpoint({str(out)!r})"):
        if comm.rank == 0:
            cols = [np.concatenate([g[i] for g in gathered]) for i in range(len(local))]
            order = np.argsort(cols[3], kind="stable")
            cols = [c[order] for c in cols]
            meta = {
                "format_version": FORMAT_VERSION,
                "fields": [
                    {"name": k, "dtype": str(swarm.fields[k].dtype), "shape": list(swarm.fields[k].shape[1:])}
                    for k in names
                ],
                "next_id": int(swarm._next_id),
                "removed_total": int(swarm.removed_total),
                "mesh": fp,
                "versions": vers,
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
            try:
                np.savez(tmp, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
                os.replace(tmp, out)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
    return out


#: Meta entries every checkpoint of FORMAT_VERSION has.
_META_KEYS = ("format_version", "fields", "next_id", "removed_total", "mesh")
_FINGERPRINT_KEYS = ("num_cells", "num_vertices", "cell_type", "geometry_degree", "gdim", "geometry_sums")
_FIELD_DTYPES = ("float64", "int32")


def _read_checkpoint(p: Path, tdim: int, gdim: int) -> tuple[dict, dict[str, np.ndarray]]:
    """Read and validate a checkpoint file (local; rank 0 only).

    Raises:
        FileNotFoundError: no file at p.
        ValueError: p is not a checkpoint this code reads (not an npz, truncated,
            pickled data, missing or malformed entries, other format version).
    """
    if not p.exists():
        raise FileNotFoundError(f"no checkpoint at {p}")
    if p.is_dir():
        raise IsADirectoryError(f"checkpoint path {p} is a directory, not a file")
    try:
        f = np.load(p, allow_pickle=False)
        if not isinstance(f, np.lib.npyio.NpzFile):
            raise ValueError("the file holds a single .npy array, not an .npz archive")
        with f:
            data = {k: f[k] for k in f.files}
    except PermissionError as e:
        raise PermissionError(f"checkpoint {p} cannot be read: {e}") from e
    except Exception as e:  # noqa: BLE001 - zipfile, zlib, numpy format and pickle errors
        raise ValueError(
            f"{p} is not a readable checkpoint (a truncated, corrupt or foreign file?): {type(e).__name__}: {e}"
        ) from e
    bad = _bad_entries(data, tdim, gdim)
    if bad:
        raise ValueError(f"{p} is not a valid checkpoint: {bad}")
    return data.pop("_meta"), data


def _bad_entries(data: dict, tdim: int, gdim: int) -> str:
    """What is wrong with the arrays of a loaded checkpoint ('' if nothing); sets '_meta'."""
    if "meta" not in data:
        return f"it has no 'meta' entry (entries: {sorted(data)})"
    raw = data.pop("meta")
    if raw.dtype != np.uint8 or raw.ndim != 1:
        return f"'meta' must be a 1-d uint8 array of JSON text, got {raw.dtype} shape {raw.shape}"
    try:
        meta = json.loads(raw.tobytes().decode())
    except (UnicodeDecodeError, ValueError) as e:
        return f"'meta' is not JSON text ({e})"
    if not isinstance(meta, dict):
        return f"'meta' must be a JSON object, got {type(meta).__name__}"
    missing = [k for k in _META_KEYS if k not in meta]
    if missing:
        return f"'meta' lacks {missing}"
    if meta["format_version"] != FORMAT_VERSION:
        return f"format_version={meta['format_version']!r}, this code reads format_version={FORMAT_VERSION}"
    fp = meta["mesh"]
    if not isinstance(fp, dict) or any(k not in fp for k in _FINGERPRINT_KEYS):
        return f"'meta' has no complete mesh fingerprint (needs {list(_FINGERPRINT_KEYS)})"
    try:
        specs = [(f["name"], str(f["dtype"]), tuple(int(v) for v in f["shape"])) for f in meta["fields"]]
        for v in (meta["next_id"], meta["removed_total"], fp["num_cells"]):
            int(v)
    except (KeyError, TypeError, ValueError) as e:
        return f"'meta' has malformed entries ({type(e).__name__}: {e})"
    for name, dt, _ in specs:
        if dt not in _FIELD_DTYPES:
            return f"field {name!r} has dtype {dt!r}; fields are {' or '.join(_FIELD_DTYPES)}"
    want = {"x": (np.float64, (gdim,)), "X": (np.float64, (tdim,)), "orig_cell": (np.int64, ()), "ids": (np.int64, ())}
    for name, dt, shape in specs:
        want[f"field_{name}"] = (np.dtype(dt), shape)
    n = len(data["ids"]) if "ids" in data and data["ids"].ndim == 1 else None
    for k, (dt, shape) in want.items():
        if k not in data:
            return f"it has no {k!r} entry"
        a = data[k]
        if a.dtype != dt or a.shape[1:] != shape or (n is not None and len(a) != n) or a.ndim == 0:
            return f"entry {k!r} has dtype {a.dtype} and shape {a.shape}, expected {np.dtype(dt)} and ({n}, *{shape})"
    for name, dt, shape in specs:
        d = data.get(f"default_{name}")
        if d is None or d.shape != shape or not np.can_cast(d.dtype, np.dtype(dt), casting="same_kind"):
            return f"entry 'default_{name}' is missing or does not match the field's dtype {dt} and shape {shape}"
    if not np.isfinite(data["x"]).all() or not np.isfinite(data["X"]).all():
        return "non-finite positions or reference coordinates"
    oc = data["orig_cell"]
    if len(oc) and (int(oc.min()) < 0 or int(oc.max()) >= int(fp["num_cells"])):
        return f"cell indices outside [0, {int(fp['num_cells'])})"
    if len(np.unique(data["ids"])) != len(data["ids"]):
        return "repeated particle ids"
    if meta.get("weight_scheme"):
        from mpic_fenicsx.quadrature.weights import _parse

        try:
            _parse(meta["weight_scheme"])
        except ValueError as e:
            return str(e)
    spec = meta.get("population_control")
    if spec:
        keys = ("min_per_cell", "max_per_cell", "seed", "jitter", "rounds", "calls", "totals")
        if not isinstance(spec, dict) or any(k not in spec for k in keys):
            return f"'population_control' must have the entries {list(keys)}"
    data["_meta"] = meta
    return ""


def restart(path: str | os.PathLike, mesh: dolfinx.mesh.Mesh):
    """Restore a checkpoint on a mesh, on any number of ranks.

    Collective. Rank 0 reads and checks the file; any failure there (no file, not an
    ``.npz``, truncated, pickled data, missing or malformed entries, another format
    version) and a mesh that does not match the checkpoint's fingerprint raise on
    every rank. The file rank 0 names is the one read.

    Args:
        path: The checkpoint (``.npz`` appended unless present).
        mesh: The mesh to restore on (the one checkpointed, on any partition).

    Returns:
        The restored :class:`~mpic_fenicsx.swarm.swarm.Swarm`.

    Raises:
        FileNotFoundError: no such checkpoint.
        ValueError: the file is not a checkpoint this code reads (the message names the
            file and what is wrong), or the mesh does not match the checkpoint's mesh
            fingerprint.
    """
    from mpic_fenicsx.swarm.swarm import Swarm

    comm = mesh.comm
    p = comm.bcast(_npz_path(path), root=0)
    tdim, gdim = mesh.topology.dim, mesh.geometry.dim
    meta = data = None
    with agreed(comm, f"restart({str(p)!r})"):
        if comm.rank == 0:
            meta, data = _read_checkpoint(p, tdim, gdim)
    meta = comm.bcast(meta, root=0)
    # Every rank compares the same meta with the same (reduced) fingerprint.
    _compare_fingerprints(meta["mesh"], mesh_fingerprint(mesh))

    swarm = Swarm.__new__(Swarm)
    swarm._init_empty(mesh)
    loc = swarm.locator
    specs = [(f["name"], np.dtype(f["dtype"]), tuple(f["shape"])) for f in meta["fields"]]
    templates = [np.zeros((0, gdim)), np.zeros((0, tdim)), np.zeros(0, np.int64), np.zeros(0, np.int64)]
    templates += [np.zeros((0, *shape), dt) for _, dt, shape in specs]

    # Owner rank and local index of every original cell.
    nown = loc.num_owned
    orig_own = np.asarray(mesh.topology.original_cell_index[:nown], dtype=np.int64)
    all_orig = comm.gather(orig_own, root=0)
    rows = pack_rows(templates)
    dest = np.zeros(0, np.int32)
    defaults = None
    with agreed(comm, f"restart({str(p)!r})"):
        if comm.rank == 0:
            ncg = meta["mesh"]["num_cells"]
            owner = np.full(ncg, -1, np.int32)
            for r, o in enumerate(all_orig):
                owner[o] = r
            cols = [data["x"], data["X"], data["orig_cell"], data["ids"]] + [data[f"field_{k}"] for k, _, _ in specs]
            rows = pack_rows(cols)
            dest = owner[data["orig_cell"]]
            defaults = {k: data[f"default_{k}"].astype(dt) for k, dt, _ in specs}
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
