"""Iterative (fieldsplit) against direct (MUMPS) Stokes solves on the two geodynamic scenes.

For each scene (``demos/shear_bands.py``, ``demos/subduction.py`` case f) and size, the
scene is built as the demo builds it and its first step is solved with Picard on MUMPS
(so the particle viscosity is that of the yielded scene: the sample's yield viscosity
against the plates at 1e4, or the plate's yielding outer layers and its core at 2e4
against the mantle). On these frozen particle fields the same linear system is then
solved ``--repeat`` times by each solver (``StokesSolver.solve_linear``: assembly,
reduction, factorisation or preconditioner setup, solve, true-residual check), and the
two answers are compared.

Per row: cells, reduced unknowns, seconds per linear solve (the median of the repeats;
the first fieldsplit solve, which also builds the KSP, is reported on its own),
``time_vs_mumps`` (fieldsplit over direct), outer FGMRES iterations, inner velocity
solves and capped inner solves (must be 0; a capped one makes the solve raise), the true
relative residual, and ``max|u_fs - u_mumps| / max|u_mumps|`` (and the same for p).
The crossover size of each scene is the smallest measured size with
``time_vs_mumps < 1``.

Timings are ratios measured in one process; on a loaded machine compare rows only with
each other. Usage::

    python benchmarks/scene_solvers.py [--quick] [--sizes tiny,small,medium]
    mpiexec -n 2 python benchmarks/scene_solvers.py --scenes shear_bands --sizes medium
    python benchmarks/scene_solvers.py --schur al    # the augmented Lagrangian instead

The last line of stdout is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import warnings

from mpi4py import MPI

import numpy as np
from loader import load_demo

from mpic_fenicsx.solvers.stokes import StokesSolver
from mpic_fenicsx.solvers.timestepping import configure_fieldsplit

SCENES = ("shear_bands", "subduction")


def _shear_bands_state(comm, size: str):
    """The shear-band scene after its first Picard-converged step on MUMPS."""
    mod = load_demo("shear_bands")
    args = mod.parse(["--size", size])
    cfg = dict(mod.SIZES[size], solver="direct")
    mesh = mod.make_mesh(comm, cfg)
    sw, rheology, _ = mod.build_scene(mesh, args, cfg, mod.LX / cfg["nx"])
    direct = mod.make_solver(sw, cfg)
    bcs = direct.bcs
    loop = mod.make_loop(direct, rheology, args, cfg)
    info = loop.solve(cfg["dt_max"])
    return sw, bcs, direct, info, int(mesh.topology.index_map(2).size_global)


def _subduction_state(comm, size: str):
    """Subduction case f after its first Picard-converged step (dt = dt_e) on MUMPS."""
    mod = load_demo("subduction")
    args = mod.parse(["--size", size, "--case", "f"])
    cfg = dict(mod.SIZES[size], solver="direct")
    par = mod.case_parameters("f")
    scene = mod.Scene(comm, cfg, par, args, None)
    info = scene.loop.solve(par["dt_e"])
    cells = int(scene.mesh.topology.index_map(2).size_global)
    return scene.swarm, scene.solver.bcs, scene.solver, info, cells


def _gmax(comm, a: np.ndarray) -> float:
    return comm.allreduce(float(np.abs(a).max()) if a.size else 0.0, op=MPI.MAX)


def _owned(f) -> np.ndarray:
    im = f.function_space.dofmap.index_map
    bs = f.function_space.dofmap.index_map_bs
    return f.x.array[: im.size_local * bs].copy()


def compare(comm, scene: str, size: str, repeat: int, schur: str | None = None) -> dict:
    """Collective. One row: the scene at ``size``, MUMPS against fieldsplit on frozen fields.

    ``schur`` is the fieldsplit solver's Schur approximation (None: its default).
    """
    build = _shear_bands_state if scene == "shear_bands" else _subduction_state
    t0 = time.perf_counter()
    sw, bcs, direct, picard, cells = build(comm, size)
    t_build = time.perf_counter() - t0
    eta = sw.fields["eta_eff"]
    eta_min = comm.allreduce(float(eta.min()) if eta.size else np.inf, op=MPI.MIN)
    eta_max = comm.allreduce(float(eta.max()) if eta.size else 0.0, op=MPI.MAX)

    d_infos = [direct.solve_linear() for _ in range(repeat)]
    u_d, p_d = _owned(direct.u), _owned(direct.p)

    fs = StokesSolver(
        sw,
        bcs,
        elements="P2-P1",
        solver="fieldsplit",
        schur=schur,
        options_prefix="scene_bench_fs_",
    )
    t_d = statistics.median(i["time"] for i in d_infos)
    row = {
        "scene": scene,
        "size": size,
        "schur": fs.schur,
        "ranks": comm.size,
        "cells": cells,
        "reduced_dofs": int(d_infos[-1]["num_reduced"]),
        "eta_min": eta_min,
        "eta_max": eta_max,
        "picard_iterations_first_step": int(picard.get("picard_iterations", 1)),
        "picard_converged": bool(picard["picard_converged"]),
        "t_direct_s": t_d,
        "true_residual_direct": float(d_infos[-1]["true_residual"]),
        "t_build_and_picard_s": t_build,
    }
    t1 = time.perf_counter()
    try:
        configure_fieldsplit(fs)
        f_infos = [fs.solve_linear() for _ in range(repeat)]
    except RuntimeError as e:  # raised on every rank (the KSP reason is collective)
        info = fs.last_info or {}
        row.update(
            fieldsplit_error=str(e),
            t_fieldsplit_s=time.perf_counter() - t1,
            time_vs_mumps=None,
            fgmres_iterations=[int(info.get("ksp_iterations", 0))],
            capped_inner_solves=int(info.get("capped_inner_solves", 0)),
            u_rel_diff=None,
            p_rel_diff=None,
        )
        return row
    u_f, p_f = _owned(fs.u), _owned(fs.p)
    t_f = statistics.median(i["time"] for i in f_infos[1:] or f_infos)
    last = f_infos[-1]
    row.update(
        t_fieldsplit_s=t_f,
        t_fieldsplit_first_s=f_infos[0]["time"],
        time_vs_mumps=t_f / t_d,
        fgmres_iterations=[int(i["ksp_iterations"]) for i in f_infos],
        inner_solves=int(last.get("inner_solves", 0)),
        inner_max_iterations=int(last.get("inner_max_iterations", 0)),
        capped_inner_solves=int(sum(i.get("capped_inner_solves", 0) for i in f_infos)),
        true_residual_fieldsplit=float(last["true_residual"]),
        u_rel_diff=_gmax(comm, u_f - u_d) / max(_gmax(comm, u_d), 1e-300),
        p_rel_diff=_gmax(comm, p_f - p_d) / max(_gmax(comm, p_d), 1e-300),
    )
    return row


def crossover(rows: list[dict], scene: str) -> str | None:
    """The smallest measured size of ``scene`` at which fieldsplit beats MUMPS, else None."""
    won = [
        r
        for r in rows
        if r["scene"] == scene and r["time_vs_mumps"] is not None and r["time_vs_mumps"] < 1.0
    ]
    return min(won, key=lambda r: r["cells"])["size"] if won else None


def main(argv=None) -> dict:
    """Collective. Run the table, print a line per row and the JSON summary last."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes only (CI)")
    p.add_argument("--scenes", default=",".join(SCENES))
    p.add_argument("--sizes", default=None, help="default tiny,small (quick: tiny)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--schur", default=None, help="Schur approximation (default: the solver's)")
    args = p.parse_args(argv)
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    bad = [s for s in scenes if s not in SCENES]
    if bad or not scenes:
        raise ValueError(f"--scenes {args.scenes!r}: expected a subset of {','.join(SCENES)}")
    sizes = (args.sizes or ("tiny" if args.quick else "tiny,small")).split(",")
    if args.repeat < 1:
        raise ValueError(f"--repeat={args.repeat} must be >= 1")
    comm = MPI.COMM_WORLD
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # Voronoi weight fallbacks
        for scene in scenes:
            for size in sizes:
                row = compare(comm, scene, size.strip(), args.repeat, args.schur)
                rows.append(row)
                if comm.rank == 0:
                    print(
                        f"{scene:12s} {row['size']:7s} cells {row['cells']:7d} "
                        f"dofs {row['reduced_dofs']:8d} mumps {row['t_direct_s']:.3g} s "
                        f"fieldsplit {row['t_fieldsplit_s']:.3g} s "
                        f"({row['time_vs_mumps']}x) its {row['fgmres_iterations']} "
                        f"capped {row['capped_inner_solves']} du {row['u_rel_diff']} "
                        f"{row.get('fieldsplit_error', '')}",
                        flush=True,
                    )
    out = {
        "benchmark": "scene_solvers",
        "quick": args.quick,
        "ranks": comm.size,
        "rows": rows,
        "capped_inner_solves": int(sum(r["capped_inner_solves"] for r in rows)),
        "crossover_size": {s: crossover(rows, s) for s in scenes},
        "max_u_rel_diff": max(
            (r["u_rel_diff"] for r in rows if r["u_rel_diff"] is not None), default=None
        ),
        "fieldsplit_failures": [
            f"{r['scene']}/{r['size']}" for r in rows if "fieldsplit_error" in r
        ],
    }
    if comm.rank == 0:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
