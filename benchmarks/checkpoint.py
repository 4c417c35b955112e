"""Checkpoint / restart and particle output: per-rank files against a rank-0 baseline.

Usage: ``[mpiexec -n P] python benchmarks/checkpoint.py [--quick]``

A swarm of 24 particles per cell on a unit square of triangles (192x192, 1.77M
particles; ``--quick`` 48x48, 111k) with a scalar, an int32, a 2-vector and a 2x2
tensor field (88-byte rows) is

1. checkpointed with :func:`mpic_fenicsx.swarm.checkpoint.checkpoint` (every rank
   writes its own piece, rank 0 the index) and restarted with
   :func:`~mpic_fenicsx.swarm.checkpoint.restart` (every rank reads 1/P of the rows and
   routes them through the directory of original cells);
2. the same data through rank 0, the design this replaces (the *baseline*, written
   here for the comparison only): ``comm.gather`` of the packed rows, one ``np.save``
   on rank 0; on restart rank 0 loads the file and sends each row to the owner of its
   cell by one ``Alltoallv``.

Reported per path: the time (max over ranks, minimum of 3 repeats; the restart includes
building the new swarm in both) and the largest number of particle rows one rank holds
(the baseline's rank 0 holds all of them; the per-rank path its own rows when writing,
its read slice and then its particles when restarting). Also the time of one
``Swarm.write`` (.pvd of .vtp pieces) and one ``Swarm.write_vtx`` step. Both restarts
are checked bitwise against the written swarm.

Prints a table, then as the last line (rank 0) one JSON object with the figures and the
ratios per-rank / baseline.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from mpi4py import MPI

import dolfinx
import numpy as np

from mpic_fenicsx import Swarm
from mpic_fenicsx.compat import versions
from mpic_fenicsx.swarm.checkpoint import checkpoint, mesh_fingerprint, restart
from mpic_fenicsx.swarm.locate import pack_rows, unpack_rows

comm = MPI.COMM_WORLD


def make_swarm(n: int) -> Swarm:
    """24 random particles per cell of an n x n unit square, with three fields. Collective."""
    mesh = dolfinx.mesh.create_unit_square(comm, n, n)
    s = Swarm.fill(mesh, 24, seed=1)
    s.add_field("a")
    s.add_field("mat", dtype=np.int32)
    s.add_field("v", shape=(2,))
    s.add_field("T", shape=(2, 2))
    s.fields["a"][:] = np.sin(5 * s.x[:, 0])
    s.fields["mat"][:] = (s.ids % 4).astype(np.int32)
    s.fields["v"][:] = s.x
    s.fields["T"][:] = s.x[:, :, None] * s.x[:, None, :]
    return s


def columns(s: Swarm) -> list[np.ndarray]:
    """The arrays a checkpoint must restore: x, X, original cell, ids and the fields."""
    orig = np.asarray(s.mesh.topology.original_cell_index, dtype=np.int64)[s.cells]
    return [s.x, s.X, orig, s.ids] + [s.fields[k] for k in s.fields]


def baseline_checkpoint(s: Swarm, path: Path) -> int:
    """Gather every row on rank 0 and save them there; the rows rank 0 held."""
    rows = pack_rows(columns(s))
    allrows = comm.gather(rows, root=0)
    held = 0
    if comm.rank == 0:
        allrows = np.concatenate(allrows)
        held = len(allrows)
        np.save(path, allrows)
    comm.barrier()
    return held


def baseline_restart(s: Swarm, path: Path) -> tuple[list[np.ndarray], int]:
    """Rank 0 loads every row and sends each to its cell's owner, which builds its swarm.

    As restart does: mesh fingerprint, a new Swarm, cells, sorted state. Returns the new
    swarm's columns and the rows rank 0 held.
    """
    mesh_fingerprint(s.mesh)
    new = Swarm.__new__(Swarm)
    new._init_empty(s.mesh)
    loc = new.locator
    nown = loc.num_owned
    orig_own = np.asarray(s.mesh.topology.original_cell_index[:nown], dtype=np.int64)
    all_orig = comm.gather(orig_own, root=0)
    templates = [c[:0] for c in columns(s)]
    rows = pack_rows(templates)
    dest = np.zeros(0, np.int32)
    held = 0
    if comm.rank == 0:
        rows = np.load(path)
        held = len(rows)
        owner = np.empty(sum(len(o) for o in all_orig), np.int32)
        for r, o in enumerate(all_orig):
            owner[o] = r
        dest = owner[unpack_rows(rows, templates)[2]]
    recv = loc.exchange_global(rows, dest)
    r = unpack_rows(recv, templates)
    order = np.argsort(orig_own)
    cells = order[np.searchsorted(orig_own, r[2], sorter=order)].astype(np.int32)
    new._set_state(r[0], cells, r[1], r[3], {k: r[4 + i] for i, k in enumerate(s.fields)})
    return columns(new), held


def by_id(cols: list[np.ndarray]) -> list[np.ndarray]:
    """The columns gathered from all ranks and sorted by particle id. Collective."""
    allc = [np.concatenate(comm.allgather(c)) for c in cols]
    o = np.argsort(allc[3])
    return [c[o] for c in allc]


def timed(f, repeats: int = 3):
    """Best wall time of ``repeats`` calls of ``f`` (between barriers) and its last result.

    Collective.
    """
    best, out = np.inf, None
    for _ in range(repeats):
        comm.barrier()
        t0 = time.perf_counter()
        out = f()
        dt = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
        best = min(best, dt)
    return best, out


def main() -> None:
    """Time checkpoint write and restart against the baseline; print the JSON. Collective."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="CI size (48x48 cells)")
    args = ap.parse_args()
    n = 48 if args.quick else 192
    s = make_swarm(n)
    N = s.num_global
    tmp = Path(comm.bcast(tempfile.mkdtemp(prefix="mpic_ck_") if comm.rank == 0 else None, root=0))
    ref = by_id(columns(s))

    t_ck, d = timed(lambda: checkpoint(s, tmp / "ck"))
    read = []
    from mpic_fenicsx.swarm import checkpoint as ck

    real = ck._read_slice
    ck._read_slice = lambda d_, m, lo, hi: read.append(hi - lo) or real(d_, m, lo, hi)
    t_rs, r = timed(lambda: restart(d, s.mesh))
    ck._read_slice = real
    # what one rank holds: its own rows when writing; its read slice, then its particles
    held_new = comm.allreduce(max(s.num_local, max(read), r.num_local), op=MPI.MAX)
    ok_new = all(np.array_equal(a, b) for a, b in zip(by_id(columns(r)), ref))

    t_bck, held_b0 = timed(lambda: baseline_checkpoint(s, tmp / "base.npy"))
    t_brs, (cols_b, held_b1) = timed(lambda: baseline_restart(s, tmp / "base.npy"))
    held_base = comm.allreduce(max(held_b0, held_b1), op=MPI.MAX)
    ok_base = all(np.array_equal(a, b) for a, b in zip(by_id(cols_b), ref))

    t_vtk, _ = timed(lambda: s.write(str(tmp / "out" / "p"), t=0.0), repeats=1)
    t_vtx, _ = timed(lambda: s.write_vtx(str(tmp / "out" / "p"), t=0.0), repeats=1)
    if comm.rank == 0:
        shutil.rmtree(tmp, ignore_errors=True)

    res = {
        "benchmark": "checkpoint",
        "ranks": comm.size,
        "particles": N,
        "row_bytes": int(sum(c.dtype.itemsize * int(np.prod(c.shape[1:])) for c in columns(s))),
        "checkpoint_s": t_ck,
        "restart_s": t_rs,
        "baseline_checkpoint_s": t_bck,
        "baseline_restart_s": t_brs,
        "checkpoint_ratio": t_ck / t_bck,
        "restart_ratio": t_rs / t_brs,
        "max_rows_one_rank": int(held_new),
        "baseline_max_rows_one_rank": int(held_base),
        "rows_ratio": held_new / held_base,
        "write_vtk_s": t_vtk,
        "write_vtx_s": t_vtx,
        "bitwise": bool(ok_new and ok_base),
        "versions": versions(),
    }
    if comm.rank == 0:
        print(f"{N} particles on {comm.size} rank(s), {res['row_bytes']}-byte rows")
        print(f"{'path':<22}{'checkpoint s':>14}{'restart s':>12}{'max rows/rank':>16}")
        print(f"{'per-rank pieces':<22}{t_ck:>14.3f}{t_rs:>12.3f}{held_new:>16d}")
        print(f"{'through rank 0':<22}{t_bck:>14.3f}{t_brs:>12.3f}{held_base:>16d}")
        print(f"write (.pvd/.vtp) {t_vtk:.3f} s, write_vtx {t_vtx:.3f} s, bitwise {res['bitwise']}")
        print(json.dumps(res))


if __name__ == "__main__":
    main()
