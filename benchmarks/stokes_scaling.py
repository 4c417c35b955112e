"""Stokes scaling: one solve at several sizes on 1 and 2 ranks, growth laws, projection.

Usage: ``python benchmarks/stokes_scaling.py [--quick] [--ranks 1 2] [--contrast 1e4]``
(serially: the script launches every measurement as its own ``mpiexec -n r`` child, so
that each peak resident set size belongs to one solve).

The problem is the multi-sinker of ``benchmarks/stokes.py``
(:func:`stokes_cases.multi_sinker`): 8 particle-carried discs (2D, radius 0.05, unit
square of n x n right-diagonal squares) or spheres (3D, radius 0.1, n^3 cubes of 6
tetrahedra) of viscosity ``contrast`` (default 1e4, the plate/weak-zone contrast of the
scenes) and density 1, no slip, 16 random particles per cell, ``moment:1`` weights.
Configurations (``CONFIGS``): MUMPS on the scenes' pair P2-P1 and on P2-P0, the
fieldsplit default of P2-P1 (``schur="cell_mean"``, GMRES + GAMG velocity solve), and the
augmented Lagrangian of P2-P0 with a Cholesky (``al``) and a CG + GAMG (``al_gamg``,
``al_gamma`` = 10) velocity solve.

Each child measures, per rank: the resident set size after the imports, after the mesh
and swarm are built, and its peak (``VmHWM``, reset through ``/proc/self/clear_refs``
before the solver is built) over the solver's construction and two solves; the wall and
CPU time of each solve (assembly, set-up and factorisation included; the second is what
a time step costs) and of one assembly; the Krylov iterations. The parent fits
``t ~ N^a`` and ``mem ~ N^b`` (N the unknowns, before boundary conditions) on the three
largest sizes of each configuration and projects the shear-band ``paper`` size (1024 x
256 crossed squares, P2-P1) and a 3D subduction box (288 x 48 x 48 cubes of 6
tetrahedra) onto nodes of ``--cores-per-node`` cores and ``--node-gib`` GiB
(:func:`project`, whose docstring states the assumptions).

``--quick`` (2D 8 and 16, 3D 3 and 4 cells per side; a few minutes) checks the pipeline;
its sizes are far too small for the projection to mean anything.

Prints a table, then as the last line one JSON object: ``runs`` (every measurement),
``fits`` (configuration -> ranks -> exponents), ``parallel`` (1 -> 2 ranks at the
largest common size), ``projection`` and ``targets``. Findings: ``docs/theory_stokes.md``
("Scaling").
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
CONFIGS = {
    # name: (element pair, StokesSolver keyword arguments)
    "mumps_p2p1": ("P2-P1", {"solver": "direct"}),
    "fieldsplit_p2p1": ("P2-P1", {"schur": "cell_mean"}),
    "al_p2p1": ("P2-P1", {"schur": "al"}),
    "mumps_p2p0": ("P2-P0", {"solver": "direct"}),
    "al_p2p0": ("P2-P0", {"schur": "al"}),
    "al_gamg_p2p0": ("P2-P0", {"schur": "al", "al_velocity": "gamg", "al_gamma": 10.0}),
}
# sizes (cells per side) by dimension and configuration; the P2-P1 fieldsplit solve
# takes 38 s at 32^2 here (118 outer iterations), so it stops there
SIZES = {
    "full": {
        2: {"fieldsplit_p2p1": (8, 16, 32), "*": (16, 32, 64, 128)},
        3: {"fieldsplit_p2p1": (3, 4, 6), "al_gamg_p2p0": (4, 6, 8), "*": (4, 6, 8, 10)},
    },
    "quick": {
        2: {"fieldsplit_p2p1": (8,), "*": (8, 16)},
        3: {"fieldsplit_p2p1": (3,), "*": (3, 4)},
    },
}
# 2 ranks of an iterative solver on this 2-core machine, shared and oversubscribed, wait
# in every reduction for the other rank to be scheduled (n = 8, P2-P1 fieldsplit: 0.7 s
# on 1 rank, over 2 min on 2): the full run takes them at the smallest sizes only
TWO_RANK_SIZES = {
    "fieldsplit_p2p1": {2: (8,), 3: (3,)},
    "al_gamg_p2p0": {2: (16,), 3: (4,)},
}
# the targets of the projection: (dim, mesh) -> element pair -> unknowns (dof_count)
TARGETS = {
    "shear_bands_paper_2d": {"dim": 2, "cells": (1024, 256), "mesh": "crossed"},
    "subduction_3d": {"dim": 3, "cells": (288, 48, 48), "mesh": "box6"},
}


# ------------------------------------------------------------------ counting and fitting
def dof_count(cells: tuple, mesh: str, pair: str) -> int:
    """Unknowns (velocity + pressure, before boundary conditions) of a structured mesh.

    Never communicates.

    Args:
        cells: Squares or cubes per direction, ``(nx, ny)`` or ``(nx, ny, nz)``.
        mesh: ``"right"`` (DOLFINx's right-diagonal squares, 2 triangles each),
            ``"crossed"`` (4 triangles per square around a centre vertex) or ``"box6"``
            (DOLFINx's ``create_box``: 6 tetrahedra per cube).
        pair: ``"P2-P1"`` or ``"P2-P0"``.

    Returns:
        ``gdim * (vertices + edges) + (vertices or cells)``.
    """
    if pair not in ("P2-P1", "P2-P0"):
        raise ValueError(f"pair={pair!r}: expected 'P2-P1' or 'P2-P0'")
    if mesh in ("right", "crossed"):
        if len(cells) != 2:
            raise ValueError(f"cells={cells!r}: a {mesh!r} mesh needs (nx, ny)")
        nx, ny = cells
        axis = nx * (ny + 1) + (nx + 1) * ny
        if mesh == "right":
            nv, ne, nc = (nx + 1) * (ny + 1), axis + nx * ny, 2 * nx * ny
        else:
            nv, ne, nc = (nx + 1) * (ny + 1) + nx * ny, axis + 4 * nx * ny, 4 * nx * ny
        d = 2
    elif mesh == "box6":
        if len(cells) != 3:
            raise ValueError(f"cells={cells!r}: a 'box6' mesh needs (nx, ny, nz)")
        nx, ny, nz = cells
        nv = (nx + 1) * (ny + 1) * (nz + 1)
        axis = nx * (ny + 1) * (nz + 1) + (nx + 1) * ny * (nz + 1) + (nx + 1) * (ny + 1) * nz
        faces = nx * ny * (nz + 1) + nx * (ny + 1) * nz + (nx + 1) * ny * nz
        ne, nc, d = axis + faces + nx * ny * nz, 6 * nx * ny * nz, 3
    else:
        raise ValueError(f"mesh={mesh!r}: expected 'right', 'crossed' or 'box6'")
    return d * (nv + ne) + (nv if pair == "P2-P1" else nc)


def power_fit(n: list, y: list) -> dict:
    """Least-squares fit ``y = c N^a`` in log-log coordinates. Never communicates.

    Args:
        n: Sizes (> 0), at least two distinct.
        y: Values (> 0), one per size.

    Returns:
        ``exponent`` a, ``prefactor`` c and ``max_log_misfit`` (largest
        ``|log10(y / (c N^a))|``).
    """
    if len(n) != len(y) or len(set(n)) < 2:
        raise ValueError(f"power_fit needs two distinct sizes, got n={n!r}, y={y!r}")
    if min(n) <= 0 or min(y) <= 0:
        raise ValueError(f"power_fit needs positive data, got n={n!r}, y={y!r}")
    lx = [math.log(v) for v in n]
    ly = [math.log(v) for v in y]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    a = sum((u - mx) * (v - my) for u, v in zip(lx, ly)) / sum((u - mx) ** 2 for u in lx)
    c = math.exp(my - a * mx)
    mis = max(abs(v - (math.log(c) + a * u)) for u, v in zip(lx, ly)) / math.log(10)
    return {"exponent": a, "prefactor": c, "max_log_misfit": mis}


# ------------------------------------------------------------------ one measurement (child)
def _status_kb(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {key}")


def _reset_peak() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0); False where that is refused."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        return False
    return _status_kb("VmHWM") <= _status_kb("VmRSS") + 64


def measure(spec: dict) -> dict | None:
    """One configuration at one size under the current MPI communicator. Collective.

    Args:
        spec: ``config`` (a key of :data:`CONFIGS`), ``dim``, ``n``, ``contrast``.

    Returns:
        On rank 0 the measurement (sizes, iterations, times, per-rank memory in bytes),
        elsewhere None.
    """
    from mpi4py import MPI

    import dolfinx
    import numpy as np

    sys.path.insert(0, str(HERE))
    import stokes_cases as cases

    from mpic_fenicsx import Swarm
    from mpic_fenicsx.solvers.bcs import no_slip
    from mpic_fenicsx.solvers.stokes import StokesSolver

    comm = MPI.COMM_WORLD
    pair, kw = CONFIGS[spec["config"]]
    dim, n, contrast = int(spec["dim"]), int(spec["n"]), float(spec["contrast"])
    radius = 0.05 if dim == 2 else 0.1
    kb0 = _status_kb("VmRSS")
    if dim == 3:
        msh = dolfinx.mesh.create_unit_cube(comm, n, n, n)
    else:
        msh = dolfinx.mesh.create_unit_square(comm, n, n)
    sw = Swarm.fill(msh, 16, seed=1)
    sw.set_weights("moment:1")
    c = cases.sinker_centres(8, dim=dim)
    d2 = np.min(np.sum((sw.x[:, None, :dim] - c[None]) ** 2, axis=2), axis=1)
    inside = d2 < radius**2
    sw.add_field("eta_eff")
    sw.fields["eta_eff"][:] = np.where(inside, contrast, 1.0)
    sw.add_field("rho")
    sw.fields["rho"][:] = inside.astype(float)
    kb_swarm = _status_kb("VmRSS")
    hwm_swarm = _status_kb("VmHWM")
    reset = _reset_peak()
    opts = {"ksp_max_it": 500, "ksp_rtol": 1e-8} if kw.get("solver") != "direct" else None
    st = StokesSolver(sw, [no_slip("all")], elements=pair, petsc_options=opts, **kw)
    out = {**spec, "ranks": comm.size, "elements": pair, "dofs": st.constraint.layout.n_global}
    out["particles"] = sw.num_global
    walls, cpus, its, err = [], [], [], None
    try:
        for _ in range(2):
            comm.barrier()
            t0, c0 = time.perf_counter(), time.process_time()
            info = st.solve()
            walls.append(comm.allreduce(time.perf_counter() - t0, op=MPI.MAX))
            cpus.append(comm.allreduce(time.process_time() - c0, op=MPI.MAX))
            its.append(int(info["ksp_iterations"]))
        out["inner_iterations"] = int(info.get("inner_iterations", 0))
        out["true_residual"] = float(info["true_residual"])
    except RuntimeError as e:  # raised on every rank (the solver agrees on failures)
        err = str(e)[:300]
    comm.barrier()
    t0 = time.perf_counter()
    st.assemble()
    t_asm = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    kb = comm.gather([kb0, kb_swarm, hwm_swarm, _status_kb("VmHWM")], root=0)
    if comm.rank:
        return None
    b = 1024
    out.update(
        converged=err is None,
        error=err,
        iterations=its,
        wall_s=walls,
        cpu_s=cpus,
        assembly_s=t_asm,
        peak_reset=reset,
        # per rank: bytes above the post-import RSS (mesh + swarm + solver), of the solver
        # alone (peak over construction and solves above the RSS with the swarm built)
        mem_total_b=[(max(h0, h1) - k0) * b for k0, _, h0, h1 in kb],
        mem_solver_b=[(h1 - ks) * b for _, ks, _, h1 in kb],
        mem_swarm_b=[(ks - k0) * b for k0, ks, _, _ in kb],
    )
    return out


# ------------------------------------------------------------------ driver (parent)
def run_child(spec: dict, ranks: int, timeout: float) -> dict:
    """Run :func:`measure` under ``mpiexec -n ranks`` and parse its JSON. Never communicates."""
    mpiexec = str(Path(sys.executable).with_name("mpiexec"))
    cmd = [mpiexec, "-n", str(ranks), sys.executable, "-m", "mpi4py", str(Path(__file__))]
    cmd += ["--child", json.dumps(spec)]
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    load = os.getloadavg()[0]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {**spec, "ranks": ranks, "converged": False, "error": f"timeout {timeout} s"}
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode or not lines:
        tail = (p.stderr or p.stdout)[-300:]
        return {**spec, "ranks": ranks, "converged": False, "error": f"rc {p.returncode}: {tail}"}
    return {**json.loads(lines[-1]), "load_before": load}


def fits(runs: list) -> dict:
    """Growth exponents per configuration and rank count (three largest converged sizes)."""
    out: dict = {}
    for cfg, dim, r in sorted({(x["config"], x["dim"], x["ranks"]) for x in runs}):
        ok = sorted(
            (
                x
                for x in runs
                if (x["config"], x["dim"], x["ranks"]) == (cfg, dim, r) and x["converged"]
            ),
            key=lambda x: x["dofs"],
        )[-3:]
        if len(ok) < 2:
            continue
        n = [x["dofs"] for x in ok]
        f = {
            "sizes": [x["n"] for x in ok],
            "dofs": n,
            "time": power_fit(n, [x["wall_s"][-1] for x in ok]),
            "cpu_time": power_fit(n, [x["cpu_s"][-1] for x in ok]),
            # at least one byte, as for the solver memory: a process that already holds
            # freed pages can measure 0 beyond its post-import RSS
            "memory_total": power_fit(n, [max(sum(x["mem_total_b"]), 1) for x in ok]),
            "memory_solver": power_fit(n, [max(sum(x["mem_solver_b"]), 1) for x in ok]),
            "iterations": power_fit(n, [max(x["iterations"][-1], 1) for x in ok]),
            # the local exponents between the two largest sizes (the fixed costs of the
            # small sizes pull the three-point fit down)
            "last_pair": {
                "cpu_time": power_fit(n[-2:], [x["cpu_s"][-1] for x in ok[-2:]])["exponent"],
                "memory_total": power_fit(n[-2:], [max(sum(x["mem_total_b"]), 1) for x in ok[-2:]])[
                    "exponent"
                ],
            },
            "largest": ok[-1],
        }
        out.setdefault(f"{cfg}/{dim}d", {})[str(r)] = f
    return out


DIRECT = ("mumps_p2p1", "al_p2p1", "mumps_p2p0", "al_p2p0")  # a factorisation sets their growth


def project(
    fit: dict,
    n_target: int,
    cores: int,
    node_gib: float,
    eff2: float,
    law: str = "measured",
    direct: bool = True,
    dim: int = 2,
) -> dict:
    """Time per solve and nodes for ``n_target`` unknowns from a 1-rank fit. Never communicates.

    Assumptions: from the largest measured size, the CPU time of the repeated solve
    (which the load of a shared machine does not inflate as it does the wall time) and
    the resident memory grow by

    * ``law="measured"``: the local exponents between the two largest sizes (time, and
      the total memory: mesh, swarm, solver), at least 1 (below 1 they are the fixed
      costs of small sizes, which no larger problem repeats);
    * ``law="asymptotic"``: nested dissection for a factorisation (``direct``: time
      ``N^1.5`` and solver memory ``N log N`` in 2D, ``N^2`` and ``N^(4/3)`` in 3D), else
      an optimal multigrid (time ``N`` times the iterations, fitted, and solver memory
      ``N``); mesh and swarm memory ``N``.

    Memory is spread over the ranks with no more overhead than measured from 1 to 2
    ranks; 80 % of a node's memory is usable; the time on P cores is ``t_1 / P``
    (``ideal``) or ``t_1 / (P e^{log2 P})`` with ``e`` the measured 1 -> 2 rank
    efficiency held for every doubling (``measured_efficiency``).

    Args:
        fit: One entry of :func:`fits` (1 rank), with ``largest`` and the exponents.
        n_target: Unknowns of the target problem.
        cores: Cores per node.
        node_gib: Memory per node [GiB].
        eff2: Parallel efficiency measured from 1 to 2 ranks in CPU time (clipped to
            (0, 1]; MPICH polls while it waits, so waiting counts as CPU time).
        law: ``"measured"`` or ``"asymptotic"``.
        direct: Whether the solver's cost is that of a factorisation (``law="asymptotic"``).
        dim: Space dimension (``law="asymptotic"``).

    Returns:
        Projected 1-core time, memory, nodes needed by memory, the time per solve on
        those nodes under both scaling assumptions, and the nodes for a one-minute solve
        under ideal scaling.
    """
    if law not in ("measured", "asymptotic"):
        raise ValueError(f"law={law!r}: expected 'measured' or 'asymptotic'")
    big = fit["largest"]
    n0 = big["dofs"]
    s = n_target / n0
    # iterations that fall with the size at the small sizes measured are not projected to
    # fall further
    its = big["iterations"][-1] * s ** max(fit["iterations"]["exponent"], 0.0)
    t0, m_swarm, m_solver = big["cpu_s"][-1], sum(big["mem_swarm_b"]), sum(big["mem_solver_b"])
    if law == "measured":
        t1 = t0 * s ** max(fit["last_pair"]["cpu_time"], 1.0)
        mem = max(sum(big["mem_total_b"]), 1) * s ** max(fit["last_pair"]["memory_total"], 1.0)
    elif direct:
        t1 = t0 * s ** (1.5 if dim == 2 else 2.0)
        grow = s * math.log(n_target) / math.log(n0) if dim == 2 else s ** (4 / 3)
        mem = m_swarm * s + m_solver * grow
    else:
        t1 = t0 * s * its / big["iterations"][-1]
        mem = (m_swarm + m_solver) * s
    nodes = max(1, math.ceil(mem / (0.8 * node_gib * 2**30)))
    p = nodes * cores
    e = min(max(eff2, 1e-3), 1.0)
    return {
        "law": law,
        "unknowns": n_target,
        "extrapolation_factor": s,
        "time_1core_s": t1,
        "memory_gib": mem / 2**30,
        "nodes_by_memory": nodes,
        "cores": p,
        "time_ideal_s": t1 / p,
        "time_measured_efficiency_s": t1 / (p * e ** math.log2(p)),
        "efficiency_per_doubling": e,
        # nodes for one solve per minute if the time scaled ideally (and memory fits)
        "nodes_for_60s_ideal": max(nodes, math.ceil(t1 / (60.0 * cores))),
        "iterations": its,
    }


def _row(x: dict) -> None:
    cfg, dim, n, r = x["config"], x["dim"], x["n"], x["ranks"]
    if not x["converged"]:
        print(f"{cfg:>16} {dim:2d} {n:4d} {r:2d} failed: {x['error'][:120]}", flush=True)
        return
    w, d = x["wall_s"][-1], x["dofs"]
    print(
        f"{cfg:>16} {dim:2d} {n:4d} {r:2d} {d:8d} {x['iterations'][-1]:5d} "
        f"{w:9.3f} {x['cpu_s'][-1]:8.3f} {1e6 * x['cpu_s'][-1] / d:10.1f} "
        f"{sum(x['mem_total_b']) / d:7.0f} {sum(x['mem_solver_b']) / d:12.0f} "
        f"{x.get('load_before', 0.0):5.2f}",
        flush=True,
    )


def _sizes(mode: str, dim: int, cfg: str) -> tuple:
    table = SIZES[mode][dim]
    return table.get(cfg, table["*"])


def main(argv=None) -> dict:
    """Measure, fit, project; print the table and the JSON line. Never communicates."""
    ap = argparse.ArgumentParser(description="Stokes solve scaling and projection")
    ap.add_argument("--quick", action="store_true", help="CI sizes (2D 8, 16; 3D 3, 4)")
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--contrast", type=float, default=1e4)
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--dims", type=int, nargs="+", default=[2, 3], choices=[2, 3])
    ap.add_argument("--cores-per-node", type=int, default=16)
    ap.add_argument("--node-gib", type=float, default=128.0)
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per child")
    ap.add_argument(
        "--runs",
        default="output/stokes_scaling/runs.jsonl",
        help="every measurement is appended here as one JSON line",
    )
    ap.add_argument(
        "--from-runs", action="store_true", help="fit and project the --runs file, measure nothing"
    )
    ap.add_argument(
        "--resume", action="store_true", help="keep the --runs file and measure what it lacks"
    )
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        res = measure(json.loads(args.child))
        if res is not None:
            print(json.dumps(res), flush=True)
        return res or {}
    if int(os.environ.get("PMI_SIZE", os.environ.get("OMPI_COMM_WORLD_SIZE", "1"))) > 1:
        raise SystemExit("run stokes_scaling.py serially: it starts its own mpiexec children")
    if not (args.contrast >= 1 and math.isfinite(args.contrast)):
        raise SystemExit(f"--contrast {args.contrast!r}: expected a finite number >= 1")
    if min(args.ranks) < 1:
        raise SystemExit(f"--ranks {args.ranks!r}: expected positive rank counts")
    mode = "quick" if args.quick else "full"
    log = Path(args.runs)
    runs = []
    if args.from_runs or args.resume:
        runs = [json.loads(ln) for ln in log.read_text().splitlines() if ln.strip()]
    else:
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text("")
    done = {(x["config"], x["dim"], x["n"], x["ranks"]) for x in runs}
    hdr = f"{'config':>16} {'d':>2} {'n':>4} {'r':>2} {'dofs':>8} {'its':>5} {'wall [s]':>9}"
    print(hdr + f" {'cpu [s]':>8} {'cpu us/dof':>10} {'B/dof':>7} {'solver B/dof':>12} {'load':>5}")
    for x in runs:
        _row(x)
    todo = [
        ({"config": cfg, "dim": dim, "n": n, "contrast": args.contrast}, r)
        for dim in args.dims
        for cfg in args.configs
        for n in _sizes(mode, dim, cfg)
        for r in args.ranks
        if (cfg, dim, n, r) not in done
        and (r == 1 or args.quick or n in TWO_RANK_SIZES.get(cfg, {}).get(dim, (n,)))
    ]
    for spec, r in todo if not args.from_runs else []:
        x = run_child(spec, r, args.timeout)
        runs.append(x)
        with log.open("a") as f:
            f.write(json.dumps(x) + "\n")
        _row(x)
    fit = fits(runs)
    par = {}
    for key, by_r in fit.items():
        if "1" in by_r and "2" in by_r:
            a, b = by_r["1"]["largest"], by_r["2"]["largest"]
            if a["dofs"] == b["dofs"]:
                par[key] = {
                    "dofs": a["dofs"],
                    "speedup_wall": a["wall_s"][-1] / b["wall_s"][-1],
                    "efficiency_wall": a["wall_s"][-1] / (2 * b["wall_s"][-1]),
                    "efficiency": a["cpu_s"][-1] / (2 * b["cpu_s"][-1]),
                    "memory_ratio_2_over_1": sum(b["mem_total_b"]) / sum(a["mem_total_b"]),
                    "memory_max_rank_over_mean": max(b["mem_total_b"])
                    / (sum(b["mem_total_b"]) / 2),
                }
    targets = {
        name: {
            **t,
            "unknowns": {
                pair: dof_count(t["cells"], t["mesh"], pair) for pair in ("P2-P1", "P2-P0")
            },
        }
        for name, t in TARGETS.items()
    }
    proj: dict = {}
    for key, by_r in fit.items():
        if "1" not in by_r:
            continue
        cfg, dim = key.split("/")
        for name, t in targets.items():
            if f"{t['dim']}d" != dim:
                continue
            n_t = t["unknowns"][CONFIGS[cfg][0]]
            eff = par.get(key, {}).get("efficiency", 1.0)
            for law in ("measured", "asymptotic"):
                proj.setdefault(name, {}).setdefault(law, {})[cfg] = project(
                    by_r["1"],
                    n_t,
                    args.cores_per_node,
                    args.node_gib,
                    eff,
                    law=law,
                    direct=cfg in DIRECT,
                    dim=t["dim"],
                )
    print("== growth laws (1 rank, three largest sizes): time ~ N^a, memory ~ N^b, its ~ N^c")
    for key, by_r in fit.items():
        for r, f in by_r.items():
            print(
                f"{key:>20} r={r}: a = {f['time']['exponent']:.2f} (cpu "
                f"{f['cpu_time']['exponent']:.2f}), b = {f['memory_total']['exponent']:.2f} "
                f"(solver {f['memory_solver']['exponent']:.2f}), c = "
                f"{f['iterations']['exponent']:.2f}"
            )
    print(f"== projection ({args.cores_per_node} cores, {args.node_gib:g} GiB per node)")
    for name, by_law in proj.items():
        for cfg, p in ((c, p) for lw in by_law.values() for c, p in lw.items()):
            print(
                f"{name:>20} {p['law']:>10} {cfg:>15}: N = {p['unknowns']:.3g}, "
                f"{p['memory_gib']:.3g} GiB, "
                f"{p['nodes_by_memory']} node(s), 1 core {p['time_1core_s']:.3g} s, on the nodes "
                f"{p['time_ideal_s']:.3g} s (ideal) / {p['time_measured_efficiency_s']:.3g} s"
            )
    res = {
        "contrast": args.contrast,
        "quick": args.quick,
        "cores_per_node": args.cores_per_node,
        "node_gib": args.node_gib,
        "targets": targets,
        "fits": {
            k: {r: {kk: vv for kk, vv in f.items() if kk != "largest"} for r, f in v.items()}
            for k, v in fit.items()
        },
        "parallel": par,
        "projection": proj,
        "runs": runs,
    }
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
