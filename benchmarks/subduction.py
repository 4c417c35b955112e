"""Subduction benchmark (demos/subduction.py): cost per step and what accuracy it buys.

Usage: ``[mpiexec -n P] python benchmarks/subduction.py [--quick] [--meshes 144x24,288x48
--skip-ppc]`` (``--meshes``: the mesh sweep's meshes instead of the default ones, e.g.
the paper's 288 x 48; ``--skip-ppc``: only the mesh sweep, whose base is then its
first mesh)

1. **Step-time split** at the base setting (case f, 16 particles per cell): the time
   per step in the Stokes linear solve (MUMPS), the assembly (matrix + vector +
   constraint reduction), the particle operations (evaluation of D, W, p at the
   particles, rheology updates inside Picard, stress-history advance, RK2 advection +
   relocation, population control), the output (particles + VTX fields, one write a
   step here) and the demo's diagnostics.
   The first step (JIT, symbolic factorisation) is not timed.
2. The same split against **particles per cell** (8, 16, 32, 64) on the base mesh and
   against **mesh resolution** at 16 particles per cell (the demo default).
3. **Tip depth at a fixed time** ``T`` for every setting; its change against the finest
   setting of each table is the accuracy each setting buys.

Prints a table, then as the last line (rank 0) one JSON object
``{"step_time_split": ..., "ppc_table": [...], "mesh_table": [...], "tip_depth_sensitivity": ...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
import warnings
from collections import defaultdict
from pathlib import Path

from mpi4py import MPI

import numpy as np
from loader import load_demo

sub = load_demo("subduction")


def _wrap(obj, name: str, acc: dict, key: str) -> None:
    f = getattr(obj, name)

    def g(*a, **k):
        t0 = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            acc[key] += time.perf_counter() - t0

    setattr(obj, name, g)


def measure(
    comm, nx: int, ny: int, per_cell: int, t_fix: float, timed_steps: int, out: Path | None
) -> dict:
    """Run case f on an nx x ny mesh to time t_fix; time ``timed_steps`` steps after the first."""
    args = sub.parse(["--case", "f"])
    cfg = {
        "nx": nx,
        "ny": ny,
        "per_cell": per_cell,
        "max_steps": 10**6,
        "t_end": t_fix,
        "solver": "direct",
    }
    par = sub.case_parameters("f")
    scene = sub.Scene(comm, cfg, par, args, out)
    loop = scene.loop
    acc: dict = defaultdict(float)
    _wrap(scene.solver, "assemble", acc, "assembly")
    _wrap(scene.solver, "solve_linear", acc, "linear")
    n0 = scene.swarm.num_global
    warnings.simplefilter("ignore", RuntimeWarning)
    loop.step()  # warm-up: JIT, symbolic factorisation
    acc.clear()
    rows = []
    while loop.t < t_fix * (1 - 1e-12):
        dt = min(loop.choose_dt(), t_fix - loop.t)
        a0 = dict(acc)
        comm.barrier()
        t0 = time.perf_counter()
        rec = loop.step(dt)
        t1 = time.perf_counter()
        sub.diagnostics(scene)
        t2 = time.perf_counter()
        if out is not None and len(rows) < timed_steps:
            loop.write()
        t3 = time.perf_counter()
        if len(rows) < timed_steps:
            lin = acc["linear"] - a0.get("linear", 0.0)
            asm = acc["assembly"] - a0.get("assembly", 0.0)
            rows.append(
                {
                    "stokes_solve": lin - asm,
                    "assembly": asm,
                    "particle_ops": (rec["time_solve"] - lin)
                    + rec["time_advance"]
                    + rec["time_advect"]
                    + rec["time_population"],
                    "output": t3 - t2,
                    "diagnostics": t2 - t1,
                    "total": t3 - t0,
                    "picard_iterations": rec["picard_iterations"],
                }
            )
    tip = sub.diagnostics(scene)["tip_depth"]
    loop.close()
    red = {k: float(comm.allreduce(np.mean([r[k] for r in rows]), op=MPI.MAX)) for k in rows[0]}
    return {
        "nx": nx,
        "ny": ny,
        "per_cell": per_cell,
        "particles": int(n0),
        "cells": 4 * nx * ny,
        "steps": loop.step_count,
        "t": loop.t,
        "tip_depth": float(tip),
        "per_step_s": red,
        "per_picard_iteration_s": {
            "stokes_solve": red["stokes_solve"] / red["picard_iterations"],
            "assembly": red["assembly"] / red["picard_iterations"],
        },
    }


def main(argv=None) -> dict:
    """Run the step-time split and the accuracy tables; print the JSON. Collective."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument(
        "--meshes", default=None, help="comma-separated NXxNY of the mesh sweep (e.g. 288x48)"
    )
    p.add_argument("--skip-ppc", action="store_true", help="only the mesh sweep")
    a = p.parse_args(argv)
    comm = MPI.COMM_WORLD
    dt_e = sub.case_parameters("f")["dt_e"]
    if a.quick:
        base, meshes, t_fix, timed = (36, 6), [(24, 4), (36, 6), (48, 8)], 4 * dt_e, 3
    else:
        base, meshes, t_fix, timed = (
            (72, 12),
            [(36, 6), (72, 12), (108, 18), (144, 24)],
            8 * dt_e,
            5,
        )
    if a.meshes:
        try:
            meshes = [tuple(int(v) for v in m.lower().split("x")) for m in a.meshes.split(",")]
        except ValueError:
            raise SystemExit(f"--meshes must be NXxNY[,NXxNY...], got {a.meshes!r}") from None
        if any(len(m) != 2 or min(m) < 1 for m in meshes):
            raise SystemExit(f"--meshes must be NXxNY[,NXxNY...], got {a.meshes!r}")
    if a.skip_ppc:
        base = meshes[0]
    tmp = comm.bcast(
        tempfile.mkdtemp(prefix="bench_subduction_") if comm.rank == 0 else None, root=0
    )
    ppc_rows = []
    for k, ppc in enumerate((16,) if a.skip_ppc else (8, 16, 32, 64)):
        ppc_rows.append(measure(comm, *base, ppc, t_fix, timed, Path(tmp) / f"ppc{ppc}"))
    # the mesh sweep and the time split at 16 particles per triangle, the demo's default
    # (at 8, 7 % of the cells lose their moment:1 weights and the tip depth moves by 48 km)
    mesh_ppc = 16
    mesh_rows = [
        next(r for r in ppc_rows if r["per_cell"] == mesh_ppc)
        if (nx, ny) == base
        else measure(comm, nx, ny, mesh_ppc, t_fix, timed, Path(tmp) / f"mesh{nx}x{ny}")
        for nx, ny in meshes
    ]
    split = dict(next(r for r in ppc_rows if r["per_cell"] == mesh_ppc)["per_step_s"])
    ref_p, ref_m = ppc_rows[-1]["tip_depth"], mesh_rows[-1]["tip_depth"]
    sens = {
        "time": t_fix,
        "time_kyr": t_fix * sub.T0_YR / 1e3,
        "ppc": [
            {
                "per_cell": r["per_cell"],
                "tip_depth": r["tip_depth"],
                "delta_vs_64": r["tip_depth"] - ref_p,
                "delta_km": (r["tip_depth"] - ref_p) * sub.KM0,
            }
            for r in ppc_rows
        ],
        "mesh": [
            {
                "nx": r["nx"],
                "ny": r["ny"],
                "tip_depth": r["tip_depth"],
                "delta_vs_finest": r["tip_depth"] - ref_m,
                "delta_km": (r["tip_depth"] - ref_m) * sub.KM0,
            }
            for r in mesh_rows
        ],
    }
    if comm.rank == 0:
        print(
            f"subduction benchmark, case f, {comm.size} rank(s), tip depth at t = {t_fix:.4g} t0 "
            f"({t_fix * sub.T0_YR / 1e3:.4g} kyr); seconds per step (max over ranks)"
        )
        hdr = (
            f"{'mesh':>8} {'ppc':>4} {'particles':>9} {'picard':>6} {'solve':>7} {'assem':>7} "
            f"{'part':>7} {'output':>7} {'diag':>7} {'total':>7} {'tip':>9} {'d_tip km':>8}"
        )
        for title, rows, ref in (
            ("particles per cell", ppc_rows, ref_p),
            ("mesh resolution", mesh_rows, ref_m),
        ):
            print(f"-- {title}")
            print(hdr)
            for r in rows:
                s = r["per_step_s"]
                print(
                    f"{r['nx']:>4}x{r['ny']:<3} {r['per_cell']:>4} {r['particles']:>9} "
                    f"{s['picard_iterations']:>6.1f} {s['stokes_solve']:>7.3f} "
                    f"{s['assembly']:>7.3f} {s['particle_ops']:>7.3f} {s['output']:>7.3f} "
                    f"{s['diagnostics']:>7.3f} {s['total']:>7.3f} {r['tip_depth']:>9.5f} "
                    f"{(r['tip_depth'] - ref) * sub.KM0:>8.3f}"
                )
        result = {
            "step_time_split": split,
            "ppc_table": ppc_rows,
            "mesh_table": mesh_rows,
            "tip_depth_sensitivity": sens,
            "ranks": comm.size,
            "quick": a.quick,
            "skip_ppc": a.skip_ppc,
        }
        print(json.dumps(result))
        return result
    return {}


if __name__ == "__main__":
    os.environ.setdefault("MPLBACKEND", "Agg")
    main()
