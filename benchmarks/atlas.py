"""The speed-accuracy atlas: every knob's error against its wall time, one plot per study.

Usage: ``[mpiexec -n P] python benchmarks/atlas.py [--quick] [--only NAME[,NAME]]``

Writes ``output/atlas/atlas.json`` and ``output/atlas/<study>.png`` (error against wall
time, log-log, every setting a point, the Pareto front drawn). Studies (each against a
reference that is exact or far more resolved; ``benchmarks/atlas_*.py``):

1. ``poisson_2d``, ``poisson_3d``, ``elasticity_2d``, ``elasticity_3d``: manufactured
   solutions; particles per cell 1-64, layout (random, regular, Gauss), weights
   (volume, voronoi, moment:1-3, moment:k+c = with moment completion), degree 1, 2;
   L2, H1 and energy errors against the analytic solution.
2. ``stokes_inclusion``: the circular inclusion (viscosity 1e3 carried by particles);
   the same knobs, P2-P1 (and P3-P2 in the full run); velocity/pressure L2 errors.
3. ``shear_bands_tiny`` (and ``_small`` in the full run): particles per triangle,
   weights, Picard tolerance (and Newton in the full run), ``mu dt_e / eta``; max
   plastic strain and band angle against the finest run.
4. ``stratified_rest``: spurious v_rms of the layered box at rest (exact: 0).
5. ``coupling``: explicit vs predictor-corrector, dt from 4x to 1/4x the Courant step.
6. ``subduction_tiny`` (quick) / ``subduction_small`` (full): particles per triangle,
   mesh, dt_e; subduction rate, plate rate, tip depth against the finest run.
7. ``solid_plate``, ``rve_dp``, ``fe2_reuse``: plate with a hole (reaction vs Gauss FEM),
   the DP RVE (P11 vs a body-fitted Gauss FEM RVE; resolution, particles per cell, BC),
   the FE2 strip's reuse policies (reaction vs no reuse; CPU time).

Then the extremes table (``benchmarks/atlas_extremes.py``). The last stdout line
(rank 0) is one JSON object: ``studies`` (name -> points, Pareto front), ``extremes``,
``moment_fallbacks_exact_mode`` (global ``moment:k`` fallback cells summed over every
setting that uses moment completion; per study in ``moment_fallbacks_exact_by_study``)
and ``wall_s``. Timings are wall seconds (max over ranks) of the part a setting
changes, on a shared machine: compare within one run only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


import atlas_apps as A
import atlas_extremes as X
import atlas_fem as F
from atlas_common import RUNS, comm, plot, say


def studies(quick: bool):
    """(name, callable -> study or (study, fallbacks of completed settings)) in run order."""
    out = [
        ("poisson_2d", lambda: F.mms_study("poisson", 2, quick)),
        ("elasticity_2d", lambda: F.mms_study("elasticity", 2, quick)),
        ("poisson_3d", lambda: F.mms_study("poisson", 3, quick)),
        ("elasticity_3d", lambda: F.mms_study("elasticity", 3, quick)),
        ("stokes_inclusion", lambda: F.inclusion_study(quick)),
        ("stratified_rest", lambda: F.rest_study(quick)),
        ("coupling", lambda: F.coupling_study(quick)),
        ("shear_bands_tiny", lambda: A.shear_study("tiny", quick)),
    ]
    out += [
        ("solid_plate", lambda: A.plate_study(quick)),
        ("rve_dp", lambda: A.rve_study(quick)),
        ("fe2_reuse", lambda: A.fe2_study(quick)),
        ("subduction", lambda: A.subduction_study(quick)),
    ]
    if not quick:  # the longest runs last: an interrupted full run keeps the rest
        out.append(("shear_bands_small", lambda: A.shear_study("small", quick)))
    return out


def summary_line(st: dict) -> str:
    """One line on a study: its points, failures, Pareto size, best and fastest point."""
    ok = [p for p in st["points"] if p["status"] == "ok" and p["error"] is not None]
    best = min(ok, key=lambda p: p["error"]) if ok else None
    fast = min(ok, key=lambda p: p["time_s"]) if ok else None
    s = (
        f"{st['name']}: {len(st['points'])} points ({st['failed']} failed), "
        f"Pareto {len(st['pareto'])}"
    )
    if best:
        s += f"; best {best['error']:.2e} in {best['time_s']:.2f} s {best['settings']}"
        s += f"; fastest {fast['time_s']:.2f} s at {fast['error']:.2e}"
    return s


def replot(out: Path) -> dict:
    """Fronts, cheapest settings and plots again from a written atlas.json (rank 0)."""
    from atlas_common import cheapest, pareto

    result = json.loads((out / "atlas.json").read_text())
    for st in result["studies"].values():
        st["pareto"] = pareto(st["points"])
        st["pareto_settings"] = [st["points"][i]["settings"] for i in st["pareto"]]
        st["cheapest_for_target"] = cheapest(st["points"])
        plot(st, out / f"{st['name']}.png")
        say(summary_line(st))
    if comm.rank == 0:
        (out / "atlas.json").write_text(json.dumps(result, indent=1, default=float))
    return result


def main(argv=None) -> dict:
    """Run (or replot) the atlas studies, write their JSON and figures. Collective."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--quick", action="store_true", help="CI size (about 1 minute serially on a quiet machine)"
    )
    p.add_argument("--only", default=None, help="comma-separated study names (and 'extremes')")
    p.add_argument("--output", default="output/atlas")
    p.add_argument(
        "--replot",
        action="store_true",
        help="recompute the Pareto fronts, targets and PNGs of OUTPUT/atlas.json without running",
    )
    a = p.parse_args(argv)
    if a.replot:
        return replot(Path(a.output))
    only = set(a.only.split(",")) if a.only else None
    out = Path(a.output)
    RUNS["dir"] = out / "runs"
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = {
        "quick": a.quick,
        "ranks": comm.size,
        "studies": {},
        "extremes": [],
        "moment_fallbacks_exact_by_study": {},
    }
    for name, fn in studies(a.quick):
        if only and name not in only:
            continue
        ts = time.perf_counter()
        r = fn()
        st, fb = r if isinstance(r, tuple) else (r, 0)
        st["study_wall_s"] = time.perf_counter() - ts
        result["studies"][st["name"]] = st
        result["moment_fallbacks_exact_by_study"][st["name"]] = int(fb)
        plot(st, out / f"{st['name']}.png")
        say(summary_line(st) + f" [{st['study_wall_s']:.0f} s]")
        if comm.rank == 0:  # what has finished so far survives an interrupted full run
            (out / "atlas.json").write_text(
                json.dumps({**result, "partial": True}, indent=1, default=float)
            )
    if not only or "extremes" in only:
        ts = time.perf_counter()
        rows, fb = X.extremes(a.quick)
        result["extremes"] = rows
        result["moment_fallbacks_exact_by_study"]["extremes"] = int(fb)
        for r in rows:
            err = f"{r['error']:.2e} ({r.get('error_name')})" if r.get("error") is not None else ""
            say(
                f"  extreme {r['case']}: {r['status']} {err} {r.get('failure', '')[:120]} "
                f"{'' if r.get('time_s') is None else f'{r["time_s"]:.2f} s'}"
            )
        say(f"extremes [{time.perf_counter() - ts:.0f} s]")
    result["moment_fallbacks_exact_mode"] = int(
        sum(result["moment_fallbacks_exact_by_study"].values())
    )
    result["wall_s"] = time.perf_counter() - t0
    result["load_average"] = list(os.getloadavg())
    if comm.rank == 0:
        (out / "atlas.json").write_text(json.dumps(result, indent=1, default=float))
        print(json.dumps(result, default=float))
    return result


if __name__ == "__main__":
    main()
