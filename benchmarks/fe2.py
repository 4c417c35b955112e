"""Benchmark: RVE and FE² costs (Asgari & Moresi 2012, section 4).

* RVE solve time (DP unit cell, periodic BCs, 2 % plastic stretch);
* ``tangent_cost_ratio``: consistent-tangent time (one assembly + one MUMPS LU of
  K_dd + matSolve on d^2 columns) / mean time of one micro Newton iteration (best of 3);
* ``tangent_fd_rel_err``: tangent vs central differences of P_macro(F_macro);
* FE² macro step time vs number of macro particles (strip in tension);
* reuse policies (a) skip-elastic, (b) shared elastic tangent, (c) modified Newton:
  speed-up (CPU time, best of 2) and reaction error vs the full FE² run, with the counts
  that explain it (RVE solves, tangents, micro and macro Newton iterations), on a plastic
  and an elastic-dominated strip;
* RVE resolution table (cells per side, particles per cell -> P11, its error against a
  fine body-fitted Gauss FEM RVE from ``meshes/dp_unit_cell.geo``, time);
* ``mpic_vs_fem_max_rel_diff``: the Fig. 9 curves of ``demos/ahss_rve.py`` (``tiny`` with
  ``--quick``, ``small`` otherwise), max relative difference of each MPIC curve from
  the body-fitted FEM cell (the full run also solves the FEM cells at half the mesh
  size, to show how converged that reference is);
* the RVE stage (``FE2Material.update`` of every macro particle, each solving its RVE
  with its tangent) on 1 and 2 ranks, in subprocesses under mpiexec with one BLAS
  thread per rank, timed between barriers, best of several runs, for the same macro
  problem: ``rve_solves_per_second_per_core`` (macro particles / T1) and
  ``rve_stage_efficiency_2_ranks`` = T1 / (2 T2); one row for a plane-strain strip of
  DP RVEs (4 x 4 quadrilaterals) and one, ``*_3d``, for a 3D macro bar of tetrahedra
  whose particles own 3D DP RVEs (3 x 3 x 3 hexahedra, 8 particles per cell).

Usage: ``python benchmarks/fe2.py [--quick]``.  Last stdout line: one JSON object.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from mpi4py import MPI

import numpy as np
from dolfinx import mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials.j2 import J2Material, J2Phase, SwiftHardening
from mpic_fenicsx.multiscale import DP_FRACTIONS, RVE, dp_unit_cell
from mpic_fenicsx.multiscale.fe2 import FE2Material, FE2Solver
from mpic_fenicsx.solvers.solid import DisplacementBC

ROOT = Path(__file__).resolve().parents[1]

E, NU = 210.0, 0.3  # GPa
PHASES = [
    J2Phase(E, NU, SwiftHardening(0.500, 93.0, 0.21)),
    J2Phase(E, NU, SwiftHardening(2.550, 800.0, 0.20)),
]
F_PL = np.array([[1.02, 0.002], [0.0, 0.99]])


def dp_rve(n=6, bc="periodic"):
    """The dual-phase RVE on n x n cells, 4 particles per cell, boundary conditions ``bc``."""
    return RVE(J2Material(PHASES), phase=dp_unit_cell(), n=n, bc=bc, per_cell=4, seed=1)


def rve_costs(n):
    """RVE costs on n x n cells: solve, tangent and Newton-iteration times, tangent error.

    The tangent is checked against central finite differences of P at F_PL.
    """
    rve = dp_rve(n)
    rve.solve(np.eye(2), tangent=False)  # JIT warm-up
    t = rve.solver.timing
    tangent_s, per_iter = np.inf, np.inf
    for _ in range(3):  # best of 3: single millisecond timings on a loaded machine
        for k in t:
            t[k] = 0
        res = rve.solve(F_PL, commit=False)
        it = max(t["iterations"], 1)
        per_iter = min(per_iter, (t["material"] + t["assemble"] + t["factor_solve"]) / it)
        tangent_s = min(tangent_s, res.tangent_seconds)
    h = 1e-6
    A = np.zeros((2, 2, 2, 2))
    for k in range(2):
        for L in range(2):
            dF = np.zeros((2, 2))
            dF[k, L] = h
            A[:, :, k, L] = (
                rve.solve(F_PL + dF, tangent=False, commit=False).P
                - rve.solve(F_PL - dF, tangent=False, commit=False).P
            )[:2, :2] / (2 * h)
    tic = time.perf_counter()
    rve.solve(F_PL, tangent=False, commit=False)
    t_solve = time.perf_counter() - tic
    return {
        "rve_solve_s": t_solve,
        "tangent_s": tangent_s,
        "newton_iteration_s": per_iter,
        "tangent_cost_ratio": tangent_s / per_iter,
        "tangent_fd_rel_err": float(np.abs(res.A - A).max() / np.abs(A).max()),
        "P11": float(res.P[0, 0]),
    }


def strip(nx, n_rve=4, strains=(0.001, 0.004), dim=2, **policy):
    """FE² tension of an nx x 1 strip of dual-phase RVEs under a reuse ``policy``.

    Collective.

    Args:
        nx: Macro cells along the strip.
        n_rve: Cells per side of each RVE (2D).
        strains: The applied macro strains, in order.
        dim: 2 (plane-strain strip of triangles) or 3 (an nx x 1 x 1 bar of tetrahedra
            whose particles own 3D DP RVEs, :func:`dp_rve_3d`).
        **policy: Keyword arguments of :class:`FE2Material` (the reuse policy).

    Returns:
        The reactions at each strain, the step times, the CPU time, the material's
        counters and the macro Newton iterations.
    """
    comm = MPI.COMM_WORLD
    if dim == 2:
        msh = mesh.create_rectangle(comm, [[0, 0], [nx, 1]], [nx, 1], mesh.CellType.triangle)
        rve = dp_rve(n_rve)
    else:
        msh = mesh.create_box(
            comm, [[0.0] * 3, [float(nx), 1.0, 1.0]], [nx, 1, 1], mesh.CellType.tetrahedron
        )
        rve = dp_rve_3d()
    sw = Swarm.gauss(msh, 1)
    mat = FE2Material(rve, sw, **policy)

    def pull(x, t0, t1):
        n = x.shape[1]
        return np.vstack([np.full(n, (t1 - t0) * nx)] + [np.zeros(n)] * (dim - 1))

    # x = 0 free to contract; the lines x = 0, y = 0 (and x = 0, z = 0) hold y (z)
    bcs = [
        DisplacementBC(lambda x: np.isclose(x[0], 0.0), None, components=[0], name="left"),
        *(
            DisplacementBC(
                lambda x, k=k: np.isclose(x[0], 0.0) & np.isclose(x[k], 0.0),
                None,
                components=[k],
            )
            for k in range(1, dim)
        ),
        DisplacementBC(lambda x: np.isclose(x[0], nx), pull, components=[0], name="right"),
    ]
    s = FE2Solver(sw, mat, degree=1, mode="follow", bcs=bcs, rtol=1e-9)
    times, R = [], []
    c0 = time.process_time()
    for e in strains:
        tic = time.perf_counter()
        s.step(e)
        times.append(time.perf_counter() - tic)
        R.append(s.history[-1].reactions["right"][0])
    cpu = time.process_time() - c0
    macro_its = sum(r.iterations for r in s.history if r.converged)
    return {
        "particles": sw.num_global,
        "step_s": float(np.mean(times)),
        "total_s": float(sum(times)),
        "cpu_s": cpu,
        "reaction": R,
        "stats": dict(mat.stats),
        "macro_iterations": macro_its,
    }


def resolution_table(quick):
    """MPIC RVE on n x n grids with k particles per cell against a body-fitted FEM RVE.

    The MPIC RVE has random or regular particles, moment:2 weights and phases per
    particle; the reference is a fine body-fitted Gauss FEM RVE (gmsh, meshes/). Reported:
    relative error of P11 at F_PL (periodic BCs) and the solve time (best of 2).
    """
    from mpic_fenicsx.multiscale import mesh_from_geo

    mat = J2Material(PHASES)
    h_ref = 0.04 if quick else 0.025
    msh, ph = mesh_from_geo("dp_unit_cell", h=h_ref)
    P_ref = (
        RVE(mat, mesh=msh, cell_phase=ph, bc="periodic", particles="gauss", per_cell=2)
        .solve(F_PL, tangent=False)
        .P[0, 0]
    )
    ref = {"h": h_ref, "cells": msh.topology.index_map(2).size_local, "P11": float(P_ref)}
    rows = []
    for layout, n, k in itertools.product(
        ("random", "regular"), (4, 8, 12) if quick else (4, 8, 12, 16, 24), (4, 9)
    ):
        rve = RVE(
            mat, phase=dp_unit_cell(), n=n, bc="periodic", particles=layout, per_cell=k, seed=1
        )
        ts = []
        for _ in range(2):
            tic = time.perf_counter()
            P = rve.solve(F_PL, tangent=False, commit=False).P
            ts.append(time.perf_counter() - tic)
        rows.append(
            {
                "layout": layout,
                "cells_per_side": n,
                "per_cell": k,
                "particles": rve.swarm.num_local,
                "martensite_fraction_err": float(rve.fractions[1] - DP_FRACTIONS[1]),
                "P11": float(P[0, 0]),
                "rel_err": float(abs(P[0, 0] / P_ref - 1)),
                "seconds": min(ts),
            }
        )
    return ref, rows


def dp_rve_3d(n=3, bc="periodic"):
    """The 3D dual-phase RVE: martensite prism along z, n^3 hexahedra, 8 regular particles each."""
    return RVE(
        J2Material(PHASES),
        phase=dp_unit_cell(),
        n=n,
        bc=bc,
        cell="hexahedron",
        particles="regular",
        per_cell=8,
    )


def rve_stage(nmacro, reps, dim=2):
    """The RVE stage of FE² alone: ``FE2Material.update`` on a macro strip or bar.

    2D: a strip of ``nmacro`` triangles (DP RVEs of 4 x 4 cells); 3D: a bar of
    ``nmacro`` tetrahedra (``nmacro // 6`` cubes; 3D DP RVEs, :func:`dp_rve_3d`). One
    particle per macro cell, distributed over the ranks (each rank solves its own
    particles' RVEs). Timed between barriers, best of ``reps``; prints one JSON line
    (rank 0).
    """
    comm = MPI.COMM_WORLD
    if dim == 2:
        msh = mesh.create_rectangle(
            comm, [[0, 0], [nmacro // 2, 1]], [nmacro // 2, 1], mesh.CellType.triangle
        )
        rve = dp_rve(4)
    else:
        k = max(1, nmacro // 6)
        msh = mesh.create_box(
            comm, [[0.0] * 3, [float(k), 1.0, 1.0]], [k, 1, 1], mesh.CellType.tetrahedron
        )
        rve = dp_rve_3d()
    sw = Swarm.gauss(msh, 1)
    sw.add_field("F", shape=(3, 3))  # committed macro F (SolidSolver creates it otherwise)
    sw.fields["F"][:] = np.eye(3)
    mat = FE2Material(rve, sw)
    n = sw.num_local
    f = np.tile(np.eye(3), (n, 1, 1))
    f[:, 0, 0] += 0.003 + 0.0005 * (sw.ids % 4)  # plastic for all, a few micro iterations each
    f[:, 1, 1] -= 0.003
    st = mat.initial_state(n)
    mat.update(f, st["be"], st["eps_p"])  # warm-up (first factorizations, caches)
    best, cpu = np.inf, np.inf
    for _ in range(reps):
        mat.discard_trial()
        comm.Barrier()
        tic, c0 = time.perf_counter(), time.process_time()
        mat.update(f, st["be"], st["eps_p"])
        c = time.process_time() - c0
        comm.Barrier()
        best, cpu = min(best, time.perf_counter() - tic), min(cpu, c)
    counts = comm.gather(n, root=0)
    cpu = comm.allreduce(cpu, op=MPI.MAX)
    if comm.rank == 0:
        print(
            json.dumps(
                {
                    "seconds": best,
                    "cpu_seconds": cpu,
                    "particles_per_rank": counts,
                    "rve_particles": rve.swarm.num_local,
                    "rve_dofs": len(rve.solver.full.array),
                }
            )
        )


#: one BLAS/OpenMP thread per rank, so that 2 ranks cannot oversubscribe 2 cores with
#: BLAS threads (a precaution: at 2x1 RVEs of 4x4 cells no difference was measurable)
SINGLE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _child(cmd: list[str], env: dict, timeout: float = 600.0, attempts: int = 2) -> str:
    """Stdout of a child run; a run that exceeds ``timeout`` is killed and started again.

    A 2-rank child has been seen to hang in ``MPI_Init`` (one rank never started, on a
    loaded machine), which would otherwise stop the benchmark for good.

    Raises:
        RuntimeError: every attempt timed out.
        subprocess.CalledProcessError: the child failed.
    """
    for _ in range(attempts):
        # own process group: a timeout ends mpiexec and the ranks it started
        p = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            start_new_session=True,
        )
        try:
            out, err = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.communicate()
            continue
        if p.returncode:
            raise subprocess.CalledProcessError(p.returncode, cmd, out, err)
        return out
    raise RuntimeError(f"{' '.join(cmd)} timed out {attempts} times (timeout={timeout} s)")


def parallel_efficiency(nmacro, reps=5, rounds=3, dim=2):
    """T1 / (2 T2) of :func:`rve_stage` in subprocesses under mpiexec -n 1 and -n 2.

    The two are alternated ``rounds`` times; the best time of each counts. Also the RVE
    solves (each with its tangent) per second and per core on 1 and on 2 ranks.
    """
    mpiexec = str(Path(sys.executable).with_name("mpiexec"))
    env = {**os.environ, **SINGLE_THREAD}
    runs = {1: [], 2: []}
    for _ in range(rounds):
        for n in (1, 2):
            cmd = [mpiexec, "-n", str(n), sys.executable, __file__, "--rve-stage", str(nmacro)]
            cmd += ["--reps", str(reps), "--dim", str(dim)]
            runs[n].append(json.loads(_child(cmd, env).strip().splitlines()[-1]))
    best = {n: min(runs[n], key=lambda x: x["seconds"]) for n in runs}
    eff = best[1]["seconds"] / (2 * best[2]["seconds"])
    cpu_eff = best[1]["cpu_seconds"] / (2 * min(x["cpu_seconds"] for x in runs[2]))
    counts = best[2]["particles_per_rank"]
    return {
        "dim": dim,
        "macro_particles": nmacro,
        "rve_particles": best[1]["rve_particles"],
        "rve_dofs": best[1]["rve_dofs"],
        "rve_solves_per_second_per_core": nmacro / best[1]["seconds"],
        "rve_solves_per_second_per_core_2_ranks": nmacro / (2 * best[2]["seconds"]),
        # the same per CPU second of one rank (less sensitive to a loaded machine)
        "rve_solves_per_cpu_second": nmacro / min(x["cpu_seconds"] for x in runs[1]),
        "efficiency": eff,
        "cpu_efficiency": cpu_eff,
        "t1_s": best[1]["seconds"],
        "t2_s": best[2]["seconds"],
        "all_t1_s": [x["seconds"] for x in runs[1]],
        "all_t2_s": [x["seconds"] for x in runs[2]],
        "particles_per_rank_2": counts,
        "balance_bound": float(np.mean(counts) / max(counts)),
    }


def rve_stage_rows(quick: bool) -> dict:
    """The 2D and 3D RVE-stage rows (:func:`parallel_efficiency`), printed on rank 0.

    Empty when run under mpiexec (the rows start their own 1- and 2-rank runs).
    """
    if MPI.COMM_WORLD.size != 1:
        return {}
    rows = {}
    for dim, nmacro in ((2, 16 if quick else 32), (3, 12 if quick else 24)):
        par = parallel_efficiency(
            nmacro, reps=5 if dim == 2 else 3, rounds=3 if quick else 5, dim=dim
        )
        rows[f"{dim}d"] = par
        print(
            f"RVE stage {dim}D ({nmacro} macro particles, RVEs of {par['rve_particles']} "
            f"particles / {par['rve_dofs']} dofs, one thread per rank, best of "
            f"{len(par['all_t1_s'])} runs): 1 rank {par['t1_s']:.3f} s, 2 ranks "
            f"{par['t2_s']:.3f} s (particles per rank {par['particles_per_rank_2']}) -> "
            f"{par['rve_solves_per_second_per_core']:.1f} RVE solves/s/core "
            f"({par['rve_solves_per_cpu_second']:.1f} per CPU second), efficiency "
            f"{par['efficiency']:.2f} (CPU-time efficiency {par['cpu_efficiency']:.2f})"
        )
    return rows


def stage_keys(stage: dict) -> dict:
    """The headline keys of the RVE-stage rows (2D plain, 3D with ``_3d``)."""
    out = {}
    for dim, suffix in (("2d", ""), ("3d", "_3d")):
        r = stage.get(dim)
        nan = float("nan")
        out[f"rve_solves_per_second_per_core{suffix}"] = (
            r["rve_solves_per_second_per_core"] if r else nan
        )
        out[f"rve_stage_efficiency_2_ranks{suffix}"] = r["efficiency"] if r else nan
    return out


def fig9_curves(size: str, refine_fem: bool) -> dict:
    """The Fig. 9 curves of ``demos/ahss_rve.py`` at a size against body-fitted FEM.

    Reported: the max relative difference of each MPIC curve from its body-fitted FEM
    curve (and, with ``refine_fem``, the FEM cell again at half the mesh size, to show
    how converged that reference is).
    """
    from loader import load_demo

    demo = load_demo("ahss_rve")
    prm = dict(demo.SIZES[size])
    out = {
        "size": size,
        "fem": "body-fitted gmsh" if demo.body_fitted() else "Gauss points on the MPIC grid",
        "curves": {},
        "rel_diff": {},
    }
    for steel in ("DP", "TRIP"):
        for bc in ("linear", "periodic"):
            t0 = time.perf_counter()
            m, _ = demo.curve(steel, bc, "MPIC", prm)
            t1 = time.perf_counter()
            f, _ = demo.curve(steel, bc, "FEM", prm)
            t2 = time.perf_counter()
            mv, fv = np.array(m["von_mises"]), np.array(f["von_mises"])
            key = f"{steel}/{bc}"
            out["rel_diff"][key] = float(np.max(np.abs(mv - fv) / fv))
            out["curves"][key] = {
                "strain": m["strain"],
                "mpic": m["von_mises"],
                "fem": f["von_mises"],
                "mpic_s": t1 - t0,
                "fem_s": t2 - t1,
                "mpic_fractions": m["fractions"],
            }
            if refine_fem:
                fine = dict(prm, h=prm["h"] / 2)
                ff, _ = demo.curve(steel, bc, "FEM", fine)
                out["curves"][key]["fem_half_h"] = ff["von_mises"]
                out["curves"][key]["mpic_vs_fem_half_h"] = float(
                    np.max(np.abs(mv - np.array(ff["von_mises"])) / np.array(ff["von_mises"]))
                )
    out["max_rel_diff"] = max(out["rel_diff"].values())
    return out


def main(argv=None) -> dict:
    """Run the FE² benchmark (or, with ``--rve-stage``, one RVE stage); print the JSON.

    Collective.
    """
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rve-stage", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--reps", type=int, default=5, help=argparse.SUPPRESS)
    ap.add_argument("--dim", type=int, default=2, choices=(2, 3), help=argparse.SUPPRESS)
    ap.add_argument(
        "--rve-stage-only",
        action="store_true",
        help="only the RVE-stage rows (solves per second per core, efficiency on 2 ranks)",
    )
    args = ap.parse_args(argv)
    if args.rve_stage:
        rve_stage(args.rve_stage, args.reps, args.dim)
        return {}
    if args.rve_stage_only:
        stage = rve_stage_rows(args.quick)
        summary = {**stage_keys(stage), "rve_stage": stage, "load_average": list(os.getloadavg())}
        if MPI.COMM_WORLD.rank == 0:
            print(json.dumps(summary))
        return summary
    rank0 = MPI.COMM_WORLD.rank == 0
    say = print if rank0 else (lambda *a, **k: None)
    costs = rve_costs(6)
    say(
        f"RVE 6x6 DP periodic: solve {costs['rve_solve_s']:.3f} s, tangent "
        f"{costs['tangent_s']:.4f} s, one Newton iteration {costs['newton_iteration_s']:.4f} s -> "
        f"ratio {costs['tangent_cost_ratio']:.2f}; tangent vs FD {costs['tangent_fd_rel_err']:.2e}"
    )
    sizes = (1, 2) if args.quick else (1, 2, 4)
    scaling = []
    for nx in sizes:
        r = strip(nx, strains=(0.001, 0.004))
        scaling.append({"macro_particles": r["particles"], "step_s": r["step_s"]})
        say(
            f"FE2 strip {nx}x1 ({r['particles']} macro particles): {r['step_s']:.3f} s per macro "
            "step"
        )
    r = strip(2, strains=(0.001, 0.004), dim=3)
    st = r["stats"]
    macro_3d = {
        "macro_particles": r["particles"],
        "step_s": r["step_s"],
        "cpu_s": r["cpu_s"],
        "macro_iterations": r["macro_iterations"],
        "rve_solves": MPI.COMM_WORLD.allreduce(st["solves"]),
        "reaction": r["reaction"],
    }
    say(
        f"FE2 3D bar 2x1x1 ({r['particles']} tetrahedra, 3D DP RVEs of 3x3x3 hexahedra): "
        f"{r['step_s']:.3f} s per macro step ({macro_3d['rve_solves']} RVE solves, "
        f"{r['macro_iterations']} macro iterations in 2 steps)"
    )
    reuse = {}
    # two scenes: the plastic tension of the tests (elastic step, then yield), and an
    # elastic-dominated one (4 steps below yield: where (b) and (c) save the most)
    cases = {"plastic": (0.001, 0.004), "elastic": (0.0004, 0.0008, 0.0012, 0.0016)}
    policies = (
        ("a_skip_elastic", dict(skip_tol=2e-3)),
        ("b_shared_elastic_tangent", dict(shared_elastic_tangent=True)),
        ("c_modified_newton", dict(modified_newton=True)),
    )
    for case, strains in cases.items():
        # best of two runs (CPU time of this process: the shared machine's load inflates wall time)
        full = min((strip(2, strains=strains) for _ in range(2)), key=lambda r: r["cpu_s"])
        for key, pol in policies:
            r = min((strip(2, strains=strains, **pol) for _ in range(2)), key=lambda r: r["cpu_s"])
            err = float(
                np.abs(np.array(r["reaction"]) - full["reaction"]).max()
                / np.abs(full["reaction"]).max()
            )
            st, fs = r["stats"], full["stats"]
            entry = {
                "speedup": full["cpu_s"] / r["cpu_s"],
                "wall_speedup": full["total_s"] / r["total_s"],
                "reaction_rel_err": err,
                "rve_solves": st["solves"],
                "tangents": st["tangents"],
                "skipped": st["skipped"],
                "micro_iterations": st["micro_iterations"],
                "macro_iterations": r["macro_iterations"],
                "full_rve_solves": fs["solves"],
                "full_tangents": fs["tangents"],
                "full_micro_iterations": fs["micro_iterations"],
                "full_macro_iterations": full["macro_iterations"],
            }
            reuse[key if case == "plastic" else f"{key}_elastic"] = entry
            say(
                f"reuse {key} ({case}): speed-up {entry['speedup']:.2f} (CPU; wall "
                f"{entry['wall_speedup']:.2f}), reaction error {err:.2e}, solves "
                f"{st['solves']}/{fs['solves']}, tangents {st['tangents']}/{fs['tangents']}, micro "
                f"its {st['micro_iterations']}/{fs['micro_iterations']}, macro its "
                f"{r['macro_iterations']}/{full['macro_iterations']}"
            )
    ref, table = resolution_table(args.quick)
    say(
        f"reference: body-fitted Gauss FEM (gmsh h = {ref['h']}, {ref['cells']} cells), P11 = "
        f"{ref['P11']:.6f} GPa"
    )
    for row in table:
        say(
            f"RVE {row['layout']:7s} {row['cells_per_side']:2d}x{row['cells_per_side']:<2d} "
            f"{row['per_cell']} particles/cell: martensite fraction error "
            f"{row['martensite_fraction_err']:+.4f}, P11 = {row['P11']:.6f} GPa, error "
            f"{row['rel_err']:.2e}, {row['seconds']:.3f} s"
        )
    stage = rve_stage_rows(args.quick)
    par = stage.get("2d", {})
    eff = par.get("efficiency", float("nan"))
    fig9 = fig9_curves("tiny" if args.quick else "small", refine_fem=not args.quick)
    say(
        f"Fig. 9 curves ({fig9['size']}; FEM: {fig9['fem']}), max relative difference MPIC vs FEM: "
        + ", ".join(f"{k} {v:.3f}" for k, v in fig9["rel_diff"].items())
    )
    if not args.quick:
        say(
            "  against the FEM cell at half the mesh size: "
            + ", ".join(f"{k} {c['mpic_vs_fem_half_h']:.3f}" for k, c in fig9["curves"].items())
        )
    summary = {
        "mpic_vs_fem_max_rel_diff": fig9["max_rel_diff"],
        "fig9": fig9,
        "rve_solve_s": costs["rve_solve_s"],
        "tangent_cost_ratio": costs["tangent_cost_ratio"],
        "tangent_fd_rel_err": costs["tangent_fd_rel_err"],
        "macro_step_scaling": scaling,
        "macro_step_3d": macro_3d,
        "reuse": reuse,
        "rve_resolution_table": table,
        "rve_resolution_reference": ref,
        **stage_keys(stage),
        "rve_parallel_efficiency_2": eff,
        "rve_parallel": par,
        "rve_stage": stage,
        "load_average": list(os.getloadavg()),
    }
    say(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
