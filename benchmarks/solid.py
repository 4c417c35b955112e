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
  quadrature degree (4: 6 points per triangle, particles at the same points), mesh and
  MUMPS LU (PETSc SNES, no line search), in the same process after a warm-up solve of
  each; the median of ``--rounds`` rounds that alternate the two (the load of a
  shared machine hits both alike); ``newton_iteration_cpu_time_ratio_vs_fem`` is the
  same with process CPU time.  Both count the linear solves (SNES iterations; the
  increments of SolidSolver: both take 9 at 12 x 12, 0.5 and 1.0 of p = 0.12 E), and
  both evaluate the residual once more per increment than they solve.

  What each side's time includes (``ms_per_newton_iteration_by_phase``):

  - SolidSolver: ``material`` - grad(du) at the particles, the compiled J2 update
    (return mapping, in-plane tangent, F, J, sigma, c/J) and the stress and tangent
    fields; ``residual`` - internal and external force assembly, reactions, BCs;
    ``tangent`` - the stiffness (material, geometric and load stiffness); ``solve`` -
    MUMPS factorisation and solve; ``rest`` - state save, commit (particle state,
    mesh motion of the updated Lagrangian), lifting of the predictor, convergence
    tests.
  - plain DOLFINx: ``residual`` and ``tangent`` - the SNES callbacks (assembly of the
    UFL residual and Jacobian, whose Hencky energy is inlined in the kernels, lifting
    and BCs); ``solve_and_rest`` - MUMPS factorisation and solve, SNES bookkeeping.

Usage: ``python benchmarks/solid.py [--quick] [--case all|plate|cylinder] [--rounds N]``
(also under mpiexec; ``--case cylinder`` runs only the thick cylinder keys).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

from mpi4py import MPI

import numpy as np
from loader import load_demo, load_module

_TESTS = Path(__file__).resolve().parents[1] / "tests" / "solid"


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


class _Phases:
    """Wall and CPU seconds accumulated per phase of a Newton solve."""

    def __init__(self):
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}

    def wrap(self, key: str, fn):
        """``fn`` timed into phase ``key``."""

        def timed(*args, **kwargs):
            w, c = time.perf_counter(), time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.wall[key] = self.wall.get(key, 0.0) + time.perf_counter() - w
                self.cpu[key] = self.cpu.get(key, 0.0) + time.process_time() - c

        return timed

    def result(self, wall: float, cpu: float, iterations: int, rest: str) -> dict:
        """Totals, and the phases with the remainder named ``rest``."""
        self.wall[rest] = wall - sum(self.wall.values())
        self.cpu[rest] = cpu - sum(self.cpu.values())
        return {
            "wall": wall,
            "cpu": cpu,
            "iterations": iterations,
            "wall_phases": self.wall,
            "cpu_phases": self.cpu,
        }


def _plain_tl_cylinder(comm, cyl, nr, nt, p, times, q=4) -> dict:
    """Plain DOLFINx TL Hencky + follower pressure, SNES Newton.

    Returns:
        Seconds (wall, CPU) of the solves, Newton iterations, and the phases: the SNES
        residual callback (assembly of the residual form, lifting, BCs), the Jacobian
        callback (assembly of the Jacobian form) and the rest (MUMPS factorisation and
        solve, SNES bookkeeping).
    """
    import dolfinx.fem.petsc
    import ufl
    from dolfinx import fem

    psi = load_module("solid_fem_equivalence", _TESTS / "test_fem_equivalence.py")._hencky_psi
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
    snes = prob.solver
    ph = _Phases()
    _, (fn, args, kargs) = snes.getFunction()
    snes.setFunction(ph.wrap("residual", fn), prob.b, args=args, kargs=kargs)
    _, _, (jn, jargs, jkargs) = snes.getJacobian()
    snes.setJacobian(ph.wrap("tangent", jn), prob.A, prob.P_mat, args=jargs, kargs=jkargs)
    its = 0
    w, c = time.perf_counter(), time.process_time()
    for t in times:
        pc.value = p * t
        prob.solve()
        if snes.getConvergedReason() <= 0:
            raise RuntimeError(f"plain TL Newton failed at t = {t}")
        its += snes.getIterationNumber()
    return ph.result(time.perf_counter() - w, time.process_time() - c, its, "solve_and_rest")


def _mpic_cylinder(comm, cyl, nr, nt, p, times) -> dict:
    """SolidSolver on the Gauss swarm, as :func:`_plain_tl_cylinder` returns it.

    The phases: the material update (particle gradients of du, return mapping, stress
    and tangent fields), the residual and the tangent assembly, the linear solve (MUMPS
    factorisation and solve) and the rest (state save and commit with the mesh motion,
    lifting of the predictor, convergence tests).
    """
    s = _cylinder_solver(comm, cyl, nr, nt, p)
    ph = _Phases()
    s._update_material = ph.wrap("material", s._update_material)
    s._assemble_residual = ph.wrap("residual", s._assemble_residual)
    s.assemble_tangent = ph.wrap("tangent", s.assemble_tangent)
    s.solve_linear = ph.wrap("solve", s.solve_linear)
    w, c = time.perf_counter(), time.process_time()
    s.solve(times)
    wall, cpu = time.perf_counter() - w, time.process_time() - c
    its = sum(rec.iterations for rec in s.history)
    return ph.result(wall, cpu, its, "rest")


def _per_iteration(runs: list[dict]) -> dict:
    """Milliseconds per Newton iteration of each phase over ``runs``, wall and CPU."""
    its = sum(r["iterations"] for r in runs)
    out = {}
    for clock in ("wall", "cpu"):
        keys = runs[0][f"{clock}_phases"]
        out[clock] = {k: 1e3 * sum(r[f"{clock}_phases"][k] for r in runs) / its for k in keys}
        out[clock]["total"] = 1e3 * sum(r[clock] for r in runs) / its
    return out


def cylinder(comm, quick: bool, rounds: int = 5) -> dict:
    """Lame error, follower Newton rate and time per Newton iteration vs plain DOLFINx."""
    from mpic_fenicsx.solvers.solid import newton_rates

    cyl = load_module("solid_cylinder", _TESTS / "cylinder.py")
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

    # time per Newton iteration: a warm-up solve of each (JIT, caches), then rounds of
    # both, alternated so that the load of a shared machine hits both alike
    _plain_tl_cylinder(comm, cyl, *n_f, 0.12, times)
    _mpic_cylinder(comm, cyl, *n_f, 0.12, times)
    fem_runs, mpic_runs = [], []
    for _ in range(rounds):
        fem_runs.append(_plain_tl_cylinder(comm, cyl, *n_f, 0.12, times))
        mpic_runs.append(_mpic_cylinder(comm, cyl, *n_f, 0.12, times))

    def ratio(clock: str) -> list[float]:
        # per round; the slowest rank sets the pace of a collective solve
        out = []
        for f, m in zip(fem_runs, mpic_runs, strict=True):
            tf = comm.allreduce(f[clock], op=MPI.MAX) / f["iterations"]
            tm = comm.allreduce(m[clock], op=MPI.MAX) / m["iterations"]
            out.append(tm / tf)
        return out

    wall_ratios, cpu_ratios = ratio("wall"), ratio("cpu")
    split = {"mpic": _per_iteration(mpic_runs), "plain_dolfinx": _per_iteration(fem_runs)}
    return {
        "lame_rel_err": lame,
        "lame_mesh": list(n_lame),
        "follower_newton_rate": follower_rate,
        "follower_rates": rates,
        "follower_mesh": list(n_f),
        "seconds_per_newton_iteration": {
            "mpic": split["mpic"]["wall"]["total"] * 1e-3,
            "plain_dolfinx": split["plain_dolfinx"]["wall"]["total"] * 1e-3,
        },
        "ms_per_newton_iteration_by_phase": split,
        "newton_iterations": {
            "mpic": mpic_runs[0]["iterations"],
            "plain_dolfinx": fem_runs[0]["iterations"],
        },
        "timing_rounds": rounds,
        "newton_iteration_time_ratio_vs_fem": float(np.median(wall_ratios)),
        "newton_iteration_time_ratios_per_round": wall_ratios,
        "newton_iteration_cpu_time_ratio_vs_fem": float(np.median(cpu_ratios)),
        "newton_iteration_cpu_time_ratios_per_round": cpu_ratios,
    }


def _plate(comm, args) -> dict:
    """Plate with a hole: particle counts and weight schemes against Gauss FEM."""
    demo = load_demo("plate_with_hole")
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
    return {
        "newton_rate": float(np.median(rates)),
        "ppc_table": rows,
        "fem_reference": ref,
        "time_per_increment_ratio_vs_fem": ratio,
        "plate_parameters": p,
    }


def _print_plate(res: dict, stretch: float) -> None:
    p, ref, rows = res["plate_parameters"], res["fem_reference"], res["ppc_table"]
    print(
        f"plate with hole, {p['nr']}x{p['nt']} (x4 P2 triangles), {p['steps']} increments, "
        f"stretch {stretch}"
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


def _print_cylinder(c: dict) -> None:
    print(
        f"thick cylinder: Lame rel. error {c['lame_rel_err']:.2e} "
        f"({c['lame_mesh'][0]}x{c['lame_mesh'][1]}), follower Newton rate "
        f"{c['follower_newton_rate']:.2f}"
    )
    split = c["ms_per_newton_iteration_by_phase"]
    print(
        f"ms per Newton iteration ({c['follower_mesh'][0]}x{c['follower_mesh'][1]}, "
        f"{c['timing_rounds']} rounds; wall / CPU):"
    )
    for side in ("mpic", "plain_dolfinx"):
        w, cpu = split[side]["wall"], split[side]["cpu"]
        parts = ", ".join(f"{k} {w[k]:.2f}/{cpu[k]:.2f}" for k in w)
        print(f"  {side:>13}: {parts}")
    print(
        f"time per Newton iteration, SolidSolver / plain DOLFINx: wall "
        f"{c['newton_iteration_time_ratio_vs_fem']:.2f}, CPU "
        f"{c['newton_iteration_cpu_time_ratio_vs_fem']:.2f} (medians of "
        f"{', '.join(f'{r:.2f}' for r in c['newton_iteration_time_ratios_per_round'])} / "
        f"{', '.join(f'{r:.2f}' for r in c['newton_iteration_cpu_time_ratios_per_round'])})"
    )


def main(argv=None) -> dict:
    """Run the plate and cylinder cases, print the tables and the JSON. Collective."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument(
        "--quick", action="store_true", help="coarse mesh, few increments, three particle counts"
    )
    ap.add_argument("--stretch", type=float, default=0.02)
    ap.add_argument("--case", choices=("all", "plate", "cylinder"), default="all")
    ap.add_argument(
        "--rounds", type=int, default=5, help="alternating timing rounds of the cylinder"
    )
    args = ap.parse_args(argv)
    if args.rounds < 1:
        raise ValueError(f"--rounds must be >= 1, got {args.rounds}")
    comm = MPI.COMM_WORLD
    result: dict = {}
    if args.case in ("all", "cylinder"):
        cyl = cylinder(comm, args.quick, rounds=args.rounds)
        result.update(
            {
                "lame_rel_err": cyl["lame_rel_err"],
                "follower_newton_rate": cyl["follower_newton_rate"],
                "newton_iteration_time_ratio_vs_fem": cyl["newton_iteration_time_ratio_vs_fem"],
                "newton_iteration_cpu_time_ratio_vs_fem": cyl[
                    "newton_iteration_cpu_time_ratio_vs_fem"
                ],
                "cylinder": cyl,
            }
        )
    plate = _plate(comm, args) if args.case in ("all", "plate") else None
    if plate is not None:
        result.update({k: v for k, v in plate.items() if k != "plate_parameters"})
    result["parameters"] = {
        **(plate["plate_parameters"] if plate is not None else {}),
        "stretch": args.stretch,
        "quick": args.quick,
        "case": args.case,
        "ranks": comm.size,
    }
    if comm.rank == 0:
        if plate is not None:
            _print_plate(plate, args.stretch)
        if "cylinder" in result:
            _print_cylinder(result["cylinder"])
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
