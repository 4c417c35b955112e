"""Time-step benchmark: what the particles cost next to the Stokes solve.

Usage: ``[mpiexec -n P] python benchmarks/timestep.py [--quick] [--baseline COMMIT]``

1. **Buoyancy-driven closed box.** P2-P1 Stokes (MUMPS) on an n x n unit square of
   triangles (48 x 48, 36 random particles per triangle; ``--quick``: 24 x 24, the same
   particles per triangle), a dense viscous blob sinking, ``moment:2`` weights,
   population control attached, RK2 advection. Per step: the Stokes solve (assembly
   included), the advection (with relocation, population control and, since the
   relocation agrees on the weight fallbacks, the weights), whatever weights are left
   and the rebuild of the quadrature state (forced after the advection, so that the
   solve times only the solve). ``particle_share`` = (advect + weights + rebuild) /
   step in wall time; ``particle_share_cpu`` the same in process CPU time (on a loaded
   machine the wall times include waiting for a core).
2. **Subduction step** (``demos/subduction.py`` case f, size ``small``; ``tiny`` with
   ``--quick``): the same split from the loop's own records.
3. **Set-up**: ``Swarm.fill`` (12 per cell) + ``set_weights("moment:1")`` with the
   weights computed, against one DOLFINx assembly of P1 elasticity on 16^3 tetrahedra
   (8^3 with ``--quick``); five alternating repeats, the fastest of each.
4. ``evaluate_ms_per_call``: ``swarm.evaluate(sym(grad u))`` on the box, nothing changed.
5. **Flow-transport coupling** (``TimeLoop(coupling=...)``): a sinking blob, the rms
   particle-path error against a run with many more steps, and the wall time, for the
   explicit and the predictor-corrector coupling at several ``dt``.

With ``--baseline COMMIT`` the box loop is also run, in a child process of this job,
on the package as it was at that commit (``git archive``), and
``step_speedup_vs_baseline`` = baseline step time / step time.

Prints a table, then as the last line (rank 0) one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
import warnings
from pathlib import Path

from mpi4py import MPI

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ the box loop
def box_loop(comm, n: int, per_cell: int, steps: int) -> dict:
    """Run the buoyancy-driven box and return per-step means of the split (max over ranks)."""
    import dolfinx
    import ufl

    import mpic_fenicsx as mpic
    from mpic_fenicsx.solvers import StokesSolver, bcs

    msh = dolfinx.mesh.create_unit_square(comm, n, n)
    sw = mpic.Swarm.fill(msh, per_cell, layout="random", seed=1)
    sw.add_field("eta_eff", value=1.0)
    sw.add_field("rho", value=0.0)
    blob = (sw.x[:, 0] - 0.5) ** 2 + (sw.x[:, 1] - 0.6) ** 2 < 0.15**2
    sw.fields["rho"][blob] = 1.0
    sw.fields["eta_eff"][blob] = 10.0
    sw.set_weights("moment:2")
    mpic.PopulationControl(max(4, per_cell // 2), 2 * per_cell, seed=2).attach(sw)
    S = StokesSolver(sw, bcs=[bcs.free_slip("all")], solver="direct")

    def forms():
        """Every swarm form alive (the solver's, wherever it keeps them)."""
        import gc

        return [f for f in gc.get_objects() if isinstance(f, mpic.quadrature.forms.SwarmForm)]

    from mpic_fenicsx.quadrature import weights as qweights

    state = None
    try:
        from mpic_fenicsx.quadrature.state import quadrature_state

        state = quadrature_state(sw)
    except ImportError:  # the baseline has no quadrature state: count binding rebuilds
        from mpic_fenicsx.quadrature import forms as qforms

        counter = {"n": 0}
        orig = qforms._Binding.rebuild

        def counted(self):
            counter["n"] += 1
            return orig(self)

        qforms._Binding.rebuild = counted

    def counts():
        if state is not None:
            return state.rebuilds, state.tabulations
        return counter["n"], -1

    h = 1.0 / n
    rows = []
    warnings.simplefilter("ignore", RuntimeWarning)
    cpu = time.process_time
    for k in range(steps + 1):
        c0 = counts()
        comm.barrier()
        t0, p0 = time.perf_counter(), cpu()
        S.solve()
        t1, p1 = time.perf_counter(), cpu()
        umax = comm.allreduce(float(np.abs(S.u.x.array).max()), op=MPI.MAX)
        dt = 0.5 * h / max(umax, 1e-30)
        sw.advect(S.u, dt, order=2)
        t2, p2 = time.perf_counter(), cpu()
        qweights.physical_weights(sw)
        if k == 0:
            bound = forms()  # found once: the search of the heap is not part of a step
        t3 = time.perf_counter()
        for f in bound:
            f._cpp_object  # the rebuild the next solve would do first
        t4, p4 = time.perf_counter(), cpu()
        c1 = counts()
        if k == 0:
            continue  # JIT, symbolic factorisation
        rows.append(
            {
                "solve": t1 - t0,
                "advect": t2 - t1,
                "weights": t3 - t2,
                "rebuild": t4 - t3,
                "step": t4 - t0,
                "rebuilds": c1[0] - c0[0],
                "tabulations": c1[1] - c0[1],
                "cpu_particles": (p2 - p1) + (p4 - p2),
                "cpu_step": p4 - p0,
            }
        )
    u = ufl.sym(ufl.grad(S.u))
    sw.evaluate(u)
    t0 = time.perf_counter()
    for _ in range(10):
        sw.evaluate(u)
    t_eval = (time.perf_counter() - t0) / 10
    mean = {key: float(np.mean([r[key] for r in rows])) for key in rows[0]}
    red = {key: float(comm.allreduce(v, op=MPI.MAX)) for key, v in mean.items()}
    red["particle_share"] = (red["advect"] + red["weights"] + red["rebuild"]) / red["step"]
    # The same share in process CPU time: on a loaded machine wall times carry the waits
    # for the cores, CPU times do not (they agree on a quiet one).
    red["particle_share_cpu"] = red["cpu_particles"] / red["cpu_step"]
    red["evaluate_ms_per_call"] = 1e3 * float(comm.allreduce(t_eval, op=MPI.MAX))
    red["particles"] = int(sw.num_global)
    red["cells"] = 2 * n * n
    return red


# --------------------------------------------------------------- subduction step
def subduction_step(comm, size: str, steps: int) -> dict:
    """Per-step split of demos/subduction.py case f at a size, from the loop's records."""
    from loader import load_demo

    sub = load_demo("subduction")
    from mpic_fenicsx.quadrature.state import quadrature_state

    args = sub.parse(["--case", "f", "--size", size])
    cfg = dict(sub.SIZES[size])
    cfg["max_steps"] = 10**6
    par = sub.case_parameters("f")
    scene = sub.Scene(comm, cfg, par, args, None)
    loop = scene.loop
    st = quadrature_state(scene.swarm)
    warnings.simplefilter("ignore", RuntimeWarning)
    loop.step()
    rows = []
    for _ in range(steps):
        r0, t0c = st.rebuilds, st.tabulations
        comm.barrier()
        t0 = time.perf_counter()
        rec = loop.step()
        wall = time.perf_counter() - t0
        rows.append(
            {
                "step": wall,
                "solve": rec["time_solve"],
                "advance": rec["time_advance"],
                "advect": rec["time_advect"],
                "population": rec["time_population"],
                "rebuilds": st.rebuilds - r0,
                "tabulations": st.tabulations - t0c,
            }
        )
    loop.close()
    mean = {key: float(np.mean([r[key] for r in rows])) for key in rows[0]}
    red = {key: float(comm.allreduce(v, op=MPI.MAX)) for key, v in mean.items()}
    red["particle_share"] = (red["advect"] + red["population"]) / red["step"]
    red["particles"] = int(scene.swarm.num_global)
    return red


# ---------------------------------------------------------- flow-transport coupling
def coupling_study(
    comm, n: int, per_cell: int, steps: list[int], ref_steps: int, T: float = 20.0
) -> list[dict]:
    """Particle-path error and wall time of a sinking blob, for both couplings.

    The couplings are the explicit and the predictor-corrector one; the error is the rms
    particle-path error against ``ref_steps`` predictor-corrector steps.
    """
    import dolfinx

    import mpic_fenicsx as mpic
    from mpic_fenicsx.solvers import StokesSolver, bcs
    from mpic_fenicsx.solvers.timestepping import TimeLoop

    def run(nsteps, coupling):
        msh = dolfinx.mesh.create_unit_square(comm, n, n)
        sw = mpic.Swarm.fill(msh, per_cell, layout="random", seed=1)
        sw.add_field("eta_eff", value=1.0)
        sw.add_field("rho", value=0.0)
        sw.fields["rho"][:] = np.exp(-((sw.x[:, 0] - 0.5) ** 2 + (sw.x[:, 1] - 0.7) ** 2) / 0.02)
        sw.set_weights("moment:1")
        S = StokesSolver(sw, bcs=[bcs.free_slip("all")], solver="direct")
        loop = TimeLoop(S, None, courant=1e9, dt_max=T / nsteps, coupling=coupling, progress=False)
        comm.barrier()
        t0 = time.perf_counter()
        loop.run(steps=nsteps)
        wall = float(comm.allreduce(time.perf_counter() - t0, op=MPI.MAX))
        ids = np.concatenate(comm.allgather(sw.ids))
        x = np.concatenate(comm.allgather(sw.x))
        return x[np.argsort(ids)], wall

    ref, _ = run(ref_steps, "predictor_corrector")
    rows = []
    for coupling in ("explicit", "predictor_corrector"):
        for k in steps:
            x, wall = run(k, coupling)
            err = float(np.sqrt((np.linalg.norm(x - ref, axis=1) ** 2).mean()))
            rows.append(
                {
                    "coupling": coupling,
                    "steps": k,
                    "dt": T / k,
                    "rms_path_error": err,
                    "wall_s": wall,
                }
            )
    return rows


# -------------------------------------------------------------------------- set-up
def setup_ratio(comm, n: int, repeats: int = 5) -> dict:
    """(fill 12 per cell + moment:1 weights) / one DOLFINx P1 elasticity assembly.

    Both are timed ``repeats`` times, alternately; the fastest of each is used.
    """
    import dolfinx
    import dolfinx.fem.petsc
    import ufl

    import mpic_fenicsx as mpic

    msh = dolfinx.mesh.create_unit_cube(comm, n, n, n)
    V = dolfinx.fem.functionspace(msh, ("Lagrange", 1, (3,)))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)

    def eps(w):
        return ufl.sym(ufl.grad(w))

    a = dolfinx.fem.form(
        2.0 * ufl.inner(eps(u), eps(v)) * ufl.dx + ufl.div(u) * ufl.div(v) * ufl.dx
    )
    dolfinx.fem.petsc.assemble_matrix(a).destroy()  # warm
    # warm, as the assembly is: the compiled modules the fill and the weights use on
    # tetrahedra are loaded once per process (a small mesh; cached on disk)
    small = dolfinx.mesh.create_unit_cube(comm, 2, 2, 2)
    warm = mpic.Swarm.fill(small, 12, layout="random", seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        warm.set_weights("moment:1")
        _ = warm.weights
    del warm

    def assembly() -> tuple[float, float]:
        comm.barrier()
        t0, p0 = time.perf_counter(), time.process_time()
        A = dolfinx.fem.petsc.assemble_matrix(a)
        A.assemble()
        t, p = time.perf_counter() - t0, time.process_time() - p0
        A.destroy()
        return t, p

    def setup() -> tuple[float, float, float, float]:
        comm.barrier()
        t0, p0 = time.perf_counter(), time.process_time()
        sw = mpic.Swarm.fill(msh, 12, layout="random", seed=0)
        t1 = time.perf_counter()
        with warnings.catch_warnings():
            # the fallback count is reported elsewhere, not the point here
            warnings.simplefilter("ignore", RuntimeWarning)
            sw.set_weights("moment:1")
            _ = sw.weights
        t2, p2 = time.perf_counter(), time.process_time()
        return t1 - t0, t2 - t1, t2 - t0, p2 - p0

    # Alternating repeats, the fastest of each (one 10 ms assembly timed once is at the
    # mercy of whatever else the machine does at that moment).
    asm, sets = [], []
    for _ in range(repeats):
        asm.append(assembly())
        sets.append(setup())
    t_asm = min(t for t, _ in asm)
    p_asm = min(p for _, p in asm)
    best = min(sets, key=lambda r: r[2])
    p_set = min(r[3] for r in sets)

    def tm(t: float) -> float:
        return float(comm.allreduce(t, op=MPI.MAX))

    return {
        "fill": tm(best[0]),
        "weights": tm(best[1]),
        "assembly": tm(t_asm),
        "setup_ratio": tm(best[2]) / tm(t_asm),
        "setup_ratio_cpu": tm(p_set) / tm(p_asm),
        "cells": int(6 * n**3),
    }


# ------------------------------------------------------------------------ baseline
def run_baseline(commit: str, n: int, per_cell: int, steps: int, nprocs: int) -> dict | None:
    """Run the box loop on the package at `commit`, in a child process of this job."""
    tmp = Path(tempfile.mkdtemp(prefix="bench_timestep_base_"))
    tar = tmp / "pkg.tar"
    subprocess.run(
        ["git", "-C", str(ROOT), "archive", "-o", str(tar), commit, "mpic_fenicsx"], check=True
    )
    with tarfile.open(tar) as t:
        t.extractall(tmp, filter="data")
    env = dict(os.environ, PYTHONPATH=str(tmp), MPIC_TIMESTEP_CHILD="1")
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--child",
        str(n),
        str(per_cell),
        str(steps),
        str(tmp),
    ]
    if nprocs > 1:
        cmd = [str(Path(sys.executable).parent / "mpiexec"), "-n", str(nprocs), *cmd]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        print(out.stdout[-2000:], out.stderr[-4000:], file=sys.stderr)
        return None
    return json.loads(out.stdout.strip().splitlines()[-1])


def child(argv) -> None:
    """Run the box loop in a baseline checkout and print its JSON (rank 0). Collective.

    Args:
        argv: Mesh size, particles per cell, steps and the package directory that
            ``mpic_fenicsx`` must be imported from.
    """
    n, per_cell, steps, pkg = int(argv[0]), int(argv[1]), int(argv[2]), argv[3]
    import mpic_fenicsx

    if not str(Path(mpic_fenicsx.__file__).resolve()).startswith(str(Path(pkg).resolve())):
        raise RuntimeError(
            f"baseline child imported {mpic_fenicsx.__file__}, not the package in {pkg}"
        )
    res = box_loop(MPI.COMM_WORLD, n, per_cell, steps)
    if MPI.COMM_WORLD.rank == 0:
        print(json.dumps(res))


def main(argv=None) -> dict:
    """Run the box loop, the coupling study, the subduction step and the setup ratio.

    With ``--baseline`` the box loop is also run in that commit. Prints the tables and
    the JSON on rank 0. Collective.
    """
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--baseline", default=None, help="git commit to compare the box loop with")
    p.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        child(a.child)
        return {}
    comm = MPI.COMM_WORLD
    if a.quick:
        # The full run's particles per cell on a coarser mesh: the per-cell costs (moment
        # fits, their fallbacks, population control) are those of the full run.
        n, ppc, steps, sub_size, sub_steps, n_setup = 24, 36, 10, "tiny", 2, 16
    else:
        n, ppc, steps, sub_size, sub_steps, n_setup = 48, 36, 10, "small", 5, 16
    box = box_loop(comm, n, ppc, steps)
    coupling = (
        coupling_study(comm, 10, 12, [6, 12], 48)
        if a.quick
        else coupling_study(comm, 16, 16, [6, 12, 24, 48], 384)
    )
    sub = subduction_step(comm, sub_size, sub_steps)
    setup = setup_ratio(comm, n_setup)
    base = None
    if a.baseline:
        base = run_baseline(a.baseline, n, ppc, steps, comm.size) if comm.rank == 0 else None
        base = comm.bcast(base, root=0)
    result = {
        "box": box,
        "coupling": coupling,
        "subduction": sub,
        "setup": setup,
        "rebuilds_per_step": box["rebuilds"],
        "tabulations_per_step": box["tabulations"],
        "particle_share": box["particle_share"],
        "particle_share_cpu": box["particle_share_cpu"],
        "subduction_particle_share": sub["particle_share"],
        "setup_ratio": setup["setup_ratio"],
        "setup_ratio_cpu": setup["setup_ratio_cpu"],
        "evaluate_ms_per_call": box["evaluate_ms_per_call"],
        "ranks": comm.size,
        "quick": a.quick,
    }
    if base is not None:
        result["baseline"] = {"commit": a.baseline, **base}
        result["step_speedup_vs_baseline"] = base["step"] / box["step"]
    if comm.rank == 0:
        print(f"time-step benchmark, {comm.size} rank(s); seconds per step (max over ranks)")
        print(
            f"{'case':>22} {'particles':>9} {'step':>8} {'solve':>8} {'advect':>8} {'weights':>8} "
            f"{'rebuild':>8} {'share':>6} {'rebuilds':>8} {'tabs':>5}"
        )
        rows = [("box (this code)", box)]
        if base is not None:
            rows.append((f"box ({a.baseline[:10]})", base))
        for name, r in rows:
            print(
                f"{name:>22} {r['particles']:>9} {r['step']:>8.3f} {r['solve']:>8.3f} "
                f"{r['advect']:>8.3f} {r['weights']:>8.3f} {r['rebuild']:>8.3f} "
                f"{r['particle_share']:>6.2f} {r['rebuilds']:>8.1f} {r['tabulations']:>5.1f}"
            )
        print(
            f"{'subduction ' + sub_size:>22} {sub['particles']:>9} {sub['step']:>8.3f} "
            f"{sub['solve']:>8.3f} {sub['advect']:>8.3f} {'':>8} {'':>8} "
            f"{sub['particle_share']:>6.2f} {sub['rebuilds']:>8.1f} {sub['tabulations']:>5.1f}"
        )
        print(
            f"set-up on {setup['cells']} tetrahedra: fill {setup['fill']:.3f} s, moment:1 "
            f"{setup['weights']:.3f} s, assembly {setup['assembly']:.4f} s, ratio "
            f"{setup['setup_ratio']:.2f} (CPU time: {setup['setup_ratio_cpu']:.2f})"
        )
        print(f"evaluate: {box['evaluate_ms_per_call']:.2f} ms per call")
        print("flow-transport coupling, sinking blob (rms particle-path error against a fine run):")
        print(f"{'coupling':>20} {'steps':>6} {'dt':>8} {'error':>10} {'wall s':>8}")
        for r in coupling:
            print(
                f"{r['coupling']:>20} {r['steps']:>6} {r['dt']:>8.3f} {r['rms_path_error']:>10.3e} "
                f"{r['wall_s']:>8.2f}"
            )
        if base is not None:
            print(f"step speed-up vs {a.baseline}: {result['step_speedup_vs_baseline']:.2f}")
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
