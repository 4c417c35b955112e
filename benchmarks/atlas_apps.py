"""Atlas studies on the demos and the solid/multiscale benchmarks.

The studies: shear bands, subduction, the plate with a hole, the dual-phase RVE and the
FE2 strip. Used by ``benchmarks/atlas.py``. References are the finest run of each study
(shear bands, subduction), the Gauss-point FEM solution (plate), a body-fitted Gauss FEM
RVE (DP cell) and the FE2 strip without reuse.
"""

from __future__ import annotations

import functools
import time

from mpi4py import MPI

import numpy as np
from atlas_common import RUNS, comm, load_module, point, quiet, study


# --------------------------------------------------------------------- shear bands
def shear_run(
    size: str,
    strain: float,
    ppc: int,
    weights: str,
    ratio: float | None = None,
    picard_rtol: float = 1e-2,
    nonlinear: str = "picard",
) -> dict:
    """One shear-band run (``demos/shear_bands.py``) with the given sampling settings.

    The settings are the particles per triangle, the weights (``moment:k+c``: moment
    completion in its population control) and the elastic time step ``dt_e = ratio * eta
    / mu`` of the sample (default: the demo's, ``dt_max``, ratio 30). Returns the last
    snapshot's band angle and max plastic strain.
    """
    demo = load_module("atlas_shear_bands", "demos/shear_bands.py")
    saved = (
        dict(demo.SIZES[size]),
        demo.build_scene,
        demo.PopulationControl,
        demo.TimeLoop,
        demo.SNAPSHOT_STRAINS,
    )
    demo.SNAPSHOT_STRAINS = tuple(sorted(set(saved[4]) | {float(strain)}))  # a snapshot at the end
    complete = weights.endswith("+c")
    scheme = weights[:-2] if complete else weights
    demo.SIZES[size] = {**saved[0], "per_cell": ppc}

    def build_scene(*a, **k):
        sw, rh, scene = saved[1](*a, **k)
        sw.set_weights(scheme)
        return sw, rh, scene

    demo.build_scene = build_scene
    demo.PopulationControl = functools.partial(saved[2], complete_moments=complete)
    if ratio is not None:
        mat = demo.materials(1e4)[0]
        demo.TimeLoop = lambda *a, **k: saved[3](*a, **{**k, "dt_e": ratio * mat.eta / mat.mu})
    try:
        args = [
            "--size",
            size,
            "--strain",
            str(strain),
            "--no-progress",
            "--picard-rtol",
            str(picard_rtol),
            "--nonlinear",
            nonlinear,
            "--output",
            str(RUNS["dir"] / f"shear_{size}"),
        ]
        t0 = time.perf_counter()
        s = demo.main(args)
        wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    finally:
        (
            demo.SIZES[size],
            demo.build_scene,
            demo.PopulationControl,
            demo.TimeLoop,
            demo.SNAPSHOT_STRAINS,
        ) = saved
    last = s["snapshots"][-1]
    fb = int(last["weight_fallbacks"])
    return {
        "angle": float(last["mean_low_angle_deg"]),
        "max_plastic_strain": float(last["max_plastic_strain"]),
        "fallbacks_final": fb,
        "added": int(s["population"].get("completed", 0)),
        "steps": int(s["steps"]),
        "particles": int(s["particles_final"]),
        "time_s": float(wall),
    }


def shear_study(size: str, quick: bool) -> tuple[dict, int]:
    """The shear-band study: particles per triangle, weights and dt_e against a fine run.

    Collective.

    Args:
        size: Demo size of the scene.
        quick: CI grid (fewer settings, earlier snapshot strain).

    Returns:
        The study entry and the number of failed points.
    """
    strain = 0.006 if quick else 0.03  # snapshot strains of the demo: its numbers are taken there
    ref = shear_run(size, strain, 32 if quick else 48, "moment:2+c", picard_rtol=1e-4)
    settings = []
    small = quick or size != "tiny"  # the full run's small scene: the quick grid
    for ppc in (8, 16, 32) if small else (6, 8, 12, 16, 24, 32):
        for w in (
            ("moment:1", "moment:2+c")
            if small
            else ("volume", "moment:1", "moment:2", "moment:2+c")
        ):
            settings.append(
                {"ppc": ppc, "weights": w, "nonlinear": "picard 1e-2", "mu_dt_e_over_eta": 30}
            )
    for nl in (
        ("picard 1e-1", "picard 1e-3", "newton") if not quick else ("picard 1e-1", "picard 1e-3")
    ):
        settings.append({"ppc": 16, "weights": "moment:1", "nonlinear": nl, "mu_dt_e_over_eta": 30})
    for r in (10,) if quick else (3, 10, 100):
        settings.append(
            {"ppc": 16, "weights": "moment:1", "nonlinear": "picard 1e-2", "mu_dt_e_over_eta": r}
        )
    pts = []
    for st in settings:
        nl = st["nonlinear"]
        kw = {"nonlinear": "newton"} if nl == "newton" else {"picard_rtol": float(nl.split()[1])}

        def fn(st=st, kw=kw):
            r = shear_run(
                size,
                strain,
                st["ppc"],
                st["weights"],
                None if st["mu_dt_e_over_eta"] == 30 else st["mu_dt_e_over_eta"],
                **kw,
            )
            # the weak seeds start at plastic strain 1: the error is that of the growth above it
            r["errors"] = {
                "eps_p_growth_rel": abs(
                    (r["max_plastic_strain"] - 1) / (ref["max_plastic_strain"] - 1) - 1
                ),
                "max_plastic_strain_rel": abs(
                    r["max_plastic_strain"] / ref["max_plastic_strain"] - 1
                ),
                "angle_deg": abs(r["angle"] - ref["angle"]),
            }
            return r

        pts.append(point({**st, "size": size}, fn, "eps_p_growth_rel"))
    fb = sum(p.get("fallbacks_final", 0) for p in pts if p["settings"]["weights"].endswith("+c"))
    fb += ref["fallbacks_final"]
    return study(
        f"shear_bands_{size}",
        f"shear bands {size}, strain {strain}: error of the max plastic strain growth",
        f"finest run ({ref['particles']} particles, moment:2+c, Picard 1e-4): eps_p max "
        f"{ref['max_plastic_strain']:.5f}, band angle {ref['angle']:.3f} deg",
        pts,
        ["weights", "ppc"],
    ) | {"reference_run": ref}, fb


# ---------------------------------------------------------------------- subduction
def subduction_run(size: str, nx: int, ny: int, ppc: int, dt_e_yr: float, t_end: float) -> dict:
    """One subduction demo run to ``t_end`` on an nx x ny mesh; its slab tip and time.

    Collective.
    """
    demo = load_module("atlas_subduction", "demos/subduction.py")
    saved = demo.DT_E_YR
    demo.DT_E_YR = dt_e_yr
    try:
        t0 = time.perf_counter()
        s = demo.main(
            [
                "--size",
                size,
                "--nx",
                str(nx),
                "--ny",
                str(ny),
                "--per-cell",
                str(ppc),
                "--t-end",
                str(t_end),
                "--max-steps",
                "100000",
                "--no-progress",
                "--no-figures",
                "--output",
                str(RUNS["dir"] / f"subduction_{size}"),
            ]
        )
        wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    finally:
        demo.DT_E_YR = saved
    return {
        "tip_depth": float(s["tip_depth_final"]),
        "tip_depth_initial": float(s["tip_depth_initial"]),
        "v_subduction": float(s["rates_final"]["v_subduction"]),
        "v_plate": float(s["rates_final"]["v_plate"]),
        "steps": int(s["steps"]),
        "particles": int(s["particles_final"]),
        "time_s": float(wall),
    }


def subduction_study(quick: bool) -> dict:
    """The subduction study: mesh, particles per cell and dt_e against a fine run. Collective."""
    size = "tiny" if quick else "small"
    demo = load_module("atlas_subduction", "demos/subduction.py")
    dte0 = demo.DT_E_YR
    t_end = 4 * dte0 / demo.T0_YR if quick else 10 * dte0 / demo.T0_YR
    base = (36, 6) if quick else (72, 12)
    ref = subduction_run(size, 2 * base[0], 2 * base[1], 16, dte0 / 2, t_end)
    settings = [
        {"mesh": f"{base[0]}x{base[1]}", "ppc": p, "dt_e_yr": dte0}
        for p in ((4, 8, 16) if quick else (4, 8, 12, 16, 24))
    ]
    finer = (48, 8) if quick else (108, 18)
    settings += [{"mesh": f"{finer[0]}x{finer[1]}", "ppc": p, "dt_e_yr": dte0} for p in (8, 16)]
    settings += [
        {"mesh": f"{base[0]}x{base[1]}", "ppc": 8, "dt_e_yr": d}
        for d in ((dte0 / 2,) if quick else (dte0 / 2, dte0 / 4))
    ]
    pts = []
    for st in settings:
        nx, ny = map(int, st["mesh"].split("x"))

        def fn(st=st, nx=nx, ny=ny):
            r = subduction_run(size, nx, ny, st["ppc"], st["dt_e_yr"], t_end)
            r["errors"] = {
                "v_subduction_rel": abs(r["v_subduction"] / ref["v_subduction"] - 1),
                "v_plate_rel": abs(r["v_plate"] / ref["v_plate"] - 1),
                "tip_depth_rel_to_sinking": abs(r["tip_depth"] - ref["tip_depth"])
                / max(abs(ref["tip_depth"] - ref["tip_depth_initial"]), 1e-30),
            }
            return r

        pts.append(point({**st, "size": size}, fn, "v_subduction_rel"))
    return study(
        f"subduction_{size}",
        f"free subduction {size}, t = {t_end:.3g} t0: subduction-rate error",
        f"finest run ({2 * base[0]}x{2 * base[1]}, 16 per triangle, dt_e/2)",
        pts,
        ["mesh", "ppc"],
    ) | {"reference_run": ref}


# ------------------------------------------------------------- solid, RVE and FE2
def plate_study(quick: bool) -> tuple[dict, int]:
    """Plate with a hole (demos/plate_with_hole.py): reaction against Gauss FEM.

    Weights ``moment:k+c`` add particles where a cell's fit is infeasible (moment
    completion). Returns the study and the fallback cells left in those settings.
    """
    demo = load_module("atlas_plate", "demos/plate_with_hole.py")
    p = {"nr": 3, "nt": 4, "steps": 4} if quick else {"nr": 6, "nt": 8, "steps": 10}
    stretch = 0.02
    with quiet():
        demo.run("pic", {**p, "per_cell": 6}, stretch, weights="volume", comm=comm)  # JIT warm-up
        t0 = time.perf_counter()
        fem = demo.run("fem", {**p, "per_cell": 0}, stretch, comm=comm)
        t_fem = time.perf_counter() - t0
    ref = fem["force"][-1]
    pts = []
    for ppc in (1, 3, 6, 12) if quick else (1, 3, 6, 12, 24):
        for w in (
            ("volume", "moment:1", "moment:2", "moment:2+c")
            if quick
            else ("volume", "voronoi", "moment:1", "moment:2", "moment:1+c", "moment:2+c")
        ):
            k = int(w.split(":")[1][0]) if w.startswith("moment") else 0
            if ppc < (k + 1) * (k + 2) // 2:
                continue  # fewer particles than moments: set_weights refuses the scheme

            def fn(ppc=ppc, w=w):
                complete = w.endswith("+c")
                r = demo.run(
                    "pic",
                    {**p, "per_cell": ppc},
                    stretch,
                    weights=w.removesuffix("+c"),
                    seed=1,
                    comm=comm,
                    complete_moments=complete,
                )
                sw = r["swarm"]
                out = {
                    "errors": {"reaction_rel": abs(r["force"][-1] / ref - 1)},
                    "cutbacks": r["cutbacks"],
                    "particles": r["particles"],
                }
                if complete:
                    out["fallbacks"] = int(sw.weight_report()["fallbacks"])
                return out

            pts.append(point({"ppc": ppc, "weights": w}, fn, "reaction_rel"))
    fb = sum(q.get("fallbacks", 0) for q in pts if q["settings"]["weights"].endswith("+c"))
    return study(
        "solid_plate",
        f"plate with a hole ({p['nr']}x{p['nt']}, {p['steps']} increments): reaction error",
        f"Gauss FEM on the same mesh ({fem['particles']} points, {t_fem:.2f} s)",
        pts,
        ["weights", "ppc"],
    ), fb


def rve_study(quick: bool) -> dict:
    """DP cell: homogenized P11 at F_PL against a body-fitted Gauss FEM RVE (gmsh)."""
    fe2 = load_module("atlas_fe2", "benchmarks/fe2.py")
    from mpic_fenicsx.materials.j2 import J2Material
    from mpic_fenicsx.multiscale import RVE, dp_unit_cell, mesh_from_geo

    mat = J2Material(fe2.PHASES)
    h_ref = 0.04 if quick else 0.025
    msh, ph = mesh_from_geo("dp_unit_cell", h=h_ref)
    # every BC against the periodic body-fitted RVE: the linear BC's error is its bias.
    # (The body-fitted RVE itself with bc="linear" gives P11 = 0.053 GPa here, 40x below
    # the periodic 2.18 and every particle RVE: recorded, not used.)
    refs = {
        bc: float(
            RVE(mat, mesh=msh, cell_phase=ph, bc=bc, particles="gauss", per_cell=2)
            .solve(fe2.F_PL, tangent=False)
            .P[0, 0]
        )
        for bc in ("periodic", "linear")
    }
    p_ref = refs["periodic"]
    pts = []
    for bc in ("periodic", "linear"):
        for layout in ("random", "regular") if not quick else ("random",):
            for n in (4, 8) if quick else (4, 8, 12, 16):
                for k in (4, 9) if quick else (4, 9, 16):

                    def fn(bc=bc, layout=layout, n=n, k=k):
                        rve = RVE(
                            mat,
                            phase=dp_unit_cell(),
                            n=n,
                            bc=bc,
                            particles=layout,
                            per_cell=k,
                            seed=1,
                        )
                        rve.solve(
                            fe2.F_PL, tangent=False, commit=False
                        )  # warm-up (JIT, factorisation pattern)
                        t0 = time.perf_counter()
                        P = rve.solve(fe2.F_PL, tangent=False, commit=False).P
                        return {
                            "errors": {"P11_rel": abs(P[0, 0] / p_ref - 1)},
                            "P11": float(P[0, 0]),
                            "time_s": time.perf_counter() - t0,
                            "particles": int(rve.swarm.num_local),
                        }

                    pts.append(
                        point(
                            {"bc": bc, "layout": layout, "cells_per_side": n, "ppc": k},
                            fn,
                            "P11_rel",
                        )
                    )
    return study(
        "rve_dp",
        "dual-phase RVE at F_PL: homogenized P11 error (one RVE solve)",
        f"body-fitted Gauss FEM RVE (gmsh h = {h_ref}), periodic BC: P11 {p_ref:.5f} GPa",
        pts,
        ["bc", "cells_per_side"],
    ) | {"body_fitted_P11_by_bc": refs}


def fe2_study(quick: bool) -> dict:
    """FE2 strip (benchmarks/fe2.py): reaction error of each reuse policy.

    The error is against the strip without reuse; time is this process's CPU time (loaded machine).
    """
    fe2 = load_module("atlas_fe2", "benchmarks/fe2.py")
    strains = (
        (0.0004, 0.0008, 0.0012, 0.0016)
        if quick
        else (0.0004, 0.0008, 0.0012, 0.0016, 0.003, 0.005)
    )
    nx = 2
    with quiet():
        fe2.strip(1, strains=strains[:1])  # JIT warm-up
        full = fe2.strip(nx, strains=strains)
    policies = [("a", {"skip_tol": t}) for t in (5e-4, 2e-3, 8e-3)]
    policies += [
        ("b", {"shared_elastic_tangent": True}),
        ("c", {"modified_newton": True}),
        ("a+b", {"skip_tol": 2e-3, "shared_elastic_tangent": True}),
    ]
    pts = [
        {
            "settings": {"policy": "none"},
            "errors": {"reaction_rel": 0.0},
            "error": None,
            "primary": "reaction_rel",
            "time_s": full["cpu_s"],
            "status": "ok",
            "note": "the reference itself (error 0, not on the log plot)",
        }
    ]
    for name, pol in policies:

        def fn(pol=pol):
            r = fe2.strip(nx, strains=strains, **pol)
            err = float(
                np.abs(np.array(r["reaction"]) - full["reaction"]).max()
                / np.abs(full["reaction"]).max()
            )
            return {
                "errors": {"reaction_rel": err},
                "time_s": r["cpu_s"],
                "speedup_cpu": full["cpu_s"] / r["cpu_s"],
                "stats": {k: int(v) for k, v in r["stats"].items()},
            }

        pts.append(point({"policy": name, **{k: v for k, v in pol.items()}}, fn, "reaction_rel"))
    for p in pts[1:]:  # an exact reuse (error 0) is drawn at 1e-16
        if p["status"] == "ok" and p["error"] == 0.0:
            p["error"], p["error_floored"] = 1e-16, True
    return study(
        "fe2_reuse",
        f"FE2 strip {nx}x1, {len(strains)} elastic/plastic steps: reaction error of RVE reuse",
        "the same strip without reuse",
        pts,
        ["policy"],
    )
