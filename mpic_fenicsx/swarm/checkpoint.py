"""Exact, parallel checkpoint / restart of a swarm: one file per rank and an index.

A checkpoint is a directory::

    <path>/index.json           what the pieces hold (JSON, written last, by rank 0)
    <path>/<token>_r00000.npy   rank 0's particles: one (n, row_bytes) uint8 array
    <path>/<token>_r00001.npy   ...

Every rank writes its own particles as packed rows (positions, reference coordinates,
original cell index, id, every field; see :func:`~mpic_fenicsx.swarm.locate.pack_rows`),
so no rank ever holds more than its own particles. The index holds the row layout, the
field dtypes, shapes and defaults, the row count and the CRC-32 of every block of
:data:`BLOCK_ROWS` rows of every piece, the next free id, the mesh fingerprint, the weight
scheme and the population control.

:func:`restart` on ``M`` ranks reads the rows as ``M`` contiguous slices of the
concatenated pieces (rank m reads about N/M rows, whatever the number of pieces),
checks the CRCs of the blocks it read, and routes each particle to the rank owning its
original cell through a distributed directory (original cell ``o`` is looked up on rank
``o * M // num_cells``): two all-to-all exchanges, no gather. Positions, reference
coordinates, ids and fields come back bitwise on any number of ranks.

Writing is all or nothing: the pieces of a new checkpoint carry a fresh token, the index
is replaced atomically (a temporary file and a rename) once every piece is on disk, and
only then are the pieces of the checkpoint it replaces deleted; a failure on any rank
leaves the previous checkpoint at that path intact and readable.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import zlib
from pathlib import Path

from mpi4py import MPI

import dolfinx
import numpy as np

from mpic_fenicsx.parallel import agreed
from mpic_fenicsx.swarm import seeding
from mpic_fenicsx.swarm.locate import pack_rows, unpack_rows
from mpic_fenicsx.swarm.vtk_output import write_atomically

__all__ = [
    "BLOCK_ROWS",
    "FORMAT_VERSION",
    "INDEX_NAME",
    "checkpoint",
    "mesh_fingerprint",
    "read_extra",
    "restart",
]

#: Version of the checkpoint layout (1 was a single ``.npz`` written by rank 0).
FORMAT_VERSION = 2
#: Name of the index file inside a checkpoint directory.
INDEX_NAME = "index.json"
#: Rows per CRC-32 block of a piece.
BLOCK_ROWS = 1 << 16

_FIELD_DTYPES = ("float64", "int32")
_META_KEYS = (
    "format_version", "gdim", "tdim", "row_bytes", "block_rows", "fields", "pieces",
    "next_id", "removed_total", "mesh",
)  # fmt: skip
_FINGERPRINT_KEYS = (
    "num_cells",
    "num_vertices",
    "cell_type",
    "geometry_degree",
    "gdim",
    "geometry_sums",
)
_PC_KEYS = ("min_per_cell", "max_per_cell", "seed", "jitter", "rounds", "calls", "totals")


# ------------------------------------------------------------------ mesh
def mesh_fingerprint(mesh: dolfinx.mesh.Mesh) -> dict:
    """Partition-independent description of a mesh.

    Collective (one allreduce).

    Global cell and vertex counts, cell type, geometry degree and two geometry sums:
    the sum of all owned cell midpoints (node averages) and the same sum weighted by a
    hash of each cell's original index (which also checks the original numbering).

    Args:
        mesh: The mesh.

    Returns:
        A JSON-serialisable dict.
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
            raise ValueError(
                f"checkpoint is for another mesh: {k} is {saved[k]!r} in the checkpoint, "
                f"{now[k]!r} here"
            )
    a, b = np.array(saved["geometry_sums"], dtype=np.float64), np.array(now["geometry_sums"])
    scale = max(1.0, float(np.abs(a).max()))
    if np.abs(a - b).max() > 1e-9 * scale:
        raise ValueError(
            f"checkpoint is for another mesh: geometry checksums {a.tolist()} in the checkpoint, "
            f"{b.tolist()} here (same counts but different node positions or cell numbering)"
        )


# ------------------------------------------------------------- layout
def _templates(gdim: int, tdim: int, specs: list[tuple[str, np.dtype, tuple]]) -> list[np.ndarray]:
    """Empty arrays with the dtype and row shape of every packed column."""
    t = [np.zeros((0, gdim)), np.zeros((0, tdim)), np.zeros(0, np.int64), np.zeros(0, np.int64)]
    return t + [np.zeros((0, *shape), dt) for _, dt, shape in specs]


def _row_bytes(templates: list[np.ndarray]) -> int:
    return sum(t.dtype.itemsize * int(np.prod(t.shape[1:], dtype=np.int64)) for t in templates)


def _crcs(rows: np.ndarray, block: int) -> list[int]:
    return [
        zlib.crc32(np.ascontiguousarray(rows[i : i + block])) for i in range(0, len(rows), block)
    ]


def _resolve(path: str | os.PathLike) -> Path:
    """The checkpoint directory of a path (the directory, or its index file)."""
    p = Path(path)
    return p.parent if p.name == INDEX_NAME and p.is_file() else p


def _population_spec(pc) -> dict | None:
    if pc is None:
        return None
    return {
        "min_per_cell": pc.min_per_cell,
        "max_per_cell": pc.max_per_cell,
        "seed": pc.seed,
        "jitter": pc.jitter,
        "rounds": pc.rounds,
        "complete_moments": pc.complete_moments or False,
        "calls": int(pc.calls),
        "totals": {k: int(v) for k, v in pc.totals.items()},
    }


def _old_pieces(d: Path) -> list[str]:
    """Piece files named by an existing index at d (none if there is no readable index)."""
    try:
        meta = json.loads((d / INDEX_NAME).read_text())
        return [
            str(p["file"]) for p in meta["pieces"] if Path(str(p["file"])).name == str(p["file"])
        ]
    except Exception:
        return []


# ------------------------------------------------------------- checkpoint
def checkpoint(swarm, path: str | os.PathLike, extra: dict | None = None) -> Path:
    """Save every particle and field exactly: one file per rank and an index.

    Collective. Every rank writes its own particles (no rank holds more); rank 0
    writes the index once every piece is on disk. The weight scheme
    (:meth:`Swarm.set_weights`) and an attached population control (its parameters
    and its call counter, which keys its random draws) are saved too, so that a
    restarted swarm integrates and repopulates as the saved one would.

    A failure on any rank (a directory that cannot be created, a full disk) raises on
    every rank, naming the rank and the file; the checkpoint previously at ``path``
    is then left intact and the new pieces are removed.

    Args:
        swarm: The swarm.
        path: The checkpoint directory (created if needed; rank 0's path is used).
        extra: JSON-serialisable data stored in the index (rank 0's), so that it becomes
            current together with the particles (:func:`read_extra`); files that belong
            to the checkpoint can be named here and written before it.

    Returns:
        The checkpoint directory, the same on every rank.

    Raises:
        OSError: (or a subclass, on every rank) a file could not be written.
        TypeError: (on every rank) ``extra`` is not a JSON-serialisable dict.
        ValueError: the ranks hold different particle fields.
    """
    from mpic_fenicsx.compat import versions

    comm = swarm.comm
    d = Path(comm.bcast(str(Path(path)) if comm.rank == 0 else None, root=0)).absolute()
    with agreed(comm, "checkpoint extra"):
        if comm.rank == 0 and extra is not None:
            if not isinstance(extra, dict):
                raise TypeError(f"extra must be a dict, got {type(extra).__name__}")
            try:
                json.dumps(extra)
            except (TypeError, ValueError) as e:
                raise TypeError(f"extra is not JSON-serialisable: {e}") from e
    swarm._check_same_fields("checkpoint")
    swarm._agree_removed()
    fp = mesh_fingerprint(swarm.mesh)
    token = comm.bcast(secrets.token_hex(6) if comm.rank == 0 else None, root=0)
    names = list(swarm.fields)
    orig = np.asarray(swarm.mesh.topology.original_cell_index, dtype=np.int64)[swarm.cells]
    rows = pack_rows([swarm.x, swarm.X, orig, swarm.ids] + [swarm.fields[k] for k in names])
    piece = d / f"{token}_r{comm.rank:05d}.npy"
    what = f"checkpoint({str(d)!r})"
    try:
        with agreed(comm, what):
            d.mkdir(parents=True, exist_ok=True)
            np.save(piece, rows)
        mine = {"file": piece.name, "rows": len(rows), "crc32": _crcs(rows, BLOCK_ROWS)}
        pieces = comm.gather(mine, root=0)
        old: list[str] = []
        with agreed(comm, what):
            if comm.rank == 0:
                meta = {
                    "format_version": FORMAT_VERSION,
                    "gdim": int(swarm.mesh.geometry.dim),
                    "tdim": int(swarm.mesh.topology.dim),
                    "row_bytes": int(rows.shape[1]),
                    "block_rows": BLOCK_ROWS,
                    "fields": [
                        {
                            "name": k,
                            "dtype": str(swarm.fields[k].dtype),
                            "shape": list(swarm.fields[k].shape[1:]),
                            "default": np.asarray(swarm._defaults[k]).tolist(),
                        }
                        for k in names
                    ],
                    "pieces": pieces,
                    "num_particles": int(sum(p["rows"] for p in pieces)),
                    "next_id": int(swarm._next_id),
                    "removed_total": int(swarm.removed_total),
                    "mesh": fp,
                    "versions": versions(),
                    "ranks": comm.size,
                    "weight_scheme": swarm._attached.get("weight_scheme"),
                    "population_control": _population_spec(swarm.population_control),
                    "extra": extra,
                }
                old = _old_pieces(d)
                write_atomically(d / INDEX_NAME, json.dumps(meta, indent=1) + "\n")
    except BaseException:
        with contextlib.suppress(OSError):
            piece.unlink(missing_ok=True)
        raise
    if comm.rank == 0:
        keep = {p["file"] for p in pieces}
        for name in old:
            if name not in keep:
                (d / name).unlink(missing_ok=True)
    comm.barrier()
    return d


def read_extra(path: str | os.PathLike) -> dict | None:
    """The ``extra`` data of the checkpoint at ``path`` (None if it has none).

    Not collective: it reads the index on the calling rank.

    Raises:
        FileNotFoundError: no checkpoint at ``path``.
        ValueError: the index is not JSON.
    """
    index = _resolve(path) / INDEX_NAME
    if not index.exists():
        raise FileNotFoundError(f"no checkpoint at {index.parent}: it has no {INDEX_NAME}")
    try:
        meta = json.loads(index.read_text())
    except (UnicodeDecodeError, ValueError) as e:
        raise ValueError(f"{index} is not a checkpoint index: {e}") from e
    return meta.get("extra") if isinstance(meta, dict) else None


# ----------------------------------------------------------------- restart
def _validate_index(meta, tdim: int, gdim: int) -> str:
    """What is wrong with a parsed index ('' if nothing)."""
    if not isinstance(meta, dict):
        return f"it must be a JSON object, got {type(meta).__name__}"
    missing = [k for k in _META_KEYS if k not in meta]
    if missing:
        return f"it lacks the entries {missing}"
    if meta["format_version"] != FORMAT_VERSION:
        got = meta["format_version"]
        return f"format_version={got!r}, this code reads format_version={FORMAT_VERSION}"
    fp = meta["mesh"]
    if not isinstance(fp, dict) or any(k not in fp for k in _FINGERPRINT_KEYS):
        return f"it has no complete mesh fingerprint (needs {list(_FINGERPRINT_KEYS)})"
    if (meta["gdim"], meta["tdim"]) != (gdim, tdim):
        return (
            f"it is for gdim={meta['gdim']!r}, tdim={meta['tdim']!r}; "
            f"the mesh has gdim={gdim}, tdim={tdim}"
        )
    try:
        specs = [
            (str(f["name"]), str(f["dtype"]), tuple(int(v) for v in f["shape"]))
            for f in meta["fields"]
        ]
        for f in meta["fields"]:
            np.asarray(f["default"], dtype=np.float64)
        pieces = [
            (str(p["file"]), int(p["rows"]), [int(c) for c in p["crc32"]]) for p in meta["pieces"]
        ]
        nums = [int(meta[k]) for k in ("next_id", "removed_total", "row_bytes", "block_rows")]
        int(fp["num_cells"])
    except (KeyError, TypeError, ValueError) as e:
        return f"it has malformed entries ({type(e).__name__}: {e})"
    for name, dt, shape in specs:
        if dt not in _FIELD_DTYPES:
            return f"field {name!r} has dtype {dt!r}; fields are {' or '.join(_FIELD_DTYPES)}"
        if not name.isidentifier() or any(s < 1 for s in shape):
            return f"field {name!r} with shape {list(shape)} is not a particle field"
        d = np.asarray(
            next(f["default"] for f in meta["fields"] if f["name"] == name), dtype=np.float64
        )
        if d.shape != shape or not np.all(np.isfinite(d)):
            return f"the default of field {name!r} is not a finite value of shape {list(shape)}"
    want = _row_bytes(_templates(gdim, tdim, [(n, np.dtype(dt), s) for n, dt, s in specs]))
    if nums[2] != want:
        return f"row_bytes={nums[2]}, the fields and the mesh need {want}"
    if nums[3] < 1:
        return f"block_rows={nums[3]} must be >= 1"
    for name, rows, crc in pieces:
        if Path(name).name != name or not name.endswith(".npy"):
            return f"piece file {name!r} is not a .npy file name inside the checkpoint directory"
        if rows < 0 or len(crc) != -(-rows // nums[3]):
            return f"piece {name!r} has rows={rows} and {len(crc)} CRC blocks of {nums[3]} rows"
    spec = meta.get("population_control")
    if spec and (not isinstance(spec, dict) or any(k not in spec for k in _PC_KEYS)):
        return f"'population_control' must have the entries {list(_PC_KEYS)}"
    if meta.get("weight_scheme"):
        from mpic_fenicsx.quadrature.weights import _parse

        try:
            _parse(meta["weight_scheme"])
        except ValueError as e:
            return str(e)
    return ""


def _read_index(d: Path, tdim: int, gdim: int) -> dict:
    """Read and check a checkpoint's index (local).

    Raises:
        FileNotFoundError: no directory or no index.
        ValueError: the index is not one this code reads (names the file).
    """
    if not d.exists():
        raise FileNotFoundError(f"no checkpoint at {d}")
    if not d.is_dir():
        raise ValueError(
            f"{d} is a file, not a checkpoint directory (format {FORMAT_VERSION} checkpoints "
            f"are directories holding {INDEX_NAME} and one .npy piece per rank)"
        )
    index = d / INDEX_NAME
    if not index.exists():
        raise FileNotFoundError(
            f"no checkpoint at {d}: it has no {INDEX_NAME} (not a checkpoint, or its write failed)"
        )
    try:
        raw = index.read_bytes()
    except PermissionError as e:
        raise PermissionError(f"checkpoint index {index} cannot be read: {e}") from e
    try:
        meta = json.loads(raw.decode())
    except (UnicodeDecodeError, ValueError) as e:
        raise ValueError(
            f"{index} is not a checkpoint index: not JSON text ({type(e).__name__}: {e})"
        ) from e
    bad = _validate_index(meta, tdim, gdim)
    if bad:
        raise ValueError(f"{index} is not a valid checkpoint index: {bad}")
    return meta


def _open_piece(f: Path, n: int, width: int) -> np.ndarray:
    """Memory-map a piece and check it is a .npy of the indexed shape (local)."""
    if not f.exists():
        raise FileNotFoundError(f"checkpoint piece {f} is missing")
    with open(f, "rb") as fh:
        magic = fh.read(6)
    if magic != b"\x93NUMPY":
        raise ValueError(
            f"{f} is not a readable checkpoint piece: not a .npy file (it starts with {magic!r})"
        )
    try:
        arr = np.load(f, mmap_mode="r", allow_pickle=False)
    except Exception as e:
        raise ValueError(
            f"{f} is not a readable checkpoint piece (truncated?): {type(e).__name__}: {e}"
        ) from e
    if arr.dtype != np.uint8 or arr.shape != (n, width):
        raise ValueError(
            f"checkpoint piece {f} holds {arr.dtype} of shape {arr.shape}, "
            f"the index says uint8 of shape ({n}, {width})"
        )
    return arr


def _read_slice(d: Path, meta: dict, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows [lo, hi) of the concatenated pieces (CRCs checked) and the piece of each row.

    Local.

    Raises:
        FileNotFoundError: a piece is missing (names it).
        ValueError: a piece is not a .npy of the indexed shape, or a CRC differs (names it).
    """
    width, block = int(meta["row_bytes"]), int(meta["block_rows"])
    out, which = [], []
    start = 0
    for i, p in enumerate(meta["pieces"]):
        n = int(p["rows"])
        a, b = max(lo, start) - start, min(hi, start + n) - start
        start += n
        if a >= b:
            continue
        f = d / p["file"]
        arr = _open_piece(f, n, width)
        b0, b1 = a // block, -(-b // block)
        chunk = np.array(arr[b0 * block : min(n, b1 * block)])
        del arr
        for k in range(b0, b1):
            got = zlib.crc32(chunk[(k - b0) * block : (k - b0 + 1) * block])
            if got != int(p["crc32"][k]):
                raise ValueError(
                    f"checkpoint piece {f} is corrupt: rows "
                    f"{k * block}..{min(n, (k + 1) * block) - 1} have CRC-32 {got:#010x}, "
                    f"the index says {int(p['crc32'][k]):#010x}"
                )
        out.append(chunk[a - b0 * block : b - b0 * block])
        which.append(np.full(b - a, i, np.int64))
    if not out:
        return np.zeros((0, width), np.uint8), np.zeros(0, np.int64)
    if len(out) == 1:
        return out[0], which[0]
    return np.concatenate(out), np.concatenate(which)


def _has_repeats(keys: np.ndarray, bound: int) -> bool:
    """Whether non-negative keys below bound repeat (a count table if small, else a sort)."""
    if len(keys) < 2:
        return False
    if bound <= 4 * len(keys):
        return int(np.bincount(keys, minlength=bound).max()) > 1
    k = np.sort(keys)
    return bool(np.any(k[1:] == k[:-1]))


def _check_rows(d: Path, meta: dict, r: list[np.ndarray], piece: np.ndarray) -> None:
    """Cells, ids and coordinates of read rows are possible (local); names the piece."""
    ncg, next_id = int(meta["mesh"]["num_cells"]), int(meta["next_id"])
    x, X, orig, ids = r[:4]
    for bad, what in (
        ((orig < 0) | (orig >= ncg), f"cell indices outside [0, {ncg})"),
        ((ids < 0) | (ids >= next_id), f"particle ids outside [0, next_id={next_id})"),
        (
            ~(np.isfinite(x).all(axis=1) & np.isfinite(X).all(axis=1)),
            "non-finite positions or reference coordinates",
        ),
    ):
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"checkpoint piece {d / meta['pieces'][int(piece[i])]['file']} holds {what} "
                f"({int(bad.sum())} of the rows read here)"
            )


def restart(path: str | os.PathLike, mesh: dolfinx.mesh.Mesh):
    """Restore a checkpoint on a mesh, on any number of ranks.

    Collective. Rank 0 reads and checks the index; every rank then reads about
    1/size of the particles (whatever the number of ranks that wrote them), checks
    their CRCs and sends them, through a distributed directory of the original cells,
    to the ranks that own their cells. No rank holds more than its share. Any failure
    (a missing directory, index or piece; a file that is not what the index says; a
    mesh that does not match the checkpoint's fingerprint) raises on every rank, and
    the message names the file.

    Args:
        path: The checkpoint directory (or its ``index.json``); rank 0's path is read.
        mesh: The mesh to restore on (the one checkpointed, on any partition).

    Returns:
        The restored :class:`~mpic_fenicsx.swarm.swarm.Swarm`.

    Raises:
        FileNotFoundError: no such checkpoint, or a piece is missing.
        ValueError: a file is not a checkpoint this code reads (the message names the
            file and what is wrong), or the mesh does not match the checkpoint's mesh
            fingerprint.
    """
    from mpic_fenicsx.swarm.swarm import RelocationCounts, Swarm

    comm = mesh.comm
    d = _resolve(comm.bcast(str(Path(path)) if comm.rank == 0 else None, root=0)).absolute()
    tdim, gdim = mesh.topology.dim, mesh.geometry.dim
    what = f"restart({str(d)!r})"
    meta = None
    with agreed(comm, what):
        if comm.rank == 0:
            meta = _read_index(d, tdim, gdim)
    meta = comm.bcast(meta, root=0)
    _compare_fingerprints(meta["mesh"], mesh_fingerprint(mesh))

    specs = [
        (f["name"], np.dtype(f["dtype"]), tuple(int(v) for v in f["shape"])) for f in meta["fields"]
    ]
    templates = _templates(gdim, tdim, specs)
    ntot = sum(int(p["rows"]) for p in meta["pieces"])
    ncg = int(meta["mesh"]["num_cells"])
    next_id = int(meta["next_id"])
    size, rank = comm.size, comm.rank
    with agreed(comm, what):
        rows, piece = _read_slice(d, meta, rank * ntot // size, (rank + 1) * ntot // size)
        r = unpack_rows(rows, templates[:4])  # x, X, orig, ids: the leading columns
        _check_rows(d, meta, r, piece)
        orig, ids = r[2], r[3]

    swarm = Swarm.__new__(Swarm)
    swarm._init_empty(mesh)
    loc = swarm.locator

    def send(rows: np.ndarray, dest: np.ndarray) -> np.ndarray:
        return loc.exchange_global(rows, dest) if size > 1 else rows  # one rank: nothing moves

    # Ids are unique: each id is checked on rank id % size.
    id_rows = send(pack_rows([ids, piece]), (ids % size).astype(np.int32))
    with agreed(comm, what):
        got, src = unpack_rows(id_rows, [np.zeros(0, np.int64)] * 2)
        if _has_repeats(got // size, -(-next_id // size)):
            uniq, counts = np.unique(got, return_counts=True)
            dup = uniq[counts > 1]
            files = sorted({meta["pieces"][int(j)]["file"] for j in src[np.isin(got, dup)]})
            raise ValueError(
                f"checkpoint pieces {[str(d / f) for f in files]} hold repeated particle ids, "
                f"e.g. {int(dup[0])} ({len(dup)} repeated)"
            )

    # Directory of original cells: rank q knows the owners of the cells o with o * size // ncg == q.
    nown = loc.num_owned
    orig_own = np.asarray(mesh.topology.original_cell_index[:nown], dtype=np.int64)
    pub = pack_rows([orig_own, np.full(nown, rank, np.int64)])
    pub = unpack_rows(
        send(pub, (orig_own * size // ncg).astype(np.int32)), [np.zeros(0, np.int64)] * 2
    )
    # o * size // ncg == rank  <=>  ceil(rank * ncg / size) <= o < ceil((rank + 1) * ncg / size)
    first = -(-rank * ncg // size)
    owner = np.full(-(-(rank + 1) * ncg // size) - first, -1, np.int32)
    owner[pub[0] - first] = pub[1]
    at_dir = send(rows, (orig * size // ncg).astype(np.int32))
    off = 8 * (gdim + tdim)  # the original cell column
    dir_orig = np.ascontiguousarray(at_dir[:, off : off + 8]).view(np.int64).reshape(-1)
    recv = send(at_dir, owner[dir_orig - first])

    r = unpack_rows(recv, templates)
    x, X, orig, ids = r[0], r[1], r[2], r[3]
    order = np.argsort(orig_own)
    cells = (
        order[np.searchsorted(orig_own, orig, sorter=order)].astype(np.int32)
        if len(orig)
        else np.zeros(0, np.int32)
    )
    fields = {k: r[4 + i] for i, (k, _, _) in enumerate(specs)}
    swarm._fields = dict(fields)
    swarm._defaults = {
        f["name"]: np.asarray(f["default"], dtype=dt).reshape(shape)
        for f, (_, dt, shape) in zip(meta["fields"], specs)
    }
    swarm._set_state(x, cells, X, ids, fields)
    swarm._next_id = next_id
    swarm.removed_total = int(meta["removed_total"])
    swarm.creation_counts = RelocationCounts()
    if meta.get("weight_scheme"):
        swarm._attached["weight_scheme"] = str(meta["weight_scheme"])
    spec = meta.get("population_control")
    if spec:
        from mpic_fenicsx.swarm.population import PopulationControl

        pc = PopulationControl(
            spec["min_per_cell"],
            spec["max_per_cell"],
            seed=spec["seed"],
            jitter=spec["jitter"],
            rounds=spec["rounds"],
            complete_moments=spec.get("complete_moments", False),
        )
        pc.calls = int(spec["calls"])
        pc.totals.update({k: int(v) for k, v in spec["totals"].items()})
        pc.attach(swarm)
    return swarm
