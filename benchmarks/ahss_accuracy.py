"""Benchmark: accuracy of the DP/TRIP RVEs (MPIC and body-fitted FEM) against a fine reference.

The Fig. 9 curves of ``demos/ahss_rve.py`` (von Mises of the homogenized Cauchy stress
under the isochoric plane-strain stretch F = diag(1 + e, 1 / (1 + e)), two RVE
increments per strain point) for the DP and the TRIP unit cell with linear and periodic
BCs, solved by

* MPIC RVEs: n x n Q1 grid, k random particles per cell (seed 2), ``moment:2`` weights,
  exact phase volumes, with ``complete_moments`` None / ``"add"`` / ``"move"``;
* body-fitted FEM RVEs (``meshes/*_unit_cell.geo``, gmsh, P1 triangles, Gauss degree 2)
  at several mesh sizes h.

For every run it records the curve, the displacement unknowns, the particles
(integration points), the weight fallbacks, and the wall and CPU time. Against the
finest FEM cell of the plan (and, where three FEM levels converge monotonically, its
Richardson extrapolation) it reports ``max_rel_err`` = max over the strain points of
|s - s_ref| / max s_ref, and ``mpic_vs_fem_max_rel_diff`` of each MPIC run against the
FEM cell of its size (the demo's ``mpic_vs_fem_rel_diff``).

Plans (``--plan``, repeatable; results are merged into ``--output`` and runs already
there are skipped, so a plan can be resumed):

* ``small``: the demo's ``small`` curves (8 points to 5 %): MPIC 8 x 8, 9 per cell
  (none / add / move), FEM h = 0.1;
* ``reference``: the same strains: FEM h = 0.05 and 0.025, MPIC 16 x 16 with 9 and 16
  per cell (none / add) and 32 x 32 with 9 per cell (add);
* ``paper``: the demo's ``paper`` curves (20 points to 10 %): MPIC 16 x 16, 16 per
  cell (none / add), FEM h = 0.05;
* ``fine``: FEM h = 0.0125 at the ``small`` strains (the reference then moves to it).
* ``q2``: second-order displacements (``degree=2``) at the ``small`` strains: MPIC 4 x 4
  with 16 per cell and 8 x 8 with 9 and 16 per cell (completion ``"add"``), and the
  body-fitted P2 FEM cells at h = 0.1, 0.05, 0.025 (Gauss degree 2), a reference free of
  the volumetric locking that makes the P1/Q1 cells converge slowly from above.
* ``q2_fine``: MPIC 16 x 16 with Q2 displacements, 9 and 16 per cell.
* ``q2_moment3``: MPIC 8 x 8, Q2, 16 per cell with ``moment:3`` weights (the others use
  the RVE's default, ``moment:2``).
* ``large``: to 30 % stretch (15 points), MPIC 8 x 8 with 9 per cell and FEM h = 0.1,
  first and second order; MPIC with ``mode="follow"`` (the grid moves with the
  particles, as the FEM mesh does) and ``mode="reset"`` (the grid returns to the affine
  image of the reference grid after every increment, the particles move through it):
  where the micro Newton fails, and how distorted the followed mesh is beyond the macro
  stretch (:func:`mesh_quality`; 1 for a reset grid).
* ``large_reference``: the ``large`` strains with P2 FEM at h = 0.05 (the reference of
  that plan) and Q2 MPIC 16 x 16 with 9 per cell in both modes.
* ``huge``: the same as ``large`` to 100 % stretch (20 points).
* ``huge_reference``: the ``huge`` strains with P2 FEM at h = 0.05 and Q2 MPIC 16 x 16
  (9 per cell) in reset mode.

Usage: ``python benchmarks/ahss_accuracy.py --plan small [--plan reference] [--cases DP/linear]``
(``--quick``: the ``small`` plan into ``output/ahss_accuracy/quick.json``).
Serial (every RVE lives on one process). Last stdout line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

from mpi4py import MPI

import numpy as np

from mpic_fenicsx.materials.j2 import J2Material, J2Phase, SwiftHardening, von_mises
from mpic_fenicsx.multiscale import RVE, dp_unit_cell, mesh_from_geo, trip_unit_cell

E, NU = 210.0, 0.3
FERRITE = J2Phase(E, NU, SwiftHardening(0.500, 93.0, 0.21))
AUSTENITE = J2Phase(E, NU, SwiftHardening(0.780, 50.0, 0.22))
MARTENSITE = J2Phase(E, NU, SwiftHardening(2.550, 800.0, 0.20))
STRAINS = {
    "small": [float(e) for e in np.linspace(0.002, 0.05, 8)],
    "paper": [float(e) for e in np.linspace(0.002, 0.1, 20)],
    "large": [float(e) for e in np.linspace(0.02, 0.3, 15)],
    "huge": [float(e) for e in np.linspace(0.05, 1.0, 20)],
}
#: corner neighbours (in the cell's vertex order) of each vertex: triangles, and
#: DOLFINx's tensor-product quadrilateral order (0,0), (1,0), (0,1), (1,1)
CORNERS = {3: [(0, 1, 2), (1, 2, 0), (2, 0, 1)], 4: [(0, 1, 2), (1, 3, 0), (3, 2, 1), (2, 0, 3)]}
CASES = ["DP/linear", "DP/periodic", "TRIP/linear", "TRIP/periodic"]


def _mpic(
    n: int,
    k: int,
    complete: str | None,
    strains: str,
    degree: int = 1,
    weights: str = "auto",
    mode: str = "follow",
) -> dict:
    spec = {"method": "MPIC", "n": n, "k": k, "complete": complete, "strains": strains}
    if weights != "auto":
        spec["weights"] = weights
    if mode != "follow":
        spec["mode"] = mode
    return {**spec, "degree": degree} if degree != 1 else spec


def _fem(h: float, strains: str, degree: int = 1) -> dict:
    spec = {"method": "FEM", "h": h, "strains": strains}
    return {**spec, "degree": degree} if degree != 1 else spec


MODES = ("follow", "reset")
PLANS = {
    "small": [_mpic(8, 9, c, "small") for c in (None, "add", "move")] + [_fem(0.1, "small")],
    "reference": [_fem(0.05, "small"), _fem(0.025, "small")]
    + [_mpic(16, k, c, "small") for k in (9, 16) for c in (None, "add")]
    + [_mpic(32, 9, "add", "small")],
    "paper": [_mpic(16, 16, c, "paper") for c in (None, "add")] + [_fem(0.05, "paper")],
    "fine": [_fem(0.0125, "small")],
    "q2": [_mpic(n, k, "add", "small", degree=2) for n, k in ((4, 16), (8, 9), (8, 16))]
    + [_fem(h, "small", degree=2) for h in (0.1, 0.05, 0.025)],
    "q2_fine": [_mpic(16, k, "add", "small", degree=2) for k in (9, 16)],
    "q2_moment3": [_mpic(8, 16, "add", "small", degree=2, weights="moment:3")],
    "large": [_mpic(8, 9, "add", "large", degree=d, mode=m) for m in MODES for d in (1, 2)]
    + [_fem(0.1, "large", degree=d) for d in (1, 2)],
    "large_reference": [_fem(0.05, "large", degree=2)]
    + [_mpic(16, 9, "add", "large", degree=2, mode=m) for m in MODES],
    "huge": [_mpic(8, 9, "add", "huge", degree=d, mode=m) for m in MODES for d in (1, 2)]
    + [_fem(0.1, "huge", degree=d) for d in (1, 2)],
    "huge_reference": [_fem(0.05, "huge", degree=2), _mpic(16, 9, "add", "huge", 2, mode="reset")],
}


def run_name(spec: dict) -> str:
    """Key of a run in the output (method, resolution, completion, strains).

    Not collective.
    """
    q = f"/degree={spec['degree']}" if spec.get("degree", 1) != 1 else ""
    q += f"/weights={spec['weights']}" if "weights" in spec else ""
    q += f"/mode={spec['mode']}" if "mode" in spec else ""
    if spec["method"] == "FEM":
        return f"FEM/h={spec['h']}{q}/{spec['strains']}"
    return f"MPIC/n={spec['n']}/k={spec['k']}{q}/complete={spec['complete']}/{spec['strains']}"


def material(steel: str):
    """The J2 material and the phase map of the DP or TRIP cell.

    Not collective.
    """
    if steel == "DP":
        return J2Material([FERRITE, MARTENSITE]), dp_unit_cell()
    if steel == "TRIP":
        return J2Material([FERRITE, AUSTENITE, MARTENSITE]), trip_unit_cell()
    raise ValueError(f"steel must be 'DP' or 'TRIP', got steel={steel!r}")


def solve_curve(case: str, spec: dict) -> dict:
    """One Fig. 9 curve of one cell, BC and RVE.

    Not collective (the RVE lives on ``MPI.COMM_SELF``).

    Returns:
        The curve (von Mises, GPa, at each strain point), the unknowns, particles, weight
        fallbacks (at construction and the most over the solves), the followed mesh's
        quality at each point (:func:`mesh_quality`), the strain and error where the
        micro Newton failed (None if it did not), wall and CPU seconds.
    """
    steel, bc = case.split("/")
    mat, phase = material(steel)
    tic, cpu = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # fallbacks are counted below
        if spec["method"] == "MPIC":
            rve = RVE(
                mat,
                phase=phase,
                n=spec["n"],
                degree=spec.get("degree", 1),
                weights=spec.get("weights", "auto"),
                bc=bc,
                particles="random",
                per_cell=spec["k"],
                seed=2,
                complete_moments=spec["complete"],
                mode=spec.get("mode", "follow"),
            )
        else:
            msh, cell_phase = mesh_from_geo(f"{steel.lower()}_unit_cell", h=spec["h"])
            rve = RVE(
                mat,
                mesh=msh,
                cell_phase=cell_phase,
                bc=bc,
                degree=spec.get("degree", 1),
                particles="gauss",
                per_cell=2,
            )
        vm, fallbacks, quality, failed = [], [], [], None
        x0 = rve.mesh.geometry.x[:, :2].copy()
        for e in STRAINS[spec["strains"]]:
            try:
                res = rve.solve(np.diag([1 + e, 1 / (1 + e)]), tangent=False, nsteps=2)
            except RuntimeError as err:  # the micro Newton failed after every cut-back
                failed = {"strain": e, "error": str(err)[:300]}
                break
            vm.append(float(von_mises(res.cauchy[None])[0]))
            fallbacks.append(res.weight_fallbacks)
            quality.append(mesh_quality(rve.mesh, x0, e))
    V = rve.solver.V
    return {
        "case": case,
        **spec,
        "von_mises": vm,
        "dofs": int(V.dofmap.index_map.size_global * V.dofmap.index_map_bs),
        "particles": int(rve.swarm.num_local),
        "particles_completed": int(getattr(rve, "particles_completed", 0)),
        "weight_fallbacks_built": int(rve.weight_fallbacks),
        "weight_fallbacks_max_solve": int(max(fallbacks, default=0)),
        "mesh_quality": quality,
        "failed": failed,
        "fractions": rve.fractions.tolist(),
        "seconds": time.perf_counter() - tic,
        "cpu_seconds": time.process_time() - cpu,
    }


def mesh_quality(msh, x0: np.ndarray, e: float) -> dict:
    """How far the followed mesh is from the affine image of the initial one.

    For every cell corner, J is the corner's edge matrix now and J0 the same corner's
    initially mapped by the macro stretch F = diag(1 + e, 1 / (1 + e)); the fluctuation
    part G = J J0^-1 is the identity for an affinely deformed cell. Reported: the
    smallest det G (0 or below: an inverted corner) and the largest condition number of
    G (how distorted the worst corner is beyond the macro stretch). Not collective.
    """
    dm = msh.geometry.dofmaps[0]
    x = msh.geometry.x[:, :2]
    F = np.diag([1 + e, 1 / (1 + e)])
    dets, conds = [], []
    for a, b, c in CORNERS[dm.shape[1]]:
        J = np.stack([x[dm[:, b]] - x[dm[:, a]], x[dm[:, c]] - x[dm[:, a]]], axis=2)
        J0 = np.stack([x0[dm[:, b]] - x0[dm[:, a]], x0[dm[:, c]] - x0[dm[:, a]]], axis=2)
        G = J @ np.linalg.inv(F @ J0)
        dets.append(np.linalg.det(G))
        conds.append(np.linalg.cond(G))
    return {"min_det": float(np.min(dets)), "max_cond": float(np.max(conds))}


def rel_err(a: list, b: list) -> float:
    """The largest |a - b| / max |b| along a curve (the demo's normalisation).

    Not collective.
    """
    n = min(len(a), len(b))  # a curve stops where its micro Newton failed
    if n == 0:
        return float("nan")
    a, b = np.asarray(a[:n]), np.asarray(b[:n])
    return float(np.abs(a - b).max() / np.abs(b).max())


def _references(fem: list) -> tuple[dict, list | None]:
    """Reference curves of one FEM degree: its finest cell and their extrapolation.

    The Richardson extrapolation needs three levels (h halves) that converge
    monotonically. Not collective.
    """
    fem = sorted(fem, key=lambda r: -r["h"])
    deg = fem[-1].get("degree", 1)
    refs = {f"FEM P{deg} h={fem[-1]['h']}": np.asarray(fem[-1]["von_mises"])}
    order = None
    if len(fem) >= 3:
        s1, s2, s3 = (np.asarray(f["von_mises"]) for f in fem[-3:])
        d1, d2 = s1 - s2, s2 - s3
        with np.errstate(divide="ignore", invalid="ignore"):
            q = d1 / d2
        ok = (q > 1.0) & np.isfinite(q)
        p = np.log2(np.where(ok, q, 2.0))
        # points without monotone convergence (elastic ones: differences at round-off)
        # keep the finest value
        refs[f"Richardson P{deg}"] = np.where(ok, s3 - d2 / (2.0**p - 1.0), s3)
        order = [float(v) if o else None for v, o in zip(p, ok)]
    return refs, order


def analyse(runs: dict) -> dict:
    """Errors against the FEM references of each degree; MPIC vs FEM of its size.

    The MPIC-vs-FEM differences pair Q1 MPIC with the P1 FEM cell of the demo's sizes.
    Not collective.
    """
    out = {}
    fem_h_of_mpic = {8: 0.1, 16: 0.05}  # the demo's pairs (small, paper)
    for case in CASES:
        rs = {k.split("|", 1)[1]: r for k, r in runs.items() if k.startswith(case + "|")}
        if not rs:
            continue
        res = {"errors": {}, "mpic_vs_fem_max_rel_diff": {}, "observed_order": {}}
        res["reference_curves"] = {}
        for strains in STRAINS:
            fem = [r for r in rs.values() if r["method"] == "FEM" and r["strains"] == strains]
            for name, r in rs.items():
                if r["method"] != "MPIC" or r["strains"] != strains or "degree" in r:
                    continue
                h = fem_h_of_mpic.get(r["n"])
                same = [f for f in fem if f["h"] == h and f.get("degree", 1) == 1]
                if same:
                    res["mpic_vs_fem_max_rel_diff"][name] = rel_err(
                        r["von_mises"], same[0]["von_mises"]
                    )
            refs = {}
            for deg in sorted({f.get("degree", 1) for f in fem}):
                of_deg = [f for f in fem if f.get("degree", 1) == deg]
                if len(of_deg) < 2 and deg == 1:
                    continue
                got, order = _references(of_deg)
                refs.update(got)
                if order is not None:
                    res["observed_order"][f"P{deg}/{strains}"] = order
            if not refs:
                continue
            res["reference_curves"].update({k: v.tolist() for k, v in refs.items()})
            for name, r in rs.items():
                if r["strains"] != strains:
                    continue
                res["errors"][name] = {
                    "dofs": r["dofs"],
                    "particles": r["particles"],
                    "cpu_seconds": r["cpu_seconds"],
                    **{
                        f"max_rel_err_vs_{k}": rel_err(r["von_mises"], v.tolist())
                        for k, v in refs.items()
                    },
                    **{
                        f"rel_err_at_end_vs_{k}": float(
                            abs(r["von_mises"][-1] - v[-1]) / abs(v[-1])
                        )
                        for k, v in refs.items()
                        if r["von_mises"] and len(r["von_mises"]) == len(v)
                    },
                }
        out[case] = res
    return out


def main(argv=None) -> dict:
    """Run the plans, merge into the output JSON, print the analysis.

    Not collective (run it on one process).
    """
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plan", action="append", choices=list(PLANS), default=None)
    p.add_argument("--cases", nargs="*", default=CASES, choices=CASES)
    p.add_argument("--output", default=None, help="default output/ahss_accuracy/results.json")
    p.add_argument(
        "--quick", action="store_true", help="the small plan alone, into its own output file"
    )
    args = p.parse_args(argv)
    if args.quick:
        args.plan = ["small"]
    if args.output is None:
        args.output = f"output/ahss_accuracy/{'quick' if args.quick else 'results'}.json"
    if MPI.COMM_WORLD.size != 1:
        raise SystemExit("run benchmarks/ahss_accuracy.py on one process")
    out = Path(args.output)
    data = json.loads(out.read_text()) if out.is_file() else {"runs": {}}
    for plan in args.plan or ["small"]:
        for spec in PLANS[plan]:
            for case in args.cases:
                key = f"{case}|{run_name(spec)}"
                if key in data["runs"]:
                    continue
                r = solve_curve(case, spec)
                data["runs"][key] = r
                print(
                    f"{key}: dofs {r['dofs']}, particles {r['particles']}, fallbacks "
                    f"{r['weight_fallbacks_built']}/{r['weight_fallbacks_max_solve']}, "
                    f"{r['seconds']:.1f} s wall, {r['cpu_seconds']:.1f} s CPU, "
                    f"end {r['von_mises'][-1]:.4f}",
                    flush=True,
                )
                data["analysis"] = analyse(data["runs"])
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_text(json.dumps(data, indent=1))
    data["analysis"] = analyse(data["runs"])
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, indent=1))
    print(json.dumps(data["analysis"]))
    return data


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
