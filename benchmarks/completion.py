"""Moment completion: what exact weights everywhere buy, and what they cost.

Usage: ``[mpiexec -n P] python benchmarks/completion.py [--quick]``

1. **Stratified box at rest.** P2-P1 Stokes (MUMPS) in a closed unit box, density
   constant in horizontal layers that follow the mesh rows (``rho = floor(L y) / L``,
   L = 4), free slip everywhere. The buoyancy is then the gradient of a continuous
   piecewise-linear pressure, which P1 holds: with exact integration the discrete
   velocity is zero, and the velocity that appears measures the quadrature error
   alone. For random particles (8 to 36 per triangle) and the weights ``volume``,
   ``moment:1``, ``moment:2`` and ``moment:2`` with moment completion
   (``PopulationControl(..., complete_moments="add")`` and ``"move"``): the spurious
   rms velocity, the ``moment:k`` fallback cells, the particles completion added or
   moved (and how far, in cell sizes h), and the time of weights plus completion.
2. **Buoyancy-driven box in time** (the box of ``benchmarks/timestep.py``, 36 per
   triangle, RK2, population control, ``moment:2``): fallbacks per step, particles
   added per step and in total, and the step time, without and with completion.

Prints tables, then as the last line (rank 0) one JSON object with the key
``moment_fallbacks_exact_mode`` (global fallback cells over every run with completion;
0 is the goal).
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

from mpi4py import MPI

import numpy as np

LAYERS = 4


def _swarm(comm, n: int, ppc: int, seed: int = 1):
    import dolfinx

    import mpic_fenicsx as mpic

    msh = dolfinx.mesh.create_unit_square(comm, n, n)
    sw = mpic.Swarm.fill(msh, ppc, layout="random", seed=seed)
    sw.add_field("eta_eff", value=1.0)
    sw.add_field("rho", value=0.0)
    return mpic, sw


def rest(comm, n: int, ppc: int, scheme: str, complete: str | None) -> dict:
    """Spurious rms velocity of the stratified box at rest."""
    from mpic_fenicsx.quadrature import weights as qweights
    from mpic_fenicsx.solvers import StokesSolver, bcs

    mpic, sw = _swarm(comm, n, ppc)
    sw.fields["rho"][:] = np.floor(LAYERS * sw.x[:, 1] * (1.0 - 1e-12)) / LAYERS
    comm.barrier()
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sw.set_weights(scheme)
        added = 0
        ids0, x0 = sw.ids.copy(), sw.x.copy()
        if complete:
            added = mpic.PopulationControl(1, 10**5, seed=3, complete_moments=complete).apply(sw)[
                "completed"
            ]
        _ = qweights.physical_weights(sw)
    t_w = time.perf_counter() - t0
    # how far completion moved particles (mode "move"), in cell sizes
    old = np.isin(sw.ids, ids0)
    o = np.argsort(ids0)
    prev = x0[o][np.searchsorted(ids0[o], sw.ids[old])]
    disp = np.linalg.norm(sw.x[old] - prev, axis=1) * n
    moved = disp > 0
    dmax = float(comm.allreduce(float(disp.max()) if len(disp) else 0.0, op=MPI.MAX))
    nmov = int(comm.allreduce(int(moved.sum())))
    dmean = float(comm.allreduce(float(disp[moved].sum()))) / max(nmov, 1)
    fb = int(
        comm.allreduce(
            int(sw._attached.get("weight_fallbacks", 0)) if scheme.startswith("moment") else 0
        )
    )
    S = StokesSolver(sw, bcs=[bcs.free_slip("all")], solver="direct")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        S.solve()
    import dolfinx
    import ufl

    u = S.u
    vrms = float(
        np.sqrt(
            comm.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(ufl.inner(u, u) * ufl.dx)))
        )
    )
    return {
        "ppc": ppc,
        "scheme": scheme + (f" + {complete}" if complete else ""),
        "vrms": vrms,
        "fallbacks": fb,
        "completed": int(comm.allreduce(int(added))),
        "particles": int(sw.num_global),
        "moved": nmov,
        "moved_mean_h": dmean,
        "moved_max_h": dmax,
        "weights_s": float(comm.allreduce(t_w, op=MPI.MAX)),
    }


def in_time(comm, n: int, ppc: int, steps: int, complete: str | None) -> dict:
    """Fallbacks, added particles and step time of the buoyancy-driven box."""
    from mpic_fenicsx.solvers import StokesSolver, bcs

    mpic, sw = _swarm(comm, n, ppc)
    blob = (sw.x[:, 0] - 0.5) ** 2 + (sw.x[:, 1] - 0.6) ** 2 < 0.15**2
    sw.fields["rho"][blob] = 1.0
    sw.fields["eta_eff"][blob] = 10.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sw.set_weights("moment:2")
        pc = mpic.PopulationControl(
            max(4, ppc // 2), 2 * ppc, seed=2, complete_moments=complete
        ).attach(sw)
        S = StokesSolver(sw, bcs=[bcs.free_slip("all")], solver="direct")
        fallbacks, added, times = [], [], []
        for k in range(steps + 1):
            comm.barrier()
            t0 = time.perf_counter()
            S.solve()
            umax = comm.allreduce(float(np.abs(S.u.x.array).max()), op=MPI.MAX)
            before = pc.totals["completed"]
            sw.advect(S.u, 0.5 / n / max(umax, 1e-30), order=2)
            times.append(time.perf_counter() - t0)
            added.append(pc.totals["completed"] - before)
            fallbacks.append(int(comm.allreduce(int(sw._attached.get("weight_fallbacks", 0)))))
    return {
        "complete": complete,
        "fallbacks_per_step": fallbacks[1:],
        "added_per_step": added[1:],
        "added_total": int(pc.totals["completed"]),
        "particles": int(sw.num_global),
        "step_s": float(comm.allreduce(float(np.mean(times[1:])), op=MPI.MAX)),
    }


def main(argv=None) -> dict:
    """Run the benchmark, print its table and the JSON result on rank 0. Collective."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    a = p.parse_args(argv)
    comm = MPI.COMM_WORLD
    n, ppcs, nt, steps = (8, [8, 16], 16, 3) if a.quick else (16, [8, 12, 24, 36], 32, 8)
    rows = []
    for ppc in ppcs:
        for scheme, complete in (
            ("volume", None),
            ("moment:1", None),
            ("moment:2", None),
            ("moment:2", "add"),
            ("moment:2", "move"),
        ):
            rows.append(rest(comm, n, ppc, scheme, complete))
    timed = [in_time(comm, nt, 36, steps, c) for c in (None, "add", "move")]
    exact_fb = sum(r["fallbacks"] for r in rows if r["scheme"].endswith(("add", "move")))
    exact_fb += sum(sum(t["fallbacks_per_step"]) for t in timed if t["complete"])
    result = {
        "rest": rows,
        "in_time": timed,
        "moment_fallbacks_exact_mode": int(exact_fb),
        "ranks": comm.size,
        "quick": a.quick,
    }
    if comm.rank == 0:
        print(
            f"stratified box at rest, {n} x {n} triangles: spurious rms velocity (exact "
            "integration: 0)"
        )
        print(
            f"{'ppc':>4} {'weights':>16} {'v_rms':>10} {'fallbacks':>9} {'completed':>9} "
            f"{'particles':>9} {'moved/h mean':>12} {'max':>6} {'weights s':>9}"
        )
        for r in rows:
            print(
                f"{r['ppc']:>4} {r['scheme']:>16} {r['vrms']:>10.2e} {r['fallbacks']:>9} "
                f"{r['completed']:>9} {r['particles']:>9} {r['moved_mean_h']:>12.3f} "
                f"{r['moved_max_h']:>6.3f} {r['weights_s']:>9.3f}"
            )
        print(f"buoyancy-driven box, {nt} x {nt}, 36 per triangle, moment:2, {steps} steps:")
        for t in timed:
            print(
                f"  completion={t['complete']!s:5}: fallbacks/step {t['fallbacks_per_step']}, "
                f"added/step {t['added_per_step']}, total added {t['added_total']}, "
                f"particles {t['particles']}, step {t['step_s']:.3f} s"
            )
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
