"""Swarm benchmark: relocation, one RK4 step, memory, and advection's velocity evaluation.

Relocation is compared with DOLFINx point ownership.

Usage: ``[mpiexec -n P] python benchmarks/swarm.py [--quick]``

For each particle count N, a unit square of triangles with about 10 particles per
cell is filled; every particle is moved by a hashed random displacement of up to 0.3 h
(CFL < 1), and the time of ``Swarm.relocate`` (walk from the current cell, neighbour
migration) is compared with ``dolfinx.geometry.determine_point_ownership`` on the same
points in the same run. Then one RK4 step in a P2 velocity Function is timed, and the
bytes of all per-particle arrays are divided by the particle count.

Advection case: in the same process and on the same swarm, the velocity at the
particles is evaluated from their cells and reference coordinates (basix polynomial set
and the element's coefficient matrix, the default) and, as the baseline, with
``Function.eval`` in the same known cells; then RK2 and RK4 steps are timed with each
(the baseline path is the same advection with ``Function.eval`` at every stage).

Prints a table, then as the last line (rank 0) one JSON object for the largest N.
"""

from __future__ import annotations

import argparse
import json
import time

from mpi4py import MPI

import dolfinx
import numpy as np
from dolfinx import fem

from mpic_fenicsx import Swarm
from mpic_fenicsx.swarm import advect as advect_module
from mpic_fenicsx.swarm import seeding

PER_CELL = 10


def timed(comm, f, repeat=1):
    """Best wall time (max over ranks) of ``repeat`` calls of ``f`` and its last result.

    Collective.
    """
    best = np.inf
    out = None
    for _ in range(repeat):
        comm.barrier()
        t0 = time.perf_counter()
        out = f()
        comm.barrier()
        best = min(best, time.perf_counter() - t0)
    return comm.allreduce(best, op=MPI.MAX), out


def swarm_bytes(s: Swarm) -> int:
    """Bytes of this rank's particle arrays (x, X, cells, ids, cell offsets, fields)."""
    arrays = [s.x, s.X, s.cells, s.ids, s.cell_offsets, *s.fields.values()]
    return int(sum(a.nbytes for a in arrays))


def run(N: int, comm) -> dict:
    """Relocation, DOLFINx ownership, one RK4 step and memory for about N particles.

    Collective.
    """
    n = max(2, round(np.sqrt(N / (2 * PER_CELL))))
    mesh = dolfinx.mesh.create_unit_square(comm, n, n)
    s = Swarm.fill(mesh, PER_CELL, seed=0)
    s.add_field("material", dtype=np.int32)
    s.add_field("strain")
    npart = s.num_global
    h = 1.0 / n

    def moved(stream):
        U = seeding.hashed_uniform(7, s.ids, 2, stream)
        return np.clip(s.x + 0.3 * h * (2 * U - 1), 1e-12, 1 - 1e-12)

    # Warm-up move (caches, first-touch), then the timed one.
    s.x = moved(0)
    s.relocate()
    x_new = moved(1)
    s.x = x_new
    t_reloc, counts = timed(comm, lambda: s.relocate(policy="remove"))
    lost = npart - s.num_global

    pts = np.zeros((len(x_new), 3))
    pts[:, :2] = x_new
    t_dolfinx, data = timed(
        comm, lambda: dolfinx.geometry.determine_point_ownership(mesh, pts, 1e-10)
    )
    dolfinx_lost = comm.allreduce(int((np.asarray(data.src_owner) < 0).sum()))

    V = fem.functionspace(mesh, ("Lagrange", 2, (2,)))
    u = fem.Function(V)
    u.interpolate(lambda x: np.stack([-(x[1] - 0.5), x[0] - 0.5]) * 2 * np.pi)
    dt = 0.3 * h / (2 * np.pi * 0.71)
    s.advect(u, dt, order=4)  # warm-up
    t_rk4, c_rk4 = timed(comm, lambda: s.advect(u, dt, order=4))
    nbytes = comm.allreduce(swarm_bytes(s))
    return {
        "particles": npart,
        "cells": int(mesh.topology.index_map(2).size_global),
        "relocate_s": t_reloc,
        "dolfinx_locate_s": t_dolfinx,
        "relocate_speedup_vs_dolfinx": t_dolfinx / t_reloc,
        "moved": counts.moved,
        "migrated": counts.migrated,
        "lost": int(lost + counts.removed),
        "dolfinx_lost": dolfinx_lost,
        "rk4_step_s": t_rk4,
        "rk4_lost": int(c_rk4.removed),
        "bytes_per_particle": nbytes / max(s.num_global, 1),
    }


class _EvalVelocity(advect_module._FunctionVelocity):
    """The baseline: ``Function.eval`` (in the known cells) at every stage."""

    def _fast_element(self, V):
        return None


def advect_case(N: int, comm, repeat: int = 3) -> dict:
    """Velocity evaluation at the particles and RK2/RK4 steps: tabulated vs Function.eval."""
    n = max(2, round(np.sqrt(N / (2 * PER_CELL))))
    mesh = dolfinx.mesh.create_unit_square(comm, n, n)
    s = Swarm.fill(mesh, PER_CELL, seed=0)
    V = fem.functionspace(mesh, ("Lagrange", 2, (2,)))
    u = fem.Function(V)
    u.interpolate(lambda x: np.stack([-(x[1] - 0.5), x[0] - 0.5]) * 2 * np.pi)
    h = 1.0 / n
    dt = 0.3 * h / (2 * np.pi * 0.71)
    fast, slow = advect_module._FunctionVelocity(s, u), _EvalVelocity(s, u)
    t_tab, v_tab = timed(comm, lambda: fast.at_particles(0.0), repeat)
    t_eval, v_eval = timed(comm, lambda: slow.at_particles(0.0), repeat)
    diff = comm.allreduce(float(np.abs(v_tab - v_eval).max()) if len(v_tab) else 0.0, op=MPI.MAX)
    out = {
        "particles": s.num_global,
        "velocity_tabulated_ms": 1e3 * t_tab,
        "velocity_function_eval_ms": 1e3 * t_eval,
        "velocity_speedup": t_eval / t_tab,
        "velocity_max_difference": diff,
    }
    original = advect_module._FunctionVelocity
    for order in (2, 4):
        s.advect(u, dt, order=order)  # warm-up
        t_new, _ = timed(comm, lambda: s.advect(u, dt, order=order), repeat)
        advect_module._FunctionVelocity = _EvalVelocity
        try:
            s.advect(u, dt, order=order)
            t_old, _ = timed(comm, lambda: s.advect(u, dt, order=order), repeat)
        finally:
            advect_module._FunctionVelocity = original
        out[f"rk{order}_step_s"] = t_new
        out[f"rk{order}_step_function_eval_s"] = t_old
        out[f"rk{order}_speedup"] = t_old / t_new
    return out


def main(argv=None) -> dict:
    """Run every particle count, print the tables and the JSON on rank 0. Collective."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument(
        "--quick", action="store_true", help="2e4 and 1e5 particles instead of 1e5 .. 1e6"
    )
    args = p.parse_args(argv)
    comm = MPI.COMM_WORLD
    sizes = [20_000, 100_000] if args.quick else [100_000, 300_000, 1_000_000]
    rows = [run(N, comm) for N in sizes]
    adv = advect_case(sizes[-1], comm)
    if comm.rank == 0:
        print(
            f"swarm benchmark on {comm.size} rank(s), {PER_CELL} particles per cell, displacement "
            "<= 0.3 h"
        )
        hdr = (
            f"{'particles':>10} {'cells':>8} {'relocate s':>11} {'dolfinx s':>10} "
            f"{'speedup':>8} {'migrated':>9} {'lost':>5} {'rk4 step s':>11} {'B/particle':>11}"
        )
        print(hdr)
        print("-" * len(hdr))
        for r in rows:
            print(
                f"{r['particles']:>10} {r['cells']:>8} {r['relocate_s']:>11.4f} "
                f"{r['dolfinx_locate_s']:>10.4f} {r['relocate_speedup_vs_dolfinx']:>8.1f} "
                f"{r['migrated']:>9} {r['lost']:>5} {r['rk4_step_s']:>11.4f} "
                f"{r['bytes_per_particle']:>11.1f}"
            )
        a = adv
        print(
            f"advection, {a['particles']} particles, P2 velocity: at the particles "
            f"{a['velocity_tabulated_ms']:.1f} ms tabulated vs "
            f"{a['velocity_function_eval_ms']:.1f} ms Function.eval (x{a['velocity_speedup']:.1f}, "
            f"max difference {a['velocity_max_difference']:.1e}); RK2 step {a['rk2_step_s']:.3f} s "
            f"vs {a['rk2_step_function_eval_s']:.3f} s (x{a['rk2_speedup']:.2f}); RK4 step "
            f"{a['rk4_step_s']:.3f} s vs {a['rk4_step_function_eval_s']:.3f} s "
            f"(x{a['rk4_speedup']:.2f})"
        )
        last = rows[-1]
        keys = [
            "particles",
            "relocate_s",
            "dolfinx_locate_s",
            "relocate_speedup_vs_dolfinx",
            "lost",
            "rk4_step_s",
            "bytes_per_particle",
        ]
        res = {k: last[k] for k in keys}
        res["advect"] = adv
        res["ranks"] = comm.size
        print(json.dumps(res))
        return res
    return {}


if __name__ == "__main__":
    main()
