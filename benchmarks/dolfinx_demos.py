"""DOLFINx's Poisson, elasticity and Stokes demos (v0.11), ported to particle quadrature.

Usage: ``[mpiexec -n P] python benchmarks/dolfinx_demos.py [--quick]``

Each demo is run twice in one process: as DOLFINx writes it (``ufl.dx``, compiled by
``dolfinx.fem.form``), and with ``swarm.dx`` of ``Swarm.gauss(mesh, form=[a, L])``
(the degree DOLFINx uses for the forms' ``dx`` integrals, compiled by
``mpic_fenicsx.form``). Reported: the degree, the largest difference of the assembled
matrices and vectors (relative to their largest entry), of the solutions (Poisson,
elasticity; MUMPS) and the assembly time ratio particles / DOLFINx (matrix and vector,
minimum of 3 repeats after a warm-up, max over ranks).

Closed-box Stokes with material particles (``Swarm.fill(mesh, 12 or 30)``): the residual
``|B^T 1|`` of the constant pressure, ``∫ div v dx`` over the velocity test functions
with zero boundary values (relative to ``|B^T p|`` for ``p = x``), when the divergence is
integrated at the particles with ``volume``, ``moment:1`` or ``moment:2`` weights and
with the Gauss rule (``StokesSolver``'s ``divergence_quadrature="gauss"``): the constant
pressure is a null vector of the closed box only when this is round-off.

Sizes: the demos' own (Poisson 32 x 16 triangles, elasticity 16^3 tetrahedra, Stokes
32 x 32 triangles); ``--quick`` halves every mesh. Prints a table, then as the last line
(rank 0) one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import ufl
from dolfinx import fem, mesh

import mpic_fenicsx
from mpic_fenicsx import Swarm
from mpic_fenicsx.quadrature.degree import cell_quadrature_degree

comm = MPI.COMM_WORLD
LU = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}


def _max(x: float) -> float:
    return comm.allreduce(float(x), op=MPI.MAX)


def poisson(n: int):
    """demo_poisson: -div grad u = f on [0, 2] x [0, 1], u = 0 at x = 0, 2, du/dn = g."""
    msh = mesh.create_rectangle(
        comm, [np.array([0.0, 0.0]), np.array([2.0, 1.0])], [2 * n, n], mesh.CellType.triangle
    )
    V = fem.functionspace(msh, ("Lagrange", 1))
    facets = mesh.locate_entities_boundary(
        msh, 1, lambda x: np.isclose(x[0], 0.0) | np.isclose(x[0], 2.0)
    )
    bc = fem.dirichletbc(0.0, fem.locate_dofs_topological(V, 1, facets), V)
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    x = ufl.SpatialCoordinate(msh)
    f = 10 * ufl.exp(-((x[0] - 0.5) ** 2 + (x[1] - 0.5) ** 2) / 0.02)
    g = ufl.sin(5 * x[0])

    def forms(dx):
        return ufl.inner(ufl.grad(u), ufl.grad(v)) * dx, ufl.inner(f, v) * dx + ufl.inner(
            g, v
        ) * ufl.ds

    return msh, forms, [bc]


def elasticity(n: int):
    """demo_elasticity: a box [0, 2] x [0, 1]^2 clamped at x = 0 and y = 1, spun.

    The load is the body force rho w^2 r.
    """
    msh = mesh.create_box(
        comm,
        [np.array([0.0, 0.0, 0.0]), np.array([2.0, 1.0, 1.0])],
        [n, n, n],
        mesh.CellType.tetrahedron,
    )
    V = fem.functionspace(msh, ("Lagrange", 1, (3,)))
    E, nu, omega, rho = 1.0e9, 0.3, 300.0, 10.0
    mu, lmbda = E / (2.0 * (1.0 + nu)), E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    x = ufl.SpatialCoordinate(msh)
    f = ufl.as_vector((rho * omega**2 * x[0], rho * omega**2 * x[1], 0.0))
    facets = mesh.locate_entities_boundary(
        msh, 2, lambda y: np.isclose(y[0], 0.0) | np.isclose(y[1], 1.0)
    )
    bc = fem.dirichletbc(np.zeros(3), fem.locate_dofs_topological(V, 2, facets), V)
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)

    def sigma(w):
        return 2.0 * mu * ufl.sym(ufl.grad(w)) + lmbda * ufl.tr(
            ufl.sym(ufl.grad(w))
        ) * ufl.Identity(3)

    def forms(dx):
        return ufl.inner(sigma(u), ufl.grad(v)) * dx, ufl.inner(f, v) * dx

    return msh, forms, [bc]


def stokes_spaces(n: int):
    """The unit square mesh of n x n triangles and the P2 velocity, P1 pressure spaces."""
    msh = mesh.create_rectangle(
        comm,
        [np.array([0.0, 0.0]), np.array([1.0, 1.0])],
        [n, n],
        mesh.CellType.triangle,
        diagonal=mesh.DiagonalType.right_left,
    )
    V = fem.functionspace(msh, ("Lagrange", 2, (2,)))
    Q = fem.functionspace(msh, ("Lagrange", 1))
    return msh, V, Q


def stokes(n: int):
    """demo_stokes: the lid-driven cavity, Taylor-Hood P2-P1, block forms."""
    msh, V, Q = stokes_spaces(n)
    walls = mesh.locate_entities_boundary(
        msh, 1, lambda x: np.isclose(x[0], 0.0) | np.isclose(x[0], 1.0) | np.isclose(x[1], 0.0)
    )
    lid = mesh.locate_entities_boundary(msh, 1, lambda x: np.isclose(x[1], 1.0))
    noslip = fem.dirichletbc(np.zeros(2), fem.locate_dofs_topological(V, 1, walls), V)
    lid_u = fem.Function(V)
    lid_u.interpolate(lambda x: np.stack((np.ones(x.shape[1]), np.zeros(x.shape[1]))))
    bc_lid = fem.dirichletbc(lid_u, fem.locate_dofs_topological(V, 1, lid))
    u, p = ufl.TrialFunction(V), ufl.TrialFunction(Q)
    v, q = ufl.TestFunction(V), ufl.TestFunction(Q)
    f = fem.Constant(msh, (PETSc.ScalarType(0), PETSc.ScalarType(0)))

    def forms(dx):
        a = [
            [ufl.inner(ufl.grad(u), ufl.grad(v)) * dx, ufl.inner(p, ufl.div(v)) * dx],
            [ufl.inner(ufl.div(u), q) * dx, None],
        ]
        L = [ufl.inner(f, v) * dx, ufl.inner(fem.Constant(msh, PETSc.ScalarType(0)), q) * dx]
        return a, L

    return msh, forms, [noslip, bc_lid]


def _assemble(a, L, bcs):
    A = dolfinx.fem.petsc.assemble_matrix(a, bcs=bcs, kind="mpi" if isinstance(a, list) else None)
    A.assemble()
    b = (
        dolfinx.fem.petsc.assemble_vector(L, kind="mpi")
        if isinstance(L, list)
        else dolfinx.fem.petsc.assemble_vector(L)
    )
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    return A, b


def _timed_assembly(a, L, bcs, repeats: int = 3) -> float:
    best = np.inf
    for _ in range(repeats + 1):  # the first is a warm-up
        comm.barrier()
        t0 = time.perf_counter()
        A, b = _assemble(a, L, bcs)
        dt = _max(time.perf_counter() - t0)
        A.destroy()
        b.destroy()
        best = min(best, dt)
    return best


def compare(name: str, case, n: int, solve: bool) -> dict:
    """Assemble (and, with ``solve``, solve) a demo with DOLFINx and with particles.

    Collective.

    Args:
        name: Demo name, used in the report and the PETSc options prefix.
        case: Function of the mesh size returning (mesh, forms, bcs); ``forms(dx)``
            gives the UFL forms over the measure ``dx``.
        n: Mesh size.
        solve: Also solve both problems and compare the solutions.

    Returns:
        Sizes, the quadrature degree, the relative differences of the matrices and
        vectors (and solutions), and the particle/DOLFINx assembly time ratio.
    """
    msh, forms, bcs = case(n)
    a_ufl, L_ufl = forms(ufl.dx)
    flat = [f for row in a_ufl for f in row] if isinstance(a_ufl, list) else [a_ufl]
    flat += L_ufl if isinstance(L_ufl, list) else [L_ufl]
    degree = cell_quadrature_degree(flat)
    swarm = Swarm.gauss(msh, form=flat)
    a_d, L_d = fem.form(a_ufl), fem.form(L_ufl)
    a_p, L_p = forms(swarm.dx)
    a_p, L_p = mpic_fenicsx.form(a_p), mpic_fenicsx.form(L_p)
    Ad, bd = _assemble(a_d, L_d, bcs)
    Ap, bp = _assemble(a_p, L_p, bcs)
    scale_A, scale_b = (
        Ad.norm(PETSc.NormType.INFINITY),
        max(bd.norm(PETSc.NormType.INFINITY), 1e-300),
    )
    Ap.axpy(-1.0, Ad)
    bp.axpy(-1.0, bd)
    out = {
        "demo": name,
        "cells": int(msh.topology.index_map(msh.topology.dim).size_global),
        "degree": int(degree),
        "particles_per_cell": int(
            swarm.num_global // msh.topology.index_map(msh.topology.dim).size_global
        ),
        "matrix_diff": float(Ap.norm(PETSc.NormType.INFINITY) / scale_A),
        "vector_diff": float(bp.norm(PETSc.NormType.INFINITY) / scale_b),
    }
    if solve:
        sols = []
        for a, L, cls in (
            (a_ufl, L_ufl, dolfinx.fem.petsc.LinearProblem),
            (*forms(swarm.dx), mpic_fenicsx.LinearProblem),
        ):
            pb = cls(
                a, L, bcs=bcs, petsc_options=LU, petsc_options_prefix=f"demo_{name}_{len(sols)}_"
            )
            sols.append(pb.solve().x.array.copy())
        scale = _max(np.abs(sols[0]).max())
        out["solution_diff"] = _max(np.abs(sols[1] - sols[0]).max()) / scale
    t_d = _timed_assembly(a_d, L_d, bcs)
    t_p = _timed_assembly(a_p, L_p, bcs)
    out["time_ratio"] = t_p / t_d
    return out


def stokes_nullspace(n: int) -> list[dict]:
    """|B^T 1| / |B^T x| at the particles for several weights, and by Gauss."""
    msh, V, _Q = stokes_spaces(n)
    msh.topology.create_connectivity(1, 2)
    blocks = fem.locate_dofs_topological(V, 1, mesh.exterior_facet_indices(msh.topology))
    bdofs = np.concatenate([2 * blocks, 2 * blocks + 1])  # unrolled (bs = 2)
    v = ufl.TestFunction(V)
    x = ufl.SpatialCoordinate(msh)
    rows = []

    def residual(dx):
        r1 = dolfinx.fem.petsc.assemble_vector(mpic_fenicsx.form(ufl.div(v) * dx))
        rx = dolfinx.fem.petsc.assemble_vector(mpic_fenicsx.form(x[0] * ufl.div(v) * dx))
        out = []
        for r in (r1, rx):
            r.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
            arr = r.array.copy()
            own = np.setdiff1d(np.arange(len(arr)), bdofs[bdofs < len(arr)])
            out.append(_max(np.abs(arr[own]).max() if len(own) else 0.0))
        return out[0] / out[1]

    rows.append(
        {
            "weights": "Gauss (divergence_quadrature='gauss')",
            "fallbacks": 0,
            "residual": residual(ufl.dx(domain=msh, degree=2)),
        }
    )
    for per_cell in (12, 30):
        swarm = Swarm.fill(msh, per_cell, seed=3)
        for scheme in ("volume", "moment:1", "moment:2"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                swarm.set_weights(scheme)
            rows.append(
                {
                    "weights": f"{per_cell} particles, {scheme}",
                    "fallbacks": swarm.weight_report()["fallbacks"],
                    "residual": residual(swarm.dx),
                }
            )
    return rows


def main() -> None:
    """Compare every demo, print the table and the JSON on rank 0. Collective."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="half-size meshes")
    args = p.parse_args()
    s = 2 if args.quick else 1
    res = [
        compare("poisson", poisson, 16 // s, solve=True),
        compare("elasticity", elasticity, 16 // s, solve=True),
        compare("stokes", stokes, 32 // s, solve=False),
    ]
    null = stokes_nullspace(32 // s)
    if comm.rank == 0:
        print(f"ranks: {comm.size}, DOLFINx {dolfinx.__version__}")
        print(
            f"{'demo':<11} {'cells':>6} {'degree':>6} {'pts/cell':>8} {'|dA|/|A|':>9} "
            f"{'|db|/|b|':>9} {'|du|/|u|':>9} {'t_p/t_D':>7}"
        )
        for r in res:
            print(
                f"{r['demo']:<11} {r['cells']:>6} {r['degree']:>6} {r['particles_per_cell']:>8} "
                f"{r['matrix_diff']:>9.1e} {r['vector_diff']:>9.1e} "
                f"{r.get('solution_diff', float('nan')):>9.1e} {r['time_ratio']:>7.2f}"
            )
        print("closed-box Stokes, random particles per triangle: |B^T 1| / |B^T x|")
        for r in null:
            print(f"  {r['weights']:<40} fallbacks {r['fallbacks']:>5}   {r['residual']:.1e}")
        print(
            json.dumps(
                {"ranks": comm.size, "quick": args.quick, "demos": res, "stokes_nullspace": null}
            )
        )


if __name__ == "__main__":
    main()
