"""Stokes benchmark: Krylov iterations vs viscosity contrast and mesh size, Maxwell
limits, Picard vs Newton, bytes per particle.

Usage: ``[mpiexec -n P] python benchmarks/stokes.py [--quick]``

1. *Contrast*: a unit box of P2-P1 triangles (16 random particles per cell, moment:1
   weights) (free slip on the sides and the
   bottom, a stress-free top, so no pressure null space) with a dense disc of radius 0.2
   (particle-carried: its boundary cuts cells) of viscosity ``eta_inc`` in a matrix of
   viscosity 1, ``eta_inc`` = 1, 1e2, 1e4, 1e6, 1e8; the default fieldsplit solver
   (FGMRES, Schur upper, A11 = M_p[1/eta_K] with the cell-mean viscosity, GMRES +
   GAMG to 1e-3 on the velocity block, rtol 1e-9).
   A solve that fails raises with PETSc's reason; the benchmark records the reason.
2. *Mesh*: the same at contrast 1 (and 1e4) on n, 2n, 4n cells per side.
3. *Maxwell*: simple shear (rate 1, periodic in x) of one Maxwell material for three
   steps dt = dt_e with ``mu dt_e / eta`` = 1e-8 (elastic limit: ``tau_xy = mu t``) and
   1e8 (viscous limit: ``tau_xy = eta``), through :class:`TimeLoop`.
4. *Picard vs Newton*: the first step of the shear-band demo (``--size tiny``): Picard
   iterations (solution change < 1e-2 and < 1e-6) and Newton (SNES, MUMPS) iterations on
   the same state.
5. *Bytes per particle*: all per-particle arrays (x, X, cell, id, fields) of a viscous
   scene and of the viscoelastic-plastic shear-band scene, divided by the count.

Prints a table, then as the last line (rank 0) one JSON object.

Findings (1 rank, ``--quick``): see ``docs/theory_stokes.md`` ("Solver") for the
table. The previous default (Schur preconditioned by ``M_p[1/eta]`` at the particles,
one GAMG V-cycle on the velocity, classical Gram-Schmidt FGMRES) needed 98 iterations
at contrast 1 and did not converge from 1e4 on, even with exact sub-solves. Three
causes, each measured with exact sub-solves on n = 16: classical Gram-Schmidt loses
orthogonality (FGMRES stalls at 1e-5; modified Gram-Schmidt converges), the particle
``1/eta`` weight leaves a dozen eigenvalues of ``M_p^{-1} S`` of order 1/contrast at
cut cells (the cell-mean weight: 25 to 68 iterations from contrast 1 to 1e6), and a
single V-cycle is not robust to the jump (an inner GMRES to 1e-3 is).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
import time
import warnings
from pathlib import Path

from mpi4py import MPI

import dolfinx
import numpy as np
import ufl

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials.composite import Material, Rheology
from mpic_fenicsx.solvers.bcs import free_slip, periodic_x, simple_shear
from mpic_fenicsx.solvers.stokes import StokesSolver
from mpic_fenicsx.solvers.timestepping import TimeLoop

comm = MPI.COMM_WORLD
PER_CELL = 16  # random particles per triangle: moment:1 weights fit in every cell (no fallback)


def say(*a):
    if comm.rank == 0:
        print(*a, flush=True)


def swarm_bytes(s: Swarm) -> int:
    arrays = [s.x, s.X, s.cells, s.ids] + list(s.fields.values())
    return int(comm.allreduce(sum(a.nbytes for a in arrays), op=MPI.SUM))


# ------------------------------------------------------------------ 1, 2
def inclusion(n: int, contrast: float, petsc_options: dict | None = None, elements: str = "P2-P1") -> dict:
    mesh = dolfinx.mesh.create_rectangle(comm, [[0, 0], [1, 1]], [n, n], dolfinx.mesh.CellType.triangle)
    sw = Swarm.fill(mesh, PER_CELL, seed=1)
    sw.set_weights("moment:1")
    rh = Rheology([Material("matrix", eta=1.0, rho=0.0), Material("inclusion", eta=contrast, rho=1.0)])
    sw.add_field("material", dtype=np.int32)
    inside = np.linalg.norm(sw.x - np.array([0.5, 0.6]), axis=1) < 0.2
    sw.fields["material"][:] = inside.astype(np.int32)
    rh.allocate(sw)
    st = StokesSolver(sw, [free_slip(["left", "right", "bottom"])], elements=elements, solver="fieldsplit",
                      petsc_options=petsc_options)
    comm.barrier()
    t0 = time.perf_counter()
    try:
        info = st.solve()
        ok, reason = True, info["reason"]
        its = info["ksp_iterations"]
    except RuntimeError as e:
        ok, reason = False, str(e)
        its = int(st.ksp.getIterationNumber()) if st.ksp is not None else -1
    dt = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    vmax = float(comm.allreduce(float(np.abs(st.u.x.array).max()) if st.u.x.array.size else 0.0, op=MPI.MAX))
    return {"n": n, "contrast": contrast, "iterations": its, "converged": ok, "reason": reason, "time_s": dt,
            "dofs": int(st.constraint.layout.n_global), "u_max": vmax}


# ---------------------------------------------------------------------- 3
def maxwell(ratio: float, steps: int = 3) -> dict:
    # keep eta_ve = eta / (1 + 1/ratio) of order 1 (MUMPS' null-pivot test trips on 1e-8)
    dt_e = 1e-3
    if ratio >= 1:
        eta = 1.0
        mu = ratio * eta / dt_e
    else:
        mu = 1.0 / dt_e
        eta = mu * dt_e / ratio
    mesh = dolfinx.mesh.create_rectangle(comm, [[0, 0], [2, 1]], [8, 4], dolfinx.mesh.CellType.triangle)
    sw = Swarm.fill(mesh, PER_CELL, seed=1)
    sw.set_weights("moment:1")
    rh = Rheology([Material("maxwell", eta=eta, mu=mu)])
    sw.add_field("material", dtype=np.int32)
    rh.allocate(sw)
    st = StokesSolver(sw, [simple_shear(0.5), periodic_x()], solver="direct")
    # linear (no yield): 2 Picard iterations suffice; the pressure is round-off here, so
    # the relative solution change of p never drops below a tight tolerance
    loop = TimeLoop(st, rh, dt_max=dt_e, dt_e=dt_e, progress=False, picard_rtol=1e-8, picard_max_it=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        loop.run(steps=steps)
    D, W, p = loop.particle_state()
    # stress of the last step, re-evaluated from the stored history before that step is
    # not available any more; tau_hat after the last advance equals the last stress (phi = 1)
    txy = sw.fields["tau_hat"][:, 0, 1]
    t = loop.t
    viscous = eta * 1.0  # tau_xy = 2 eta D_xy, D_xy = 1/2
    elastic = mu * t  # tau_xy = mu * gamma, gamma = t
    # exact Maxwell response to constant shear (for reference): eta (1 - exp(-mu t / eta))
    exact = eta * (1.0 - math.exp(-mu * t / eta))
    lim = elastic if ratio < 1 else viscous
    got = float(comm.allreduce(float(np.mean(txy)) * len(txy), op=MPI.SUM) / comm.allreduce(len(txy), op=MPI.SUM))
    spread = float(comm.allreduce(float(np.ptp(txy)) if len(txy) else 0.0, op=MPI.MAX))
    return {"mu_dt_e_over_eta": ratio, "steps": steps, "t": t, "tau_xy": got, "limit": lim,
            "rel_err_vs_limit": abs(got - lim) / abs(lim), "exact_maxwell": exact, "spread": spread,
            "limit_kind": "elastic mu*t" if ratio < 1 else "viscous eta"}


# ---------------------------------------------------------------------- 4
def _demo():
    path = Path(__file__).resolve().parents[1] / "demos" / "shear_bands.py"
    spec = importlib.util.spec_from_file_location("demo_shear_bands", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["demo_shear_bands"] = mod
    spec.loader.exec_module(mod)
    return mod


def shear_scene():
    demo = _demo()
    args = demo.parse(["--size", "tiny"])
    cfg = demo.SIZES["tiny"]
    mesh = demo.make_mesh(comm, cfg)
    sw, rh, _ = demo.build_scene(mesh, args, cfg, demo.LX / cfg["nx"])
    return demo, cfg, sw, rh


def picard_vs_newton() -> dict:
    demo, cfg, sw, rh = shear_scene()
    dt = dt_e = cfg["dt_max"]
    bcs = [simple_shear(demo.LY / 2), periodic_x()]
    out = {}
    counts = {}
    for tol in (1e-2, 1e-6):
        st = StokesSolver(sw, bcs, solver="direct")
        loop = TimeLoop(st, rh, dt_max=dt, dt_e=dt_e, picard_rtol=tol, picard_max_it=200, progress=False)
        rh.allocate(sw)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            info = loop.solve(dt)
        counts[tol] = (info["picard_iterations"], info["picard_converged"], info["residual_history"][-1])
        ures = st.u.x.array.copy()
    out["picard_iterations_1e-2"] = counts[1e-2][0]
    out["picard_iterations_1e-6"] = counts[1e-6][0]
    out["picard_converged_1e-6"] = bool(counts[1e-6][1])
    out["picard_final_change"] = float(counts[1e-6][2])
    # Newton from the first Picard iterate (u of a linear solve with eta_ve)
    st = StokesSolver(sw, bcs, solver="direct")
    rh.allocate(sw)
    fields = sw.fields
    D = ufl.sym(ufl.grad(st.u))
    rh.update(fields, sw.evaluate(D), None, sw.evaluate(st.p).reshape(-1), dt, dt_e)
    st.solve_linear()
    coeffs = {"material": sw.ufl_field("material"), "tau_hat": sw.ufl_field("tau_hat"),
              "plastic_strain": sw.ufl_field("plastic_strain"), "p": st.p}
    try:
        info = st.solve_newton(stress=lambda Du: rh.ufl_stress(Du, coeffs, dt_e=dt_e), rtol=1e-8, max_it=50)
        out["newton_iterations"] = info["newton_iterations"]
        out["newton_reason"] = info["reason"]
        out["newton_converged"] = True
    except RuntimeError as e:
        out["newton_iterations"] = int(st.last_info.get("newton_iterations", -1))
        out["newton_reason"] = str(e)
        out["newton_converged"] = False
    out["newton_residual_history"] = st.last_info.get("residual_history", [])
    un = st.u.x.array
    den = comm.allreduce(float(np.abs(ures).max()), op=MPI.MAX)
    out["newton_vs_picard_u_change"] = float(comm.allreduce(float(np.abs(un - ures).max()), op=MPI.MAX) / den)
    return out


# ---------------------------------------------------------------------- 5
def bytes_per_particle() -> dict:
    mesh = dolfinx.mesh.create_rectangle(comm, [[0, 0], [1, 1]], [8, 8], dolfinx.mesh.CellType.triangle)
    sw = Swarm.fill(mesh, PER_CELL, seed=1)
    Rheology([Material("fluid", eta=1.0)]).allocate(sw)
    visc = swarm_bytes(sw) / sw.num_global
    visc_fields = comm.allreduce(sum(a.nbytes for a in sw.fields.values()), op=MPI.SUM) / sw.num_global
    _, _, sw2, _ = shear_scene()
    vep = swarm_bytes(sw2) / sw2.num_global
    vep_fields = comm.allreduce(sum(a.nbytes for a in sw2.fields.values()), op=MPI.SUM) / sw2.num_global
    return {"viscous": visc, "viscous_fields": visc_fields, "vep": vep, "vep_fields": vep_fields,
            "vep_field_names": sorted(sw2.fields)}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description="Stokes solver benchmark")
    p.add_argument("--quick", action="store_true", help="n = 8 base mesh instead of 16")
    p.add_argument("--schur-fact", default=None, help="override pc_fieldsplit_schur_fact_type")
    args = p.parse_args(argv)
    n0 = 8 if args.quick else 16
    opts = {"ksp_max_it": 300}
    if args.schur_fact:
        opts["pc_fieldsplit_schur_fact_type"] = args.schur_fact

    say(f"== 1. Krylov iterations vs viscosity contrast (n = {2 * n0}, P2-P1, {comm.size} ranks)")
    say(f"{'contrast':>10} {'its':>5} {'time [s]':>9} {'reason':>20} {'max|u|':>10}")
    by_contrast = {}
    rows_c = []
    for c in (1.0, 1e2, 1e4, 1e6, 1e8):
        r = inclusion(2 * n0, c, opts)
        rows_c.append(r)
        by_contrast[f"{c:.0e}"] = r["iterations"] if r["converged"] else None
        say(f"{c:10.0e} {r['iterations']:5d} {r['time_s']:9.3f} {r['reason'][:20]:>20} {r['u_max']:10.3e}")

    say("== 2. Krylov iterations vs mesh size (contrast 1 and 1e4)")
    say(f"{'n':>5} {'contrast':>9} {'dofs':>8} {'its':>5} {'time [s]':>9} {'reason':>20}")
    by_h, by_h_1e4 = {}, {}
    rows_h = []
    for k, n in (("h", n0), ("h/2", 2 * n0), ("h/4", 4 * n0)):
        for c, store in ((1.0, by_h), (1e4, by_h_1e4)):
            r = inclusion(n, c, opts)
            if c == 1.0:
                rows_h.append(r)
            store[k] = r["iterations"] if r["converged"] else None
            say(f"{n:5d} {c:9.0e} {r['dofs']:8d} {r['iterations']:5d} {r['time_s']:9.3f} {r['reason'][:20]:>20}")

    say("== 3. Maxwell limits (simple shear, rate 1, 3 steps dt = dt_e)")
    mx = [maxwell(1e-8), maxwell(1e8)]
    for r in mx:
        say(f"mu dt_e/eta = {r['mu_dt_e_over_eta']:.0e}: tau_xy = {r['tau_xy']:.6e}, {r['limit_kind']} = "
            f"{r['limit']:.6e}, rel. err {r['rel_err_vs_limit']:.2e}, spread {r['spread']:.1e}")

    say("== 4. Picard vs Newton (first step of the shear-band tiny case)")
    pn = picard_vs_newton()
    say(f"Picard: {pn['picard_iterations_1e-2']} its to 1e-2, {pn['picard_iterations_1e-6']} to 1e-6 "
        f"(converged {pn['picard_converged_1e-6']}); Newton: {pn['newton_iterations']} its ({pn['newton_reason'][:60]})")

    say("== 5. Bytes per particle")
    bp = bytes_per_particle()
    say(f"viscous: {bp['viscous']:.1f} B ({bp['viscous_fields']:.0f} in fields); visco-elasto-plastic: "
        f"{bp['vep']:.1f} B ({bp['vep_fields']:.0f} in fields {bp['vep_field_names']})")

    def growth(a, b):
        return None if a is None or b is None or a == 0 else b / a

    res = {
        "iters_by_contrast": by_contrast,
        "iters_by_h": by_h,
        "iters_by_h_contrast_1e4": by_h_1e4,
        "iteration_growth_1_to_1e6": growth(by_contrast["1e+00"], by_contrast["1e+06"]),
        "iteration_growth_h_to_h4": growth(by_h["h"], by_h["h/4"]),
        "contrast_1e8": {"converged": rows_c[-1]["converged"], "reason": rows_c[-1]["reason"][:200]},
        "time_by_contrast_s": {f"{r['contrast']:.0e}": r["time_s"] for r in rows_c},
        "time_by_h_s": {k: r["time_s"] for k, r in zip(by_h, rows_h)},
        "maxwell": {f"{r['mu_dt_e_over_eta']:.0e}": {k: r[k] for k in ("tau_xy", "limit", "rel_err_vs_limit")} for r in mx},
        "picard_vs_newton": {k: v for k, v in pn.items() if k != "newton_residual_history"},
        "bytes_per_particle_viscous": bp["viscous"],
        "bytes_per_particle_vep": bp["vep"],
        "bytes_per_particle_fields": {"viscous": bp["viscous_fields"], "vep": bp["vep_fields"]},
        "ranks": comm.size,
        "quick": args.quick,
    }
    if comm.rank == 0:
        print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
