"""Set-up benchmark: creating a swarm and its weights, against one DOLFINx assembly.

Usage: ``[mpiexec -n P] python benchmarks/setup.py [--quick] [--n N] [--per-cell K]``

The case of the issue: P1 vector elasticity, ``2 mu eps(u):eps(v) + lambda div u div v``,
on ``create_unit_cube(16, 16, 16)`` (tetrahedra). Timed, each the minimum of several
repeats (max over ranks), after one untimed warm-up (JIT modules loaded):

* **set-up** = ``Swarm.fill(mesh, 12, "random")`` + ``swarm.set_weights("moment:1")``
  + computing the weights (``swarm.weights``), split into ``fill``, ``set_weights``
  and ``weights``; ``fill`` is split further into the locator (mesh connectivity,
  geometry, neighbourhood communicator) and the rest (seeding, placement);
* **assembly** = one ``dolfinx.fem.petsc.assemble_matrix(a)`` + ``A.assemble()`` of the
  P1 elasticity matrix with DOLFINx's own Gauss rule (the form compiled beforehand),
  and, for reference, the same into a preallocated matrix.

``setup_ratio`` = set-up / assembly (its floor is 2); ``setup_ratio_preallocated`` uses
the preallocated assembly; ``setup_ratio_cpu`` is the ratio of process CPU times (less
sensitive to other jobs on shared cores). ``--quick`` runs fewer repeats of the same case.

Prints a table, then as the last line (rank 0) one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time

from mpi4py import MPI

import dolfinx
import dolfinx.fem.petsc
import ufl
from dolfinx import fem

from mpic_fenicsx import Swarm
from mpic_fenicsx.compat import versions
from mpic_fenicsx.quadrature import weights as qweights
from mpic_fenicsx.swarm.locate import Locator


def tmax(comm, t: float) -> float:
    """The maximum of the time ``t`` over the ranks of ``comm``. Collective."""
    return comm.allreduce(t, op=MPI.MAX)


def elasticity_form(mesh):
    """The P1 vector linear-elasticity bilinear form on ``mesh`` (UFL, standard dx)."""
    V = fem.functionspace(mesh, ("Lagrange", 1, (mesh.geometry.dim,)))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    mu, lmbda = 1.0, 1.25

    def eps(w):
        return ufl.sym(ufl.grad(w))

    a = (2 * mu * ufl.inner(eps(u), eps(v)) + lmbda * ufl.div(u) * ufl.div(v)) * ufl.dx
    return fem.form(a)


def time_assembly(comm, a, repeats: int) -> tuple[float, float, float]:
    """Best times of assembling the form ``a``. Collective.

    Returns:
        The wall time into a freshly created matrix, the wall time into a preallocated
        one, and the CPU time of the fresh assembly (each the max over ranks).
    """
    fresh, pre, cpu = [], [], []
    A0 = dolfinx.fem.petsc.create_matrix(a)
    for _ in range(repeats):
        comm.barrier()
        t0, c0 = time.perf_counter(), time.process_time()
        A = dolfinx.fem.petsc.assemble_matrix(a)
        A.assemble()
        fresh.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        A.destroy()
        comm.barrier()
        A0.zeroEntries()
        t0 = time.perf_counter()
        dolfinx.fem.petsc.assemble_matrix(A0, a)
        A0.assemble()
        pre.append(time.perf_counter() - t0)
    A0.destroy()
    return tmax(comm, min(fresh)), tmax(comm, min(pre)), tmax(comm, min(cpu))


def time_setup(comm, mesh, per_cell: int, scheme: str, repeats: int) -> dict:
    """Best times of the particle set-up on ``mesh``, after one warm-up. Collective.

    Args:
        comm: Communicator of the mesh.
        mesh: The mesh to fill.
        per_cell: Random particles per cell.
        scheme: Weight scheme passed to ``Swarm.set_weights``.
        repeats: Timed repeats.

    Returns:
        The times of fill, set_weights, the weight computation and the point locator
        (max over ranks, min over repeats), with the particle count, the fallback cells
        and the sum of the weights.
    """
    best: dict[str, float] = {}
    info = {}
    for r in range(repeats + 1):  # the first is a warm-up
        comm.barrier()
        c0 = time.process_time()
        t0 = time.perf_counter()
        s = Swarm.fill(mesh, per_cell, "random", seed=r)
        t1 = time.perf_counter()
        s.set_weights(scheme)
        t2 = time.perf_counter()
        w = s.weights
        t3 = time.perf_counter()
        c3 = time.process_time()
        comm.barrier()
        t4 = time.perf_counter()
        Locator(mesh)
        t5 = time.perf_counter()
        split = {
            "setup_s": t3 - t0,
            "fill_s": t1 - t0,
            "set_weights_s": t2 - t1,
            "weights_s": t3 - t2,
            "locator_s": t5 - t4,
            "setup_cpu_s": c3 - c0,
        }
        split = {k: tmax(comm, v) for k, v in split.items()}
        if r > 0:
            for k, v in split.items():
                best[k] = min(best.get(k, float("inf")), v)
        info = {
            "particles": s.num_global,
            "fallbacks": qweights.weight_report(s)["fallbacks"],
            "weights_total": float(comm.allreduce(float(w.sum()), op=MPI.SUM)),
        }
    best["fill_rest_s"] = max(best["fill_s"] - best["locator_s"], 0.0)
    best.update(info)
    return best


def main() -> None:
    """Time the set-up against one assembly and print the JSON on rank 0. Collective."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="3 repeats instead of 7 (same case)")
    p.add_argument(
        "--n", type=int, default=16, help="cells per direction of the unit cube (default 16)"
    )
    p.add_argument("--per-cell", type=int, default=12, help="particles per cell (default 12)")
    p.add_argument("--scheme", default="moment:1", help="weight scheme (default moment:1)")
    args = p.parse_args()
    comm = MPI.COMM_WORLD
    repeats = 3 if args.quick else 7
    n = args.n
    mesh = dolfinx.mesh.create_unit_cube(comm, n, n, n, dolfinx.mesh.CellType.tetrahedron)
    a = elasticity_form(mesh)
    t_asm, t_pre, t_asm_cpu = time_assembly(comm, a, repeats)
    res = time_setup(comm, mesh, args.per_cell, args.scheme, repeats)
    res.update(
        {
            "case": (
                f"P1 elasticity, unit cube {n}^3 tetrahedra, {args.per_cell} random "
                f"particles per cell, {args.scheme}"
            ),
            "ranks": comm.size,
            "cells": int(mesh.topology.index_map(3).size_global),
            "assembly_s": t_asm,
            "assembly_preallocated_s": t_pre,
            "assembly_cpu_s": t_asm_cpu,
        }
    )
    # The same ratio in CPU time of the process: less sensitive to other jobs sharing the cores.
    res["setup_ratio_cpu"] = res["setup_cpu_s"] / t_asm_cpu
    res["setup_ratio"] = res["setup_s"] / t_asm
    res["setup_ratio_preallocated"] = res["setup_s"] / t_pre
    res["versions"] = versions()
    if comm.rank == 0:
        rows = [
            ("Swarm.fill", res["fill_s"]),
            ("  locator (connectivity, geometry, graph comm)", res["locator_s"]),
            ("  seeding and placement", res["fill_rest_s"]),
            (f"set_weights({args.scheme!r})", res["set_weights_s"]),
            ("weights (computed)", res["weights_s"]),
            ("set-up total", res["setup_s"]),
            ("DOLFINx assemble_matrix (new matrix)", t_asm),
            ("DOLFINx assemble_matrix (preallocated)", t_pre),
        ]
        print(
            f"{res['case']}; {res['cells']} cells, {res['particles']} particles, {comm.size} "
            f"rank(s); moment fallbacks {res['fallbacks']}"
        )
        for name, t in rows:
            print(f"  {name:<50s} {1e3 * t:9.2f} ms")
        print(
            f"  setup_ratio = {res['setup_ratio']:.2f} (preallocated assembly: "
            f"{res['setup_ratio_preallocated']:.2f}; in CPU time: {res['setup_ratio_cpu']:.2f})"
        )
        print(json.dumps(res))


if __name__ == "__main__":
    main()
