"""Assembly benchmark: particle quadrature against DOLFINx's standard assembly.

Usage: ``[mpiexec -n P] python benchmarks/assembly.py [--quick]``

1. **Assembly time.** P2 vector linear elasticity, ``2 mu eps(u):eps(v) + lambda div u
   div v``, on a unit square of triangles (256x256, ``--quick`` 64x64) and a unit cube
   of tetrahedra (16^3, ``--quick`` 6^3). The particle form integrates over
   ``Swarm.gauss(mesh, 2)`` (the points of ``dx(metadata={"quadrature_degree": 2})``,
   so both forms use the same points per cell); the standard form is
   ``dolfinx.fem.form`` with that measure. Each matrix is assembled into its own
   preallocated PETSc matrix (``zeroEntries``, ``dolfinx.fem.petsc.assemble_matrix(A,
   a)``, ``A.assemble()``); the two are interleaved and the minimum of several repeats
   is kept (max over ranks). The *Gauss oracle* is ``max |A_particle - A_standard| /
   max |A_standard|`` over all entries.
2. **Rebinding.** All particles of the 2D Gauss swarm are moved by a hashed random
   displacement of up to 0.05 h and relocated with the forms' listeners detached
   (``relocate`` alone), then the first access of ``form._cpp_object`` (what every
   DOLFINx assembler does) refreshes the form's data block: weights and basis tables
   at all particles. Both times are reported and divided by one particle assembly.
3. **Error table.** ``∫ exp(x) sin(3y) dx`` over the unit square (triangles, 32x32,
   ``--quick`` 16x16) through ``mpic_fenicsx.form(f * swarm.dx)`` for 1, 3, 6, 12, 24
   and 48 particles per cell, weight schemes volume, voronoi, moment:1, moment:2,
   random layout and the regular layout at the nearest perfect square (1, 4, 4, 9, 25,
   49 particles; ``moment:k`` only where a cell has at least dim P_k particles, the
   fewest ``set_weights`` accepts). Also the relative energy-norm error of a P1 Poisson solution,
   ``-Δu = exp(x) sin(3y)``, u = 0 on the boundary, with both forms over
   ``swarm.dx``, against the same problem with a degree-8 Gauss rule. Times: weight
   computation, and one scalar assembly.

Prints tables, then as the last line (rank 0) one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import time

from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import ufl
from dolfinx import fem

import mpic_fenicsx
from mpic_fenicsx import Swarm
from mpic_fenicsx.compat import versions
from mpic_fenicsx.quadrature import weights as qweights
from mpic_fenicsx.swarm import seeding

PER_CELL = (1, 3, 6, 12, 24, 48)
SCHEMES = ("volume", "voronoi", "moment:1", "moment:2")
EXACT_INTEGRAL = (math.e - 1.0) * (1.0 - math.cos(3.0)) / 3.0


def nearest_square(n: int) -> int:
    """The perfect square nearest to ``n`` (the smaller one on a tie), at least 1."""
    k = max(1, math.floor(math.sqrt(n)))
    return min((k * k, (k + 1) * (k + 1)), key=lambda s: (abs(s - n), s))


def tmax(comm, t: float) -> float:
    """The maximum of the time ``t`` over the ranks of ``comm``. Collective."""
    return comm.allreduce(t, op=MPI.MAX)


# ---------------------------------------------------------------- elasticity
def elasticity(u, v, dx):
    """The bilinear form of isotropic linear elasticity (mu = 1, lambda = 1.25) over ``dx``."""
    mu, lmbda = 1.0, 1.25

    def eps(w):
        return ufl.sym(ufl.grad(w))

    return (2 * mu * ufl.inner(eps(u), eps(v)) + lmbda * ufl.div(u) * ufl.div(v)) * dx


def assemble_into(A: PETSc.Mat, a) -> float:
    """Zero ``A``, assemble the form ``a`` into it and return the seconds taken. Collective."""
    A.zeroEntries()
    t0 = time.perf_counter()
    dolfinx.fem.petsc.assemble_matrix(A, a)
    A.assemble()
    return time.perf_counter() - t0


def entry_max(comm, A: PETSc.Mat) -> float:
    """The largest absolute entry of ``A`` over all ranks. Collective."""
    _, _, vals = A.getValuesCSR()
    return comm.allreduce(float(np.max(np.abs(vals))) if len(vals) else 0.0, op=MPI.MAX)


def assembly_case(comm, cell: str, n: int, repeats: int) -> dict:
    """Time particle against standard assembly of P2 elasticity on one mesh. Collective.

    Args:
        comm: Communicator of the mesh.
        cell: ``"triangle"`` (unit square, n x n) or ``"tetrahedron"`` (unit cube, n^3).
        n: Cells per side.
        repeats: Interleaved assemblies of each form; the minimum time is reported.

    Returns:
        Sizes, times, their ratio, the oracle error against the standard matrix and, in
        2D, the relocate/rebind times after moving the particles.
    """
    if cell == "triangle":
        mesh = dolfinx.mesh.create_unit_square(comm, n, n)
    else:
        mesh = dolfinx.mesh.create_unit_cube(comm, n, n, n)
    gdim = mesh.geometry.dim
    V = fem.functionspace(mesh, ("Lagrange", 2, (gdim,)))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    swarm = Swarm.gauss(mesh, 2)
    t0 = time.perf_counter()
    a_p = mpic_fenicsx.form(elasticity(u, v, swarm.dx))
    t_form_p = time.perf_counter() - t0
    t0 = time.perf_counter()
    a_s = fem.form(elasticity(u, v, ufl.dx(metadata={"quadrature_degree": 2})))
    t_form_s = time.perf_counter() - t0
    A_p = dolfinx.fem.petsc.create_matrix(a_p)
    A_s = dolfinx.fem.petsc.create_matrix(a_s)
    tp, ts = [], []
    for _ in range(repeats):  # interleaved, so drifting machine load hits both
        comm.barrier()
        tp.append(assemble_into(A_p, a_p))
        comm.barrier()
        ts.append(assemble_into(A_s, a_s))
    t_p, t_s = tmax(comm, min(tp)), tmax(comm, min(ts))
    D = A_p.copy()
    D.axpy(-1.0, A_s, structure=PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN)
    oracle = entry_max(comm, D) / entry_max(comm, A_s)
    res = {
        "cell": cell,
        "n": n,
        "cells": int(mesh.topology.index_map(mesh.topology.dim).size_global),
        "dofs": int(V.dofmap.index_map.size_global * V.dofmap.index_map_bs),
        "points_per_cell": int(swarm.particles_per_cell[0]) if swarm.num_local else 0,
        "particle_s": t_p,
        "standard_s": t_s,
        "ratio": t_p / t_s,
        "oracle_max_rel_err": oracle,
        "form_particle_s": tmax(comm, t_form_p),
        "form_standard_s": tmax(comm, t_form_s),
    }
    if cell == "triangle":
        res["particles"] = swarm.num_global
        res.update(rebind_case(comm, mesh, swarm, a_p, A_p, t_p, n, repeats))
    for M in (A_p, A_s, D):
        M.destroy()
    return res


def rebind_case(
    comm, mesh, swarm: Swarm, a_p, A_p, t_assembly: float, n: int, repeats: int
) -> dict:
    """Time relocation, weight rebinding and reassembly after moving every particle.

    Collective.

    Args:
        comm: Communicator of the mesh.
        mesh: The mesh of ``swarm``.
        swarm: The Gauss swarm of the particle form.
        a_p: The particle form.
        A_p: Its preallocated matrix.
        t_assembly: The time of one particle assembly before the move, for the ratios.
        n: Cells per side (sets the displacement scale h = 1/n).
        repeats: Assemblies after the move; the minimum time is reported.

    Returns:
        The relocate, rebind and weight times, their ratios to ``t_assembly`` and the
        assembly times after the move.
    """
    h = 1.0 / n
    out = {}
    for trial in range(2):  # first trial warms up, the second is reported
        U = seeding.hashed_uniform(11, swarm.ids, 2, trial)
        swarm.x = np.clip(swarm.x + 0.05 * h * (2 * U - 1), 1e-12, 1 - 1e-12)
        comm.barrier()
        t0 = time.perf_counter()
        swarm.relocate()  # marks the quadrature state stale, nothing else
        t_reloc = time.perf_counter() - t0
        comm.barrier()
        t0 = time.perf_counter()
        a_p._cpp_object  # refresh: weights + tables at all particles
        t_rebind = time.perf_counter() - t0
        # the weights part of it, on their own
        swarm._attached.pop("weight_cache", None)
        t0 = time.perf_counter()
        qweights.reference_weights(swarm)
        t_weights = time.perf_counter() - t0
        a_p.rebind()  # to the recomputed weights (untimed)
        t_first_after = assemble_into(A_p, a_p)
        t_assemble_after = min(
            [t_first_after] + [assemble_into(A_p, a_p) for _ in range(repeats - 1)]
        )
        out = {
            "relocate_s": tmax(comm, t_reloc),
            "rebind_s": tmax(comm, t_rebind),
            "rebind_weights_s": tmax(comm, t_weights),
            "assembly_after_move_s": tmax(comm, t_assemble_after),
            "first_assembly_after_move_s": tmax(comm, t_first_after),
        }
    out["rebind_time_ratio"] = out["rebind_s"] / t_assembly
    out["relocate_time_ratio"] = out["relocate_s"] / t_assembly
    return out


# --------------------------------------------------------------- error table
class Poisson:
    """P1 Poisson problem on the unit square with a Gauss reference solution."""

    def __init__(self, mesh):
        """Set up the problem on ``mesh`` and solve the reference. Collective."""
        self.mesh = mesh
        self.V = fem.functionspace(mesh, ("Lagrange", 1))
        x = ufl.SpatialCoordinate(mesh)
        self.f = ufl.exp(x[0]) * ufl.sin(3 * x[1])
        mesh.topology.create_connectivity(1, 2)
        facets = dolfinx.mesh.exterior_facet_indices(mesh.topology)
        dofs = fem.locate_dofs_topological(self.V, 1, facets)
        self.bc = fem.dirichletbc(0.0, dofs, self.V)
        self.ref = self.solve(ufl.dx(metadata={"quadrature_degree": 8}), fem.form)
        self.ref_norm = self.energy(self.ref)

    def solve(self, dx, compile_form):
        """Solve the problem with the measure ``dx`` and forms compiled by ``compile_form``.

        Collective.
        """
        u, v = ufl.TrialFunction(self.V), ufl.TestFunction(self.V)
        a = compile_form(ufl.inner(ufl.grad(u), ufl.grad(v)) * dx)
        L = compile_form(self.f * v * dx)
        A = dolfinx.fem.petsc.assemble_matrix(a, bcs=[self.bc])
        A.assemble()
        b = dolfinx.fem.petsc.assemble_vector(L)
        dolfinx.fem.petsc.apply_lifting(b, [a], bcs=[[self.bc]])
        b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        dolfinx.fem.petsc.set_bc(b, [self.bc])
        ksp = PETSc.KSP().create(self.mesh.comm)
        ksp.setOperators(A)
        ksp.setType("preonly")
        ksp.getPC().setType("lu")
        ksp.getPC().setFactorSolverType("mumps")
        uh = fem.Function(self.V)
        ksp.solve(b, uh.x.petsc_vec)
        uh.x.scatter_forward()
        for o in (ksp, A, b):
            o.destroy()
        return uh

    def energy(self, w) -> float:
        """The energy norm of ``w``. Collective."""
        e = fem.form(ufl.inner(ufl.grad(w), ufl.grad(w)) * ufl.dx)
        return math.sqrt(self.mesh.comm.allreduce(fem.assemble_scalar(e), op=MPI.SUM))

    def error(self, uh) -> float:
        """The energy-norm error of ``uh`` relative to the reference. Collective."""
        d = fem.Function(self.V)
        d.x.array[:] = uh.x.array - self.ref.x.array
        return self.energy(d) / self.ref_norm


def error_table(comm, n: int, seed: int = 3) -> list[dict]:
    """Integral and Poisson energy errors per layout, particles per cell and scheme.

    Collective.

    Args:
        comm: Communicator of the n x n unit square mesh.
        n: Cells per side.
        seed: Seed of the random layouts.

    Returns:
        One row per (layout, particles per cell, weight scheme).
    """
    mesh = dolfinx.mesh.create_unit_square(comm, n, n)
    poisson = Poisson(mesh)
    x = ufl.SpatialCoordinate(mesh)
    f = ufl.exp(x[0]) * ufl.sin(3 * x[1])
    rows = []
    for layout in ("random", "regular"):
        done: dict[int, list[dict]] = {}
        for req in PER_CELL:
            actual = req if layout == "random" else nearest_square(req)
            if actual in done:  # same regular swarm as for an earlier request
                rows += [dict(r, requested_per_cell=req) for r in done[actual]]
                continue
            swarm = Swarm.fill(mesh, actual, layout=layout, seed=seed)
            M = mpic_fenicsx.form(f * swarm.dx)
            these = []
            for scheme in SCHEMES:
                if scheme.startswith("moment:"):
                    k = int(scheme.split(":")[1])
                    if actual < (k + 1) * (k + 2) // 2:
                        continue  # fewer particles than moments: set_weights refuses it
                swarm.set_weights(scheme)  # its listener already rebinds the form: time afresh
                swarm._attached.pop("weight_cache", None)
                comm.barrier()
                t0 = time.perf_counter()
                qweights.reference_weights(swarm)
                t_w = time.perf_counter() - t0
                fem.assemble_scalar(M)  # rebinds to the new weights
                best = np.inf
                for _ in range(3):
                    t0 = time.perf_counter()
                    val = fem.assemble_scalar(M)
                    best = min(best, time.perf_counter() - t0)
                total = comm.allreduce(val, op=MPI.SUM)
                report = qweights.weight_report(swarm)
                uh = poisson.solve(swarm.dx, mpic_fenicsx.form)
                r = {
                    "layout": layout,
                    "requested_per_cell": req,
                    "per_cell": actual,
                    "scheme": scheme,
                    "integral_rel_err": abs(total - EXACT_INTEGRAL) / abs(EXACT_INTEGRAL),
                    "poisson_energy_rel_err": poisson.error(uh),
                    "fallback_cells": report["fallbacks"],
                    "weights_s": tmax(comm, t_w),
                    "assemble_s": tmax(comm, best),
                }
                r["time_s"] = r["weights_s"] + r["assemble_s"]
                these.append(r)
            done[actual] = these
            rows += these
    return rows


# ---------------------------------------------------------------------- main
def main(argv=None) -> dict:
    """Run the benchmark, print its tables and the JSON result on rank 0. Collective."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--quick",
        action="store_true",
        help="64x64 / 6^3 / 16x16 meshes instead of 256x256 / 16^3 / 32x32",
    )
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    comm = MPI.COMM_WORLD
    n2, n3, ne = (64, 6, 16) if args.quick else (256, 16, 32)
    cases = [
        assembly_case(comm, "triangle", n2, args.repeats),
        assembly_case(comm, "tetrahedron", n3, args.repeats),
    ]
    table = error_table(comm, ne)
    c2, c3 = cases
    res = {
        "gauss_oracle_max_rel_err": max(c["oracle_max_rel_err"] for c in cases),
        "assembly_time_ratio_2d": c2["ratio"],
        "assembly_time_ratio_3d": c3["ratio"],
        "rebind_time_ratio": c2["rebind_time_ratio"],
        "relocate_time_ratio": c2["relocate_time_ratio"],
        "assembly_2d": {k: c2[k] for k in ("n", "cells", "dofs", "particle_s", "standard_s")},
        "assembly_3d": {k: c3[k] for k in ("n", "cells", "dofs", "particle_s", "standard_s")},
        "rebind_s": c2["rebind_s"],
        "rebind_weights_s": c2["rebind_weights_s"],
        "relocate_s": c2["relocate_s"],
        "error_mesh": f"{ne}x{ne} triangles",
        "error_table": [
            {
                k: r[k]
                for k in (
                    "layout",
                    "requested_per_cell",
                    "per_cell",
                    "scheme",
                    "integral_rel_err",
                    "poisson_energy_rel_err",
                    "fallback_cells",
                    "weights_s",
                    "assemble_s",
                )
            }
            for r in table
        ],
        "ranks": comm.size,
        "quick": args.quick,
        "versions": versions(),
    }
    if comm.rank == 0:
        print(
            f"assembly benchmark on {comm.size} rank(s); P2 vector elasticity, 2nd-degree Gauss "
            "points (particle: Swarm.gauss(mesh, 2) + swarm.dx; standard: "
            f"dx(quadrature_degree=2)); min of {args.repeats} interleaved repeats"
        )
        hdr = (
            f"{'mesh':>14} {'cells':>8} {'dofs':>9} {'pts/cell':>8} {'particle s':>11} "
            f"{'standard s':>11} {'ratio':>6} {'oracle':>9} {'compile p/s s':>14}"
        )
        print(hdr)
        print("-" * len(hdr))
        for c in cases:
            name = f"{c['cell'][:3]} {c['n']}^{2 if c['cell'] == 'triangle' else 3}"
            print(
                f"{name:>14} {c['cells']:>8} {c['dofs']:>9} {c['points_per_cell']:>8} "
                f"{c['particle_s']:>11.4f} {c['standard_s']:>11.4f} {c['ratio']:>6.2f} "
                f"{c['oracle_max_rel_err']:>9.1e} "
                f"{c['form_particle_s']:>6.2f}/{c['form_standard_s']:<6.2f}"
            )
        print(
            f"\nafter moving all {c2['particles']} particles (2D): relocate {c2['relocate_s']:.4f} "
            f"s ({c2['relocate_time_ratio']:.2f} assemblies), rebind {c2['rebind_s']:.4f} s "
            f"({c2['rebind_time_ratio']:.2f} assemblies; weights {c2['rebind_weights_s']:.4f} s of "
            f"it), assembly after the move {c2['assembly_after_move_s']:.4f} s (min; first "
            f"{c2['first_assembly_after_move_s']:.4f} s)"
        )
        print(
            f"\nintegration error on {ne}x{ne} triangles: ∫ exp(x) sin(3y) dx (rel. err.) and P1 "
            "Poisson energy-norm error vs degree-8 Gauss FEM; regular layout at the nearest "
            "perfect square"
        )
        hdr = (
            f"{'layout':>7} {'req':>4} {'ppc':>4} {'scheme':>9} {'integral err':>13} "
            f"{'poisson err':>12} {'fallback':>9} {'weights s':>10} {'assemble s':>11}"
        )
        print(hdr)
        print("-" * len(hdr))
        for r in table:
            print(
                f"{r['layout']:>7} {r['requested_per_cell']:>4} {r['per_cell']:>4} "
                f"{r['scheme']:>9} {r['integral_rel_err']:>13.2e} "
                f"{r['poisson_energy_rel_err']:>12.2e} {r['fallback_cells']:>9} "
                f"{r['weights_s']:>10.4f} {r['assemble_s']:>11.5f}"
            )
        print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
