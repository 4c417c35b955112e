"""Benchmark: RVE and FE² costs (Asgari & Moresi 2012, section 4).

* RVE solve time (DP unit cell, periodic BCs, 2 % plastic stretch);
* ``tangent_cost_ratio``: consistent-tangent time (one assembly + one MUMPS LU of
  K_dd + matSolve on d^2 columns) / mean time of one micro Newton iteration;
* ``tangent_fd_rel_err``: tangent vs central differences of P_macro(F_macro);
* FE² macro step time vs number of macro particles (strip in tension);
* reuse policies (a) skip-elastic, (b) shared elastic tangent, (c) modified Newton:
  speed-up and reaction error vs the full FE² run;
* RVE resolution table (cells per side -> P11, time);
* parallel efficiency of the RVE stage (the same RVE solves spread over 1 and 2 ranks,
  measured in subprocesses under mpiexec): T1 / (2 T2).

Usage: ``python benchmarks/fe2.py [--quick]``.  Last stdout line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from mpi4py import MPI

import numpy as np

from dolfinx import mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials.j2 import J2Material, J2Phase, SwiftHardening
from mpic_fenicsx.multiscale import RVE, dp_unit_cell
from mpic_fenicsx.multiscale.fe2 import FE2Material, FE2Solver
from mpic_fenicsx.solvers.solid import DisplacementBC

E, NU = 210.0, 0.3  # GPa
PHASES = [J2Phase(E, NU, SwiftHardening(0.500, 93.0, 0.21)), J2Phase(E, NU, SwiftHardening(2.550, 800.0, 0.20))]
F_PL = np.array([[1.02, 0.002], [0.0, 0.99]])


def dp_rve(n=6, bc="periodic"):
    return RVE(J2Material(PHASES), phase=dp_unit_cell(), n=n, bc=bc, per_cell=4, seed=1)


def rve_costs(n):
    rve = dp_rve(n)
    rve.solve(np.eye(2), tangent=False)  # JIT warm-up
    t = rve.solver.timing
    for k in t:
        t[k] = 0
    res = rve.solve(F_PL, commit=False)
    it = max(t["iterations"], 1)
    per_iter = (t["material"] + t["assemble"] + t["factor_solve"]) / it
    h = 1e-6
    A = np.zeros((2, 2, 2, 2))
    for k in range(2):
        for L in range(2):
            dF = np.zeros((2, 2))
            dF[k, L] = h
            A[:, :, k, L] = (
                rve.solve(F_PL + dF, tangent=False, commit=False).P - rve.solve(F_PL - dF, tangent=False, commit=False).P
            )[:2, :2] / (2 * h)
    tic = time.perf_counter()
    rve.solve(F_PL, tangent=False, commit=False)
    t_solve = time.perf_counter() - tic
    return {
        "rve_solve_s": t_solve,
        "tangent_s": res.tangent_seconds,
        "newton_iteration_s": per_iter,
        "tangent_cost_ratio": res.tangent_seconds / per_iter,
        "tangent_fd_rel_err": float(np.abs(res.A - A).max() / np.abs(A).max()),
        "P11": float(res.P[0, 0]),
    }


def strip(nx, n_rve=4, strains=(0.001, 0.004), **policy):
    comm = MPI.COMM_WORLD
    msh = mesh.create_rectangle(comm, [[0, 0], [nx, 1]], [nx, 1], mesh.CellType.triangle)
    sw = Swarm.gauss(msh, 1)
    mat = FE2Material(dp_rve(n_rve), sw, **policy)
    bcs = [
        DisplacementBC(lambda x: np.isclose(x[0], 0.0), None, components=[0], name="left"),
        DisplacementBC(lambda x: np.isclose(x[0], 0.0) & np.isclose(x[1], 0.0), None, components=[1]),
        DisplacementBC(
            lambda x: np.isclose(x[0], nx),
            lambda x, t0, t1: np.vstack([np.full(x.shape[1], (t1 - t0) * nx), np.zeros(x.shape[1])]),
            components=[0], name="right",
        ),
    ]
    s = FE2Solver(sw, mat, degree=1, mode="follow", bcs=bcs, rtol=1e-9)
    times, R = [], []
    for e in strains:
        tic = time.perf_counter()
        s.step(e)
        times.append(time.perf_counter() - tic)
        R.append(s.history[-1].reactions["right"][0])
    return {"particles": sw.num_global, "step_s": float(np.mean(times)), "total_s": float(sum(times)),
            "reaction": R, "stats": mat.stats}


def rve_stage(nsolves):
    """The RVE stage alone: nsolves RVE solves split over the ranks; prints max time."""
    comm = MPI.COMM_WORLD
    rve = dp_rve(4)
    rve.solve(np.eye(2), tangent=False)
    mine = range(comm.rank, nsolves, comm.size)
    comm.Barrier()
    tic = time.perf_counter()
    for k in mine:
        rve.solve(np.array([[1.0 + 0.002 * (1 + k % 5), 0.0], [0.0, 0.995]]), commit=False)
    t = comm.allreduce(time.perf_counter() - tic, op=MPI.MAX)
    if comm.rank == 0:
        print(json.dumps({"seconds": t}))


def parallel_efficiency(nsolves):
    mpiexec = str(Path(sys.executable).with_name("mpiexec"))
    out = {}
    for n in (1, 2):
        r = subprocess.run([mpiexec, "-n", str(n), sys.executable, __file__, "--rve-stage", str(nsolves)],
                           capture_output=True, text=True, check=True)
        out[n] = json.loads(r.stdout.strip().splitlines()[-1])["seconds"]
    return out[1] / (2 * out[2]), out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rve-stage", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.rve_stage:
        rve_stage(args.rve_stage)
        return {}
    rank0 = MPI.COMM_WORLD.rank == 0
    say = print if rank0 else (lambda *a, **k: None)
    costs = rve_costs(6)
    say(f"RVE 6x6 DP periodic: solve {costs['rve_solve_s']:.3f} s, tangent {costs['tangent_s']:.4f} s, "
        f"one Newton iteration {costs['newton_iteration_s']:.4f} s -> ratio {costs['tangent_cost_ratio']:.2f}; "
        f"tangent vs FD {costs['tangent_fd_rel_err']:.2e}")
    sizes = (1, 2) if args.quick else (1, 2, 4)
    scaling = []
    for nx in sizes:
        r = strip(nx, strains=(0.001, 0.004))
        scaling.append({"macro_particles": r["particles"], "step_s": r["step_s"]})
        say(f"FE2 strip {nx}x1 ({r['particles']} macro particles): {r['step_s']:.3f} s per macro step")
    full = strip(2)
    reuse = {}
    for key, pol in (("a_skip_elastic", dict(skip_tol=2e-3)), ("b_shared_elastic_tangent", dict(shared_elastic_tangent=True)),
                     ("c_modified_newton", dict(modified_newton=True))):
        r = strip(2, **pol)
        err = float(np.abs(np.array(r["reaction"]) - full["reaction"]).max() / np.abs(full["reaction"]).max())
        reuse[key] = {"speedup": full["total_s"] / r["total_s"], "reaction_rel_err": err,
                      "rve_solves": r["stats"]["solves"], "tangents": r["stats"]["tangents"], "skipped": r["stats"]["skipped"]}
        say(f"reuse {key}: speed-up {reuse[key]['speedup']:.2f}, reaction error {err:.2e}, "
            f"solves {r['stats']['solves']} (full {full['stats']['solves']}), tangents {r['stats']['tangents']} "
            f"(full {full['stats']['tangents']})")
    table = []
    for n in ((4, 6) if args.quick else (4, 6, 8, 12)):
        rve = dp_rve(n)
        tic = time.perf_counter()
        P = rve.solve(F_PL, tangent=False, commit=False).P
        table.append({"cells_per_side": n, "P11": float(P[0, 0]), "seconds": time.perf_counter() - tic})
        say(f"RVE {n}x{n}: P11 = {P[0, 0]:.6f} GPa, {table[-1]['seconds']:.3f} s")
    eff, raw = (float("nan"), {})
    if MPI.COMM_WORLD.size == 1:
        eff, raw = parallel_efficiency(8 if args.quick else 16)
        say(f"RVE stage: 1 rank {raw[1]:.3f} s, 2 ranks {raw[2]:.3f} s -> efficiency {eff:.2f}")
    summary = {
        "rve_solve_s": costs["rve_solve_s"],
        "tangent_cost_ratio": costs["tangent_cost_ratio"],
        "tangent_fd_rel_err": costs["tangent_fd_rel_err"],
        "macro_step_scaling": scaling,
        "reuse": reuse,
        "rve_resolution_table": table,
        "rve_parallel_efficiency_2": eff,
    }
    say(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
