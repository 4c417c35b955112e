"""Benchmark: elastoplastic plate with a hole (plane strain, Swift J2, large plastic
strain), material particles vs Gauss-point FEM.

For particles per cell (1, 3, 6, 12, 24) and weight schemes: Newton iterations per
increment, time per increment, final reaction force and its difference to the
Gauss-FEM result (``Swarm.gauss`` + "follow" mode, run in the same process), the
measured Newton rate.  Prints a table; the last stdout line is one JSON object
``{"newton_rate", "ppc_table", "fem_reference", "time_per_increment_ratio_vs_fem"}``.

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


def _demo():
    spec = importlib.util.spec_from_file_location("plate_with_hole_demo", _DEMO)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="coarse mesh, few increments, three particle counts")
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
                r = demo.run("pic", {**p, "per_cell": ppc}, args.stretch, weights=scheme, seed=1, comm=comm)
            except (RuntimeError, ValueError) as e:  # e.g. singular stiffness with too few particles
                row.update({"status": "failed", "error": str(e)[:160]})
                rows.append(row)
                continue
            row.update(
                {
                    "status": "ok",
                    "reaction": r["force"][-1],
                    "reaction_rel_diff_vs_fem": abs(r["force"][-1] - ref["reaction"]) / abs(ref["reaction"]),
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
    ratio = {f"{r['ppc']}/{r['scheme']}": r["seconds_per_increment"] / ref["seconds_per_increment"] for r in ok}
    result = {
        "newton_rate": float(np.median(rates)),
        "ppc_table": rows,
        "fem_reference": ref,
        "time_per_increment_ratio_vs_fem": ratio,
        "parameters": {**p, "stretch": args.stretch, "quick": args.quick, "ranks": comm.size},
    }
    if comm.rank == 0:
        print(f"plate with hole, {p['nr']}x{p['nt']} (x4 P2 triangles), {p['steps']} increments, stretch {args.stretch}")
        print(f"FEM (Gauss, {ref['particles']} points): reaction {ref['reaction']:.4f}, "
              f"{ref['iterations_per_increment']:.2f} it/incr, {ref['seconds_per_increment']:.3f} s/incr, "
              f"cut-backs {ref['cutbacks']}, rate {ref['newton_rate']:.2f}")
        print(f"{'ppc':>4} {'scheme':>9} {'reaction':>10} {'rel diff':>9} {'it/incr':>8} {'s/incr':>8} {'cuts':>5} {'rate':>5}")
        for r in rows:
            if r["status"] != "ok":
                print(f"{r['ppc']:>4} {r['scheme']:>9}  failed: {r['error'][:60]}")
                continue
            print(f"{r['ppc']:>4} {r['scheme']:>9} {r['reaction']:>10.4f} {r['reaction_rel_diff_vs_fem']:>9.2e} "
                  f"{r['iterations_per_increment']:>8.2f} {r['seconds_per_increment']:>8.3f} {r['cutbacks']:>5d} {r['newton_rate']:>5.2f}")
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
