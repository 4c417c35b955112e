"""Stokes benchmark: iterations, analytic errors, Maxwell limits, nonlinear solvers, memory.

The parts: Krylov iterations vs viscosity contrast and mesh size on the multi-sinker
problem, the circular-inclusion analytic solution, Maxwell limits, Picard vs Newton,
bytes per particle.

Usage: ``[mpiexec -n P] python benchmarks/stokes.py [--quick]``

1. *Multi-sinker* (:func:`stokes_cases.multi_sinker`; May et al. 2015, Rudi et al.
   2017): 1, 8 and 28 particle-carried discs of radius 0.05 (``--quick``: 8) of
   viscosity ``contrast`` and density 1 in the unit square, no slip on all walls, on
   n x n (n = 16; quick 8) right-diagonal squares, 16 random particles per triangle,
   ``moment:1``; contrasts 1, 1e2, ..., 1e10 (quick 1, 1e4, 1e8); the fieldsplit solver
   on P2-P1 with ``schur="cell_mean"`` (its default) and ``"wbfbt"`` (up to 1e4), and
   on P2-P0 with ``schur="al"`` (its default: augmented Lagrangian, Cholesky velocity
   solve), on P2-P1 with ``schur="al"`` (lumped pressure mass; ``al_p2p1``) and the AL
   with CG + GAMG on the velocity (up to 1e4), FGMRES to 1e-8. A
   solve that fails (no convergence, a capped inner solve, a true residual above the
   tolerance) is recorded as failed, never as a number.
2. *Mesh*: the 8-sinker case at contrast 1 and 1e4 (quick: 1e2) on n, 2n, 4n cells
   per side (both ALs also at contrast 1e8, the P2-P0 one also at 8n), and MUMPS on the
   same systems at 1e4 (quick 1e2; ``time_vs_mumps``).
2c. *3D multi-sinker*: 8 spheres of radius 0.1, P2-P0 tetrahedra on 8^3 and 16^3
   (quick 4^3, 8^3), the AL at contrasts 1, 1e4, 1e8 and MUMPS at 1e4.
2d. *w-BFBT and smoothness* (``wbfbt_smoothness``): 8 sinkers of radius 0.1 with a
   sharp edge and with a logistic edge of width 0.02, ``cell_mean`` and ``wbfbt`` with
   exact sub-solves, 32 and 64 cells per side (quick 16), contrasts 1 to 1e6 (quick 1,
   1e4).
2b. *Circular inclusion* (:func:`stokes_cases.inclusion_solution`, Schmid &
   Podladchikov 2003): P2-P1 on [-1, 1]^2 with the analytic velocity on the boundary,
   inclusion/matrix viscosity 1e3, 1e6, 1e10 (quick 1e3), 32, 64, 128 cells per side
   (quick 16, 32), viscosity at Gauss points or at 16 random particles (``moment:2``);
   relative L2 errors of u and p and their rates (key ``solcx_l2_rates``: this
   inclusion stands in for SolCx).
3. *Maxwell*: simple shear (rate 1, periodic in x) of one Maxwell material for three
   steps dt = dt_e with ``mu dt_e / eta`` = 1e-8 (elastic limit: ``tau_xy = mu t``) and
   1e8 (viscous limit: ``tau_xy = eta``), through :class:`TimeLoop`.
4. *Picard vs Newton*: the first step of the shear-band demo (``--size tiny``).
5. *Bytes per particle*: all per-particle arrays of a viscous scene and of the
   viscoelastic-plastic shear-band scene, divided by the count.
6. *Spiegelman brick* (:func:`spiegelman.method_table`): Picard, Newton,
   Picard-then-Newton and the SPD variant at the three background viscosities, 64 x 16
   squares (quick 32 x 8); ``spiegelman_newton_max_its`` (floor 30) and the table under
   ``spiegelman``.

Prints a table, then as the last line (rank 0) one JSON object. Keys of the solver
sections: ``iters_table`` (configuration -> sinkers -> contrast -> iterations or null),
``iters_by_h`` (configuration -> contrast -> n), ``iteration_growth_1_to_1e8`` and
``..._1_to_1e10`` (8 sinkers), ``iteration_growth_h_to_h4`` (8 sinkers, contrast 1e4,
quick 1e2; ``..._contrast_1`` at 1): these four of the P2-P0 default (the AL, named by
``floor_configuration``), each P2-P0 and P2-P1 solver's under ``floors_by_pair``;
``capped_inner_solves`` (over all fieldsplit solves; ``..._by_config``), ``failed_solves``,
``time_vs_mumps``, ``iters_by_h_3d``, ``time_vs_mumps_3d``, ``solcx_l2_rates``.
Findings: ``docs/theory_stokes.md`` ("Solver").
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import warnings
from pathlib import Path

from mpi4py import MPI

import dolfinx
import numpy as np
import ufl
from loader import load_demo

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials.composite import Material, Rheology
from mpic_fenicsx.solvers.bcs import periodic_x, simple_shear
from mpic_fenicsx.solvers.stokes import StokesSolver
from mpic_fenicsx.solvers.timestepping import TimeLoop

sys.path.insert(0, str(Path(__file__).resolve().parent))
import spiegelman
import stokes_cases as cases

comm = MPI.COMM_WORLD
PER_CELL = 16  # random particles per triangle: moment:1 weights fit in every cell (no fallback)
AL_GAMG_GAMMA = 10.0  # the augmented Lagrangian with a GAMG velocity solve needs a small penalty
R3D = 0.1  # sphere radius of the 3D multi-sinker (0.05 would be smaller than a cell of 8^3)


def say(*a):
    """Print on rank 0 only, flushed."""
    if comm.rank == 0:
        print(*a, flush=True)


def swarm_bytes(s: Swarm) -> int:
    """Bytes of the particle arrays (x, X, cells, ids, fields) over all ranks. Collective."""
    arrays = [s.x, s.X, s.cells, s.ids, *s.fields.values()]
    return int(comm.allreduce(sum(a.nbytes for a in arrays), op=MPI.SUM))


# ---------------------------------------------------------------------- 3
def maxwell(ratio: float, steps: int = 3) -> dict:
    """Maxwell simple shear at ``mu dt_e / eta = ratio`` against its viscous/elastic limit.

    Collective.

    Args:
        ratio: ``mu dt_e / eta``; below 1 the limit is elastic, above it viscous.
        steps: Time steps of ``dt = dt_e`` at shear rate 1.

    Returns:
        The particle shear stress, the limit and exact Maxwell stresses and their errors.
    """
    # keep eta_ve = eta / (1 + 1/ratio) of order 1 (MUMPS' null-pivot test trips on 1e-8)
    dt_e = 1e-3
    if ratio >= 1:
        eta = 1.0
        mu = ratio * eta / dt_e
    else:
        mu = 1.0 / dt_e
        eta = mu * dt_e / ratio
    mesh = dolfinx.mesh.create_rectangle(
        comm, [[0, 0], [2, 1]], [8, 4], dolfinx.mesh.CellType.triangle
    )
    sw = Swarm.fill(mesh, PER_CELL, seed=1)
    sw.set_weights("moment:1")
    rh = Rheology([Material("maxwell", eta=eta, mu=mu)])
    sw.add_field("material", dtype=np.int32)
    rh.allocate(sw)
    st = StokesSolver(sw, [simple_shear(0.5), periodic_x()], solver="direct")
    # linear (no yield): 2 Picard iterations suffice; the pressure is round-off here, so
    # the relative solution change of p never drops below a tight tolerance
    loop = TimeLoop(
        st, rh, dt_max=dt_e, dt_e=dt_e, progress=False, picard_rtol=1e-8, picard_max_it=2
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        loop.run(steps=steps)
    # stress of the last step, re-evaluated from the stored history before that step is
    # not available any more; tau_hat after the last advance equals the last stress (phi = 1)
    txy = sw.fields["tau_hat"][:, 0, 1]
    t = loop.t
    viscous = eta * 1.0  # tau_xy = 2 eta D_xy, D_xy = 1/2
    elastic = mu * t  # tau_xy = mu * gamma, gamma = t
    # exact Maxwell response to constant shear (for reference): eta (1 - exp(-mu t / eta))
    exact = eta * (1.0 - math.exp(-mu * t / eta))
    lim = elastic if ratio < 1 else viscous
    got = float(
        comm.allreduce(float(np.mean(txy)) * len(txy), op=MPI.SUM)
        / comm.allreduce(len(txy), op=MPI.SUM)
    )
    spread = float(comm.allreduce(float(np.ptp(txy)) if len(txy) else 0.0, op=MPI.MAX))
    return {
        "mu_dt_e_over_eta": ratio,
        "steps": steps,
        "t": t,
        "tau_xy": got,
        "limit": lim,
        "rel_err_vs_limit": abs(got - lim) / abs(lim),
        "exact_maxwell": exact,
        "spread": spread,
        "limit_kind": "elastic mu*t" if ratio < 1 else "viscous eta",
    }


# ---------------------------------------------------------------------- 4
def shear_scene():
    """The tiny shear-band scene of ``demos/shear_bands.py``. Collective.

    Returns:
        The demo module, its size configuration, the swarm and the rheology.
    """
    demo = load_demo("shear_bands")
    args = demo.parse(["--size", "tiny"])
    cfg = demo.SIZES["tiny"]
    mesh = demo.make_mesh(comm, cfg)
    sw, rh, _ = demo.build_scene(mesh, args, cfg, demo.LX / cfg["nx"])
    return demo, cfg, sw, rh


def picard_vs_newton() -> dict:
    """Picard iterations at two tolerances against Newton on the shear-band scene.

    Collective.

    Returns:
        Picard iteration counts and convergence, Newton iterations, reason and residual
        history, and the relative change of u between the Newton and Picard solutions.
    """
    demo, cfg, sw, rh = shear_scene()
    dt = dt_e = cfg["dt_max"]
    bcs = [simple_shear(demo.LY / 2), periodic_x()]
    out = {}
    counts = {}
    for tol in (1e-2, 1e-6):
        st = StokesSolver(sw, bcs, solver="direct")
        loop = TimeLoop(
            st, rh, dt_max=dt, dt_e=dt_e, picard_rtol=tol, picard_max_it=200, progress=False
        )
        rh.allocate(sw)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            info = loop.solve(dt)
        counts[tol] = (
            info["picard_iterations"],
            info["picard_converged"],
            info["residual_history"][-1],
        )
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
    coeffs = {
        "material": sw.ufl_field("material"),
        "tau_hat": sw.ufl_field("tau_hat"),
        "plastic_strain": sw.ufl_field("plastic_strain"),
        "p": st.p,
    }
    try:
        info = st.solve_newton(
            stress=lambda Du: rh.ufl_stress(Du, coeffs, dt_e=dt_e), rtol=1e-8, max_it=50
        )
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
    out["newton_vs_picard_u_change"] = float(
        comm.allreduce(float(np.abs(un - ures).max()), op=MPI.MAX) / den
    )
    return out


# ---------------------------------------------------------------------- 5
def bytes_per_particle() -> dict:
    """Bytes per particle of a viscous swarm and of a visco-elasto-plastic one. Collective."""
    mesh = dolfinx.mesh.create_rectangle(
        comm, [[0, 0], [1, 1]], [8, 8], dolfinx.mesh.CellType.triangle
    )
    sw = Swarm.fill(mesh, PER_CELL, seed=1)
    Rheology([Material("fluid", eta=1.0)]).allocate(sw)
    visc = swarm_bytes(sw) / sw.num_global
    visc_fields = (
        comm.allreduce(sum(a.nbytes for a in sw.fields.values()), op=MPI.SUM) / sw.num_global
    )
    _, _, sw2, _ = shear_scene()
    vep = swarm_bytes(sw2) / sw2.num_global
    vep_fields = (
        comm.allreduce(sum(a.nbytes for a in sw2.fields.values()), op=MPI.SUM) / sw2.num_global
    )
    return {
        "viscous": visc,
        "viscous_fields": visc_fields,
        "vep": vep,
        "vep_fields": vep_fields,
        "vep_field_names": sorted(sw2.fields),
    }


SMOOTH_WIDTH = 0.02
EXACT_SUBSOLVES = {
    "fieldsplit_u_ksp_type": "preonly",
    "fieldsplit_u_pc_type": "lu",
    "fieldsplit_u_pc_factor_mat_solver_type": "mumps",
}
EXACT_LSC = {
    "fieldsplit_p_lsc_ksp_type": "preonly",
    "fieldsplit_p_lsc_pc_type": "lu",
    "fieldsplit_p_lsc_pc_factor_mat_solver_type": "mumps",
}


def wbfbt_smoothness(quick: bool) -> dict:
    """FGMRES iterations of ``cell_mean`` and ``wbfbt``, sharp and smooth sinkers.

    Returns edge width -> schur -> n -> contrast -> iterations (None: failed).
    Collective. With exact sub-solves only the Schur approximation is measured.
    """
    ns = (16,) if quick else (32, 64)
    cs = (1.0, 1e4) if quick else (1.0, 1e2, 1e4, 1e6)
    out: dict = {}
    say(f"{'edge':>6} {'schur':>10} {'n':>4} " + " ".join(f"{c:>7.0e}" for c in cs))
    for width in (0.0, SMOOTH_WIDTH):
        for schur in ("cell_mean", "wbfbt"):
            for n in ns:
                opts = {"ksp_max_it": 500, **EXACT_SUBSOLVES}
                if schur == "wbfbt":
                    opts.update(EXACT_LSC)
                row = {}
                for c in cs:
                    r = cases.multi_sinker(
                        n, 8, c, schur=schur, radius=0.1, width=width, petsc_options=opts
                    )
                    row[f"{c:.0e}"] = r["iterations"]
                out.setdefault(f"{width:g}", {}).setdefault(schur, {})[str(n)] = row
                say(f"{width:6g} {schur:>10} {n:4d} " + " ".join(f"{v!s:>7}" for v in row.values()))
    return out


def main(argv=None) -> dict:
    """Run the five parts, print their tables and the JSON result on rank 0. Collective."""
    p = argparse.ArgumentParser(description="Stokes solver benchmark")
    p.add_argument(
        "--quick", action="store_true", help="CI size: n = 8 base mesh, 8 sinkers, 3 contrasts"
    )
    args = p.parse_args(argv)
    n0 = 8 if args.quick else 16

    sinkers = (8,) if args.quick else (1, 8, 28)
    contrasts = (1.0, 1e4, 1e8) if args.quick else (1.0, 1e2, 1e4, 1e6, 1e8, 1e10)
    # (label, element pair, solver options): the P2-P1 defaults, w-BFBT, and the
    # augmented Lagrangian on P2-P0 (its default) with a direct and a GAMG velocity solve
    configs = [
        ("cell_mean", "P2-P1", {"schur": "cell_mean"}),
        ("wbfbt", "P2-P1", {"schur": "wbfbt", "petsc_options": {"ksp_max_it": 300}}),
        ("al", "P2-P0", {"schur": "al"}),
        ("al_p2p1", "P2-P1", {"schur": "al"}),
        ("al_gamg", "P2-P0", {"schur": "al", "al_velocity": "gamg", "al_gamma": AL_GAMG_GAMMA}),
    ]
    skip = {
        "wbfbt": 1e4,
        "al_gamg": 1e4,
    }  # they fail above (DIVERGED_MAX_IT; capped or NaN GAMG): see the docs
    say(
        f"== 1. Multi-sinker: FGMRES iterations vs contrast (n = {n0}, {comm.size} ranks; "
        "- = not converged or a capped inner solve)"
    )
    say(f"{'schur':>10} {'pair':>6} {'sinkers':>7} " + " ".join(f"{c:>8.0e}" for c in contrasts))
    runs = []
    iters: dict = {}
    for label, pair, kw in configs:
        for k in sinkers:
            row = []
            for c in contrasts:
                if c > skip.get(label, math.inf):
                    continue
                r = cases.multi_sinker(n0, k, c, elements=pair, **kw)
                r["config"] = label
                runs.append(r)
                row.append(r)
                iters.setdefault(label, {}).setdefault(f"sinkers={k}", {})[f"{c:.0e}"] = r[
                    "iterations"
                ]
            say(
                f"{label:>10} {pair:>6} {k:7d} "
                + " ".join(f"{(r['iterations'] if r['converged'] else '-')!s:>8}" for r in row)
            )

    say(
        "== 2. Multi-sinker (8 sinkers): iterations and time vs mesh, and MUMPS on the same "
        f"system ({comm.size} ranks, times include the set-up)"
    )
    say(
        f"{'schur':>10} {'n':>5} {'contrast':>8} {'dofs':>8} {'its':>5} {'inner':>6} {'fs [s]':>8} "
        f"{'mumps [s]':>9}"
    )
    by_h: dict = {}
    tvm = []
    c_mesh = (
        1e2 if args.quick else 1e4
    )  # the contrast of the mesh sweep and of the MUMPS comparison
    mesh_configs = [
        ("cell_mean", "P2-P1", {}, (n0, 2 * n0, 4 * n0)),
        (
            "al",
            "P2-P0",
            {"schur": "al"},
            (n0, 2 * n0, 4 * n0) if args.quick else (n0, 2 * n0, 4 * n0, 8 * n0),
        ),
        ("al_p2p1", "P2-P1", {"schur": "al"}, (n0, 2 * n0, 4 * n0)),
    ]
    for label, pair, kw, ns in mesh_configs:
        for n in ns:
            for c in (1.0, c_mesh, 1e8):
                if c == 1e8 and (label not in ("al", "al_p2p1") or n > 4 * n0):
                    continue
                r = cases.multi_sinker(n, 8, c, elements=pair, **kw)
                r["config"] = label
                runs.append(r)
                by_h.setdefault(label, {}).setdefault(f"{c:.0e}", {})[str(n)] = r["iterations"]
                tm = None
                if c == c_mesh:
                    d = cases.multi_sinker(n, 8, c, elements=pair, solver="direct")
                    tm = d["time_s"] if d["converged"] else None
                    tvm.append(
                        {
                            "config": label,
                            "elements": pair,
                            "n": n,
                            "dofs": r["dofs"],
                            "fieldsplit_s": r["time_s"] if r["converged"] else None,
                            "mumps_s": tm,
                            "ratio_fieldsplit_over_mumps": (r["time_s"] / tm)
                            if (tm and r["converged"])
                            else None,
                            "iterations": r["iterations"],
                        }
                    )
                say(
                    f"{label:>10} {n:5d} {c:8.0e} {r['dofs']:8d} {r['iterations']!s:>5} "
                    f"{r['inner_iterations']:6d} {r['time_s']:8.2f} "
                    f"{(f'{tm:9.2f}' if tm is not None else ' ' * 9)}"
                )

    n3 = (4, 8) if args.quick else (8, 16)
    say(
        f"== 2c. 3D multi-sinker (8 spheres of radius {R3D}, P2-P0 tetrahedra, AL, and MUMPS; "
        f"{comm.size} ranks)"
    )
    say(f"{'n':>5} {'contrast':>8} {'dofs':>8} {'its':>5} {'al [s]':>8} {'mumps [s]':>9}")
    by_h_3d: dict = {}
    tvm_3d = []
    for n in n3:
        for c in (1.0, 1e4, 1e8):
            r = cases.multi_sinker(n, 8, c, elements="P2-P0", dim=3, radius=R3D, schur="al")
            r["config"] = "al_3d"
            runs.append(r)
            by_h_3d.setdefault(f"{c:.0e}", {})[str(n)] = r["iterations"]
            tm = None
            if c == 1e4:
                d = cases.multi_sinker(
                    n, 8, c, elements="P2-P0", dim=3, radius=R3D, solver="direct"
                )
                tm = d["time_s"] if d["converged"] else None
                tvm_3d.append(
                    {
                        "n": n,
                        "dofs": r["dofs"],
                        "al_s": r["time_s"] if r["converged"] else None,
                        "mumps_s": tm,
                        "iterations": r["iterations"],
                        "ratio_al_over_mumps": (r["time_s"] / tm)
                        if (tm and r["converged"])
                        else None,
                    }
                )
            say(
                f"{n:5d} {c:8.0e} {r['dofs']:8d} {r['iterations']!s:>5} {r['time_s']:8.2f} "
                f"{(f'{tm:9.2f}' if tm is not None else ' ' * 9)}"
            )

    say(
        "== 2d. w-BFBT and the smoothness of the viscosity: 8 sinkers of radius 0.1, P2-P1, "
        "exact sub-solves (MUMPS for the velocity and for B D^-1 B^T); sharp discs and "
        f"discs with a logistic edge of width {SMOOTH_WIDTH}"
    )
    smooth = wbfbt_smoothness(args.quick)

    say(
        "== 2b. Circular inclusion (Schmid & Podladchikov 2003), MUMPS: relative L2 errors and "
        "rates"
    )
    ns_inc = (16, 32) if args.quick else (32, 64, 128)
    etas = (1e3,) if args.quick else (1e3, 1e6, 1e10)
    inc_rows = []
    rates: dict = {}
    say(
        f"{'eta_c':>8} {'quadrature':>10} "
        + " ".join(f"{'u' + str(n):>9} {'p' + str(n):>9}" for n in ns_inc)
    )
    for eta_c in etas:
        for q in ("gauss", "particles"):
            rr = [cases.inclusion(n, eta_c, q) for n in ns_inc]
            inc_rows += rr
            eu = [r["u_l2_rel"] for r in rr]
            ep = [r["p_l2_rel"] for r in rr]
            rates[f"{eta_c:.0e}/{q}"] = {
                "n": list(ns_inc),
                "u_l2": eu,
                "p_l2": ep,
                "u_rate": [math.log2(a / b) for a, b in itertools.pairwise(eu)],
                "p_rate": [math.log2(a / b) for a, b in itertools.pairwise(ep)],
            }
            say(f"{eta_c:8.0e} {q:>10} " + " ".join(f"{a:9.2e} {b:9.2e}" for a, b in zip(eu, ep)))

    say("== 3. Maxwell limits (simple shear, rate 1, 3 steps dt = dt_e)")
    mx = [maxwell(1e-8), maxwell(1e8)]
    for r in mx:
        say(
            f"mu dt_e/eta = {r['mu_dt_e_over_eta']:.0e}: tau_xy = {r['tau_xy']:.6e}, "
            f"{r['limit_kind']} = {r['limit']:.6e}, rel. err {r['rel_err_vs_limit']:.2e}, spread "
            f"{r['spread']:.1e}"
        )

    say("== 4. Picard vs Newton (first step of the shear-band tiny case)")
    pn = picard_vs_newton()
    say(
        f"Picard: {pn['picard_iterations_1e-2']} its to 1e-2, {pn['picard_iterations_1e-6']} to "
        f"1e-6 (converged {pn['picard_converged_1e-6']}); Newton: {pn['newton_iterations']} its "
        f"({pn['newton_reason'][:60]})"
    )

    say("== 5. Bytes per particle")
    bp = bytes_per_particle()
    say(
        f"viscous: {bp['viscous']:.1f} B ({bp['viscous_fields']:.0f} in fields); "
        f"visco-elasto-plastic: {bp['vep']:.1f} B ({bp['vep_fields']:.0f} in fields "
        f"{bp['vep_field_names']})"
    )

    say(
        "== 6. Spiegelman, May & Wilson (2016) brick: iterations to 1e-8 (benchmarks/spiegelman.py)"
    )
    _, spg = spiegelman.method_table(args.quick)

    def growth(a, b):
        return None if a is None or b is None or a == 0 else b / a

    def floors(label):
        t = iters[label]["sinkers=8"]
        h = by_h[label][f"{c_mesh:.0e}"]
        return {
            "iteration_growth_1_to_1e8": growth(t["1e+00"], t.get("1e+08")),
            "iteration_growth_1_to_1e10": growth(t["1e+00"], t.get("1e+10")),
            "iteration_growth_h_to_h4": growth(h[str(n0)], h[str(4 * n0)]),
            "iteration_growth_h_to_h4_contrast_1": growth(
                by_h[label]["1e+00"][str(n0)], by_h[label]["1e+00"][str(4 * n0)]
            ),
        }

    fl = {
        "al (P2-P0)": floors("al"),
        "al (P2-P1)": floors("al_p2p1"),
        "cell_mean (P2-P1)": floors("cell_mean"),
    }
    res = {
        # the floor keys are those of the default solver of P2-P0, the augmented Lagrangian
        # (the P2-P1 default, cell_mean, is under floors_by_pair)
        "floor_configuration": "P2-P0, schur='al' (direct velocity solve), 8 sinkers",
        **fl["al (P2-P0)"],
        "iteration_growth_h_to_h4_at_contrast": c_mesh,
        "floors_by_pair": fl,
        "iters_table": iters,
        "iters_by_h": by_h,
        "iters_by_h_3d": by_h_3d,
        "time_vs_mumps_3d": tvm_3d,
        "wbfbt_smoothness": smooth,
        "capped_inner_solves": int(sum(r["capped_inner_solves"] for r in runs)),
        "capped_inner_solves_by_config": {
            lab: int(sum(r["capped_inner_solves"] for r in runs if r["config"] == lab))
            for lab in dict.fromkeys(r["config"] for r in runs)
        },
        "failed_solves": [
            {k: r[k] for k in ("config", "n", "dim", "sinkers", "contrast", "reason")}
            for r in runs
            if not r["converged"]
        ],
        "time_vs_mumps": tvm,
        "solcx_l2_rates": {
            "problem": "circular inclusion, Schmid & Podladchikov (2003), P2-P1, MUMPS",
            **rates,
        },
        "maxwell": {
            f"{r['mu_dt_e_over_eta']:.0e}": {
                k: r[k] for k in ("tau_xy", "limit", "rel_err_vs_limit")
            }
            for r in mx
        },
        "picard_vs_newton": {k: v for k, v in pn.items() if k != "newton_residual_history"},
        "spiegelman_newton_max_its": spg["spiegelman_newton_max_its"],
        "spiegelman": spg,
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
