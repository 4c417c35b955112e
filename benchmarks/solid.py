"""Benchmark: elastoplastic plate with a hole, material particles vs Gauss-point FEM.

The plate is in plane strain with Swift J2 hardening to large plastic strain; a second
case is the thick cylinder under pressure.

For particles per cell (1, 3, 6, 12, 24) and weight schemes: Newton iterations per
increment, time per increment, final reaction force and its difference to the
Gauss-FEM result (``Swarm.gauss`` + "follow" mode, run in the same process), the
measured Newton rate.  Prints a table; the last stdout line is one JSON object
``{"newton_rate", "ppc_table", "fem_reference", "time_per_increment_ratio_vs_fem",
"lame_rel_err", "follower_newton_rate", "newton_iteration_time_ratio_vs_fem", "cylinder"}``.

Thick cylinder (quarter annulus a = 1, b = 2, P2 with curved edges, Gauss points of
degree 4, plane strain, E = 1, nu = 0.3):

* ``lame_rel_err``: max nodal displacement error against Lame's solution relative to
  the max displacement, follower pressure p = 1e-6 E, finite kinematics;
* ``follower_newton_rate``: median of the last observed Newton order of the increments
  of p = 0.12 E in two increments (inner radius +30 %);
* ``newton_iteration_time_ratio_vs_fem``: wall time per Newton iteration of
  SolidSolver (``Swarm.gauss``, follower pressure, elastic J2) over that of a plain
  DOLFINx total-Lagrangian Hencky form with the same follower pressure, the same
  quadrature degree, mesh and MUMPS LU (PETSc SNES, no line search), in the same process
  after a warm-up solve of each.

Usage: ``python benchmarks/solid.py [--quick]`` (also under mpiexec).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
from pathlib import Path

from mpi4py import MPI

import numpy as np

_DEMO = Path(__file__).resolve().parents[1] / "demos" / "plate_with_hole.py"
_TESTS = Path(__file__).resolve().parents[1] / "tests" / "solid"


def _demo():
    spec = importlib.util.spec_from_file_location("plate_with_hole_demo", _DEMO)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _cylinder_solver(comm, cyl, nr, nt, p, q=4):
    from mpic_fenicsx import Swarm
    from mpic_fenicsx.materials.j2 import J2Material, J2Phase
    from mpic_fenicsx.solvers.solid import DisplacementBC, Pressure, SolidSolver

    msh, tags = cyl.quarter_annulus(comm, 1.0, 2.0, nr, nt)
    bcs = [
        DisplacementBC(lambda x: np.isclose(x[0], 0), None, components=[0], name="left"),
        DisplacementBC(lambda x: np.isclose(x[1], 0), None, components=[1], name="bottom"),
    ]
    return SolidSolver(
        Swarm.gauss(msh, q),
        J2Material(J2Phase(1.0, 0.3, 1e12)),
        degree=2,
        bcs=bcs,
        loads=[Pressure(p, where=(tags, cyl.INNER))],
        rtol=1e-12,
    )


def _plain_tl_cylinder(comm, cyl, nr, nt, p, times, q=4):
    """Plain DOLFINx TL Hencky + follower pressure, SNES Newton; (seconds, iterations)."""
    import time as _time

    import dolfinx.fem.petsc
    import ufl
    from dolfinx import fem

    psi = _load("solid_fem_equivalence", _TESTS / "test_fem_equivalence.py")._hencky_psi
    msh, tags = cyl.quarter_annulus(comm, 1.0, 2.0, nr, nt)
    V = fem.functionspace(msh, ("Lagrange", 2, (2,)))
    u, v = fem.Function(V), ufl.TestFunction(V)
    E, nu = 1.0, 0.3
    F = ufl.variable(ufl.Identity(2) + ufl.grad(u))
    P = ufl.diff(psi(F, E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))), F)
    pc = fem.Constant(msh, 0.0)
    ds = ufl.Measure("ds", domain=msh, subdomain_data=tags)
    R = ufl.inner(P, ufl.grad(v)) * ufl.dx(metadata={"quadrature_degree": q}) + pc * ufl.det(
        F
    ) * ufl.dot(ufl.dot(ufl.inv(F).T, ufl.FacetNormal(msh)), v) * ds(cyl.INNER)
    left = fem.locate_dofs_topological(V.sub(0), 1, tags.find(cyl.LEFT))
    bottom = fem.locate_dofs_topological(V.sub(1), 1, tags.find(cyl.BOTTOM))
    bcs = [fem.dirichletbc(0.0, left, V.sub(0)), fem.dirichletbc(0.0, bottom, V.sub(1))]
    opts = {
        "snes_type": "newtonls",
        "snes_linesearch_type": "none",
        "snes_rtol": 1e-12,
        "snes_atol": 1e-14,
        "snes_stol": 0.0,
        "snes_max_it": 30,
        "ksp_type": "preonly",
        "pc_type": "lu",
        "pc_factor_mat_solver_type": "mumps",
    }
    prob = dolfinx.fem.petsc.NonlinearProblem(
        R, u, bcs=bcs, petsc_options_prefix="bench_tl_", petsc_options=opts
    )
    its = 0
    tic = _time.perf_counter()
    for t in times:
        pc.value = p * t
        prob.solve()
        if prob.solver.getConvergedReason() <= 0:
            raise RuntimeError(f"plain TL Newton failed at t = {t}")
        its += prob.solver.getIterationNumber()
    return _time.perf_counter() - tic, its


def cylinder(comm, quick: bool) -> dict:
    """Lame error, follower Newton rate and time per Newton iteration vs plain DOLFINx."""
    import time as _time

    from mpic_fenicsx.solvers.solid import newton_rates

    cyl = _load("solid_cylinder", _TESTS / "cylinder.py")
    n_lame = (12, 12) if quick else (24, 24)
    p = 1e-6
    s = _cylinder_solver(comm, cyl, *n_lame, p)
    x0 = s.V.tabulate_dof_coordinates()[:, :2].copy()
    s.step(1.0)
    r = np.hypot(x0[:, 0], x0[:, 1])
    ur = cyl.lame_radial_displacement(r, 1.0, 2.0, p, 1.0, 0.3)
    uex = np.stack([ur * x0[:, 0] / r, ur * x0[:, 1] / r], axis=1)
    err = comm.allreduce(
        float(np.abs(s.u.x.array.reshape(-1, 2) - uex).max(initial=0.0)), op=MPI.MAX
    )
    lame = err / comm.allreduce(float(np.abs(uex).max(initial=0.0)), op=MPI.MAX)

    n_f = (6, 6) if quick else (12, 12)
    times = [0.5, 1.0]
    s = _cylinder_solver(comm, cyl, *n_f, 0.12)
    s.solve(times)
    rates = [newton_rates(rec.residuals, 1e-12) for rec in s.history]
    follower_rate = float(np.median([q[-1] for q in rates if q]))

    # time per Newton iteration: warm-up (JIT), then timed runs of both
    _plain_tl_cylinder(comm, cyl, *n_f, 0.12, times)
    t_fem, it_fem = _plain_tl_cylinder(comm, cyl, *n_f, 0.12, times)
    s = _cylinder_solver(comm, cyl, *n_f, 0.12)
    tic = _time.perf_counter()
    s.solve(times)
    t_mpic = _time.perf_counter() - tic
    it_mpic = sum(rec.iterations for rec in s.history)
    per_mpic, per_fem = t_mpic / it_mpic, t_fem / it_fem
    return {
        "lame_rel_err": lame,
        "lame_mesh": list(n_lame),
        "follower_newton_rate": follower_rate,
        "follower_rates": rates,
        "follower_mesh": list(n_f),
        "seconds_per_newton_iteration": {"mpic": per_mpic, "plain_dolfinx": per_fem},
        "newton_iterations": {"mpic": it_mpic, "plain_dolfinx": it_fem},
        "newton_iteration_time_ratio_vs_fem": per_mpic / per_fem,
    }


def main(argv=None) -> dict:
    """Run the plate and cylinder cases, print the tables and the JSON. Collective."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument(
        "--quick", action="store_true", help="coarse mesh, few increments, three particle counts"
    )
    ap.add_argument("--stretch", type=float, default=0.02)
    args = ap.parse_args(argv)
    comm = MPI.COMM_WORLD
    demo = _demo()
    if args.quick:
        p = {"nr": 3, "nt": 4, "steps": 4}
        ppcs, schemes = (3, 6, 12), ("volume", "moment:1")
    else:
        p = {"nr": 6, "nt": 8, "steps": 10}
        ppcs, schemes = (1, 3, 6, 12, 24), ("volume", "voronoi", "moment:1", "moment:2")

    fem = demo.run("fem", {**p, "per_cell": 0}, args.stretch, comm=comm)
    ref = {
        "reaction": fem["force"][-1],
        "iterations_per_increment": float(np.mean(fem["iterations"])),
        "seconds_per_increment": fem["seconds_per_increment"],
        "cutbacks": fem["cutbacks"],
        "newton_rate": fem["newton_rate"],
        "particles": fem["particles"],
        "max_eps_p": fem["max_eps_p"],
    }
    rows = []
    for ppc in ppcs:
        for scheme in schemes:
            if scheme == "moment:2" and ppc < 6:
                continue
            row = {"ppc": ppc, "scheme": scheme}
            try:
                r = demo.run(
                    "pic", {**p, "per_cell": ppc}, args.stretch, weights=scheme, seed=1, comm=comm
                )
            except (
                RuntimeError,
                ValueError,
            ) as e:  # e.g. singular stiffness with too few particles
                row.update({"status": "failed", "error": str(e)[:160]})
                rows.append(row)
                continue
            row.update(
                {
                    "status": "ok",
                    "reaction": r["force"][-1],
                    "reaction_rel_diff_vs_fem": abs(r["force"][-1] - ref["reaction"])
                    / abs(ref["reaction"]),
                    "iterations_per_increment": float(np.mean(r["iterations"])),
                    "seconds_per_increment": r["seconds_per_increment"],
                    "cutbacks": r["cutbacks"],
                    "newton_rate": r["newton_rate"],
                    "max_eps_p": r["max_eps_p"],
                }
            )
            rows.append(row)
    ok = [r for r in rows if r["status"] == "ok"]
    rates = [r["newton_rate"] for r in ok if math.isfinite(r["newton_rate"])] + [ref["newton_rate"]]
    ratio = {
        f"{r['ppc']}/{r['scheme']}": r["seconds_per_increment"] / ref["seconds_per_increment"]
        for r in ok
    }
    cyl = cylinder(comm, args.quick)
    result = {
        "lame_rel_err": cyl["lame_rel_err"],
        "follower_newton_rate": cyl["follower_newton_rate"],
        "newton_iteration_time_ratio_vs_fem": cyl["newton_iteration_time_ratio_vs_fem"],
        "cylinder": cyl,
        "newton_rate": float(np.median(rates)),
        "ppc_table": rows,
        "fem_reference": ref,
        "time_per_increment_ratio_vs_fem": ratio,
        "parameters": {**p, "stretch": args.stretch, "quick": args.quick, "ranks": comm.size},
    }
    if comm.rank == 0:
        print(
            f"plate with hole, {p['nr']}x{p['nt']} (x4 P2 triangles), {p['steps']} increments, "
            f"stretch {args.stretch}"
        )
        print(
            f"FEM (Gauss, {ref['particles']} points): reaction {ref['reaction']:.4f}, "
            f"{ref['iterations_per_increment']:.2f} it/incr, {ref['seconds_per_increment']:.3f} "
            f"s/incr, cut-backs {ref['cutbacks']}, rate {ref['newton_rate']:.2f}"
        )
        print(
            f"{'ppc':>4} {'scheme':>9} {'reaction':>10} {'rel diff':>9} {'it/incr':>8} "
            f"{'s/incr':>8} {'cuts':>5} {'rate':>5}"
        )
        for r in rows:
            if r["status"] != "ok":
                print(f"{r['ppc']:>4} {r['scheme']:>9}  failed: {r['error'][:60]}")
                continue
            print(
                f"{r['ppc']:>4} {r['scheme']:>9} {r['reaction']:>10.4f} "
                f"{r['reaction_rel_diff_vs_fem']:>9.2e} {r['iterations_per_increment']:>8.2f} "
                f"{r['seconds_per_increment']:>8.3f} {r['cutbacks']:>5d} {r['newton_rate']:>5.2f}"
            )
        c = cyl
        print(
            f"thick cylinder: Lame rel. error {c['lame_rel_err']:.2e} "
            f"({c['lame_mesh'][0]}x{c['lame_mesh'][1]}), follower Newton rate "
            f"{c['follower_newton_rate']:.2f}, s/Newton iteration "
            f"{c['seconds_per_newton_iteration']['mpic']:.4f} (SolidSolver) vs "
            f"{c['seconds_per_newton_iteration']['plain_dolfinx']:.4f} (plain DOLFINx TL), ratio "
            f"{c['newton_iteration_time_ratio_vs_fem']:.2f}"
        )
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
