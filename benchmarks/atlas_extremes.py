"""The extremes table of ``benchmarks/atlas.py``.

Each row succeeds with a stated error, or fails with a named error, and has its time.

Rows: 1 and 1000 particles per cell and particles clustered into a tenth of each cell
(manufactured Poisson, P1/P2 on 8 x 8 x 2 triangles); viscosity contrast 1e10 (circular
inclusion); ``mu dt_e / eta`` = 1e-8 ... 1e8 (Maxwell simple shear of
``benchmarks/stokes.py``, against the exact Maxwell stress); 130 % and 500 % shear
strain (shear-band demo ``tiny``; the full run only, or recorded as not run with the
step count it needs); a time step 20x the Courant step (sinking blob); every particle
leaving its rank in one step (``mpiexec -n 2`` in a subprocess: :func:`migrate_child`).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time

from mpi4py import MPI

import atlas_fem as F
import dolfinx
import numpy as np
from atlas_common import ROOT, comm, load_module, point, quiet

MIGRATE_TIMEOUT_S = 600


def _row(case: str, p: dict) -> dict:
    return {"case": case, **p}


def migrate_child() -> None:
    """Move every particle to a position owned by the other rank, then relocate once.

    Run under ``mpiexec -n 2``. Prints one JSON line (rank 0): migrated, global count
    and the field/id checks.
    """
    import mpic_fenicsx as mpic

    msh = dolfinx.mesh.create_unit_square(comm, 16, 16)
    sw = mpic.Swarm.fill(msh, 16, seed=1)
    sw.add_field("tag")
    sw.fields["tag"][:] = sw.ids.astype(float) * 0.5
    n0 = sw.num_global
    ids0 = np.sort(np.concatenate(comm.allgather(sw.ids)))
    # positions of the other ranks' particles, drawn for each own particle
    others = [x for r, x in enumerate(comm.allgather(sw.x)) if r != comm.rank]
    pool = np.concatenate(others) if others else sw.x.copy()
    rng = np.random.default_rng(comm.rank)
    new = pool[rng.integers(0, len(pool), size=sw.num_local)] if len(pool) else sw.x.copy()
    # a point owned by another rank can sit on the shared boundary: nudge inwards
    sw.x = new
    comm.barrier()
    t0 = time.perf_counter()
    counts = sw.relocate()
    t = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    ids1 = np.sort(np.concatenate(comm.allgather(sw.ids)))
    tag_ok = comm.allreduce(
        bool(np.array_equal(sw.fields["tag"], sw.ids.astype(float) * 0.5)), op=MPI.LAND
    )
    out = {
        "ranks": comm.size,
        "particles": int(n0),
        "migrated": int(counts.migrated),
        "migrated_fraction": float(counts.migrated) / max(n0, 1),
        "removed": int(counts.removed),
        "num_global_after": int(sw.num_global),
        "ids_kept": bool(np.array_equal(ids0, ids1)),
        "fields_follow": bool(tag_ok),
        "relocate_s": float(t),
    }
    if comm.rank == 0:
        print(json.dumps(out), flush=True)


def migrate_row() -> dict:
    """Run :func:`migrate_child` under ``mpiexec -n 2`` (rank 0 of this process only)."""
    res = None
    t0 = time.perf_counter()
    if comm.rank == 0:
        mpiexec = os.path.join(os.path.dirname(sys.executable), "mpiexec")
        bench_dir = str(ROOT / "benchmarks")
        code = (
            f"import sys; sys.path.insert(0, {bench_dir!r}); from mpi4py import MPI; "
            "import atlas_extremes; atlas_extremes.migrate_child()"
        )
        env = {
            k: v
            for k, v in os.environ.items()
            if not k.startswith(("OMPI_", "PMI", "PMIX", "MPI_", "HYDRA"))
        }
        try:
            cp = subprocess.run(
                [mpiexec, "-n", "2", sys.executable, "-c", code],
                capture_output=True,
                text=True,
                timeout=MIGRATE_TIMEOUT_S,
                cwd=str(ROOT),
                env=env,
            )
            last = [ln for ln in cp.stdout.splitlines() if ln.startswith("{")]
            if cp.returncode == 0 and last:
                r = json.loads(last[-1])
                ok = (
                    r["ids_kept"] and r["fields_follow"] and r["num_global_after"] == r["particles"]
                )
                res = {
                    "status": "ok" if ok else "failed",
                    "error": 1.0 - r["migrated_fraction"],
                    "error_name": "fraction of particles that did not change rank",
                    **r,
                }
                if not ok:
                    res["failure"] = "ids, fields or the global count changed"
            else:
                res = {
                    "status": "failed",
                    "failure": f"rc {cp.returncode}: {(cp.stderr or cp.stdout)[-300:]}",
                }
        except subprocess.TimeoutExpired:
            res = {"status": "failed", "failure": f"TimeoutExpired after {MIGRATE_TIMEOUT_S} s"}
    res = comm.bcast(res, root=0)
    res["time_s"] = float(comm.bcast(time.perf_counter() - t0, root=0))
    res["how"] = (
        "mpiexec -n 2 subprocess: every particle given a position of the other rank, one relocate()"
    )
    return _row("every particle leaves its rank in one step", res)


def _as_row(case: str, p: dict) -> dict:
    return _row(
        case,
        {
            "setting": p["settings"],
            "status": p["status"],
            "error": p["error"],
            "error_name": p["primary"],
            "errors": p["errors"],
            "time_s": p["time_s"],
            **({"failure": p["failure"]} if "failure" in p else {}),
            **{k: p[k] for k in ("fallbacks", "added", "particles", "steps") if k in p},
        },
    )


def maxwell_rows(ratios) -> list[dict]:
    """Extremes rows of the Maxwell simple shear at each ``mu dt_e / eta`` in ``ratios``.

    Collective.
    """
    stokes = load_module("atlas_stokes_bench", "benchmarks/stokes.py")
    rows = []
    for r in ratios:

        def fn(r=r):
            m = stokes.maxwell(r)
            return {
                "errors": {
                    "tau_rel_vs_exact_maxwell": abs(m["tau_xy"] / m["exact_maxwell"] - 1),
                    "tau_rel_vs_limit": m["rel_err_vs_limit"],
                },
                "limit": m["limit_kind"],
            }

        p = point({"mu_dt_e_over_eta": r}, fn, "tau_rel_vs_exact_maxwell")
        rows.append(_as_row(f"mu dt_e / eta = {r:g}", p))
    return rows


def shear_strain_rows(quick: bool) -> list[dict]:
    """Extremes rows of the shear-band demo to 130 % and 500 % strain (not run in quick).

    Collective.
    """
    import atlas_apps as A

    rows = []
    for strain in (1.3, 5.0):
        steps = math.ceil(strain / 0.003)
        if quick:
            rows.append(
                _row(
                    f"{strain:.0%} shear strain",
                    {
                        "setting": {"size": "tiny", "strain": strain},
                        "status": "not_run",
                        "error": None,
                        "time_s": None,
                        "failure": (
                            f"not run in --quick: {steps} steps of 0.003 (the full run's "
                            "130 % took 138 s for 434 steps serially)"
                        ),
                    },
                )
            )
            continue

        def fn(strain=strain):
            r = A.shear_run("tiny", strain, 16, "moment:1")
            return {
                "errors": {"max_plastic_strain": r["max_plastic_strain"]},
                "time_s": r["time_s"],
                "steps": r["steps"],
                "band_angle_deg": r["angle"],
                "particles": r["particles"],
                "fallbacks": r["fallbacks_final"],
            }

        p = point({"size": "tiny", "strain": strain}, fn, "max_plastic_strain")
        row = _as_row(f"{strain:.0%} shear strain", p)
        row["error_name"] = "none (no reference): max plastic strain and band angle reported"
        row["band_angle_deg"] = p.get("band_angle_deg")
        rows.append(row)
    return rows


def extremes(quick: bool) -> tuple[list[dict], int]:
    """All rows; returns (rows, fallbacks of the rows with completion)."""
    msh = dolfinx.mesh.create_unit_square(comm, 8, 8)
    rows = []
    with quiet():
        F.mms(msh, "poisson", 1, 4, "random", "volume")()
        F.mms(msh, "poisson", 2, 4, "random", "volume")()
    for deg, ppc, w in (
        (1, 1, "volume"),
        (1, 1, "moment:1"),
        (1, 1, "moment:1+c"),
        (2, 1, "volume"),
        (2, 1000, "volume"),
        (2, 1000, "moment:2"),
        (2, 1000, "moment:3"),
    ):
        p = point(
            {"degree": deg, "ppc": ppc, "weights": w},
            F.mms(msh, "poisson", deg, ppc, "random", w),
            "energy",
        )
        rows.append(_as_row(f"{ppc} particle{'s' if ppc > 1 else ''} per cell", p))
    for w in ("volume", "voronoi", "moment:2", "moment:2+c", "moment:2+m"):
        p = point(
            {"degree": 2, "ppc": 16, "weights": w, "cluster": 0.1},
            F.mms(msh, "poisson", 2, 16, "random", w, cluster=0.1),
            "energy",
        )
        rows.append(_as_row("particles clustered into a tenth of each cell", p))
    for w in ("moment:2", "moment:2+c"):
        p = point(
            {"eta_c": 1e10, "ppc": 16, "weights": w},
            F.inclusion(16, 1e10, 16, "random", w, "P2-P1"),
            "u_l2",
        )
        rows.append(_as_row("viscosity contrast 1e10", p))
    rows += maxwell_rows((1e-8, 1e-4, 1e4, 1e8))
    rows += shear_strain_rows(quick)
    rows += [_as_row("time step 20x the Courant step", p) for p in F.courant_20(quick)]
    rows.append(migrate_row())
    fb = sum(
        r.get("fallbacks", 0)
        for r in rows
        if str(r.get("setting", {}).get("weights", ""))[-2:] in ("+c", "+m")
    )
    return rows, fb
