"""Plain against Anderson-accelerated Picard iterations on the two geodynamic scenes.

For each scene (``demos/subduction.py`` cases f and b, ``demos/shear_bands.py``), size
and Picard tolerance, the scene is built as its demo builds it and advanced the same
number of steps with ``TimeLoop(picard_acceleration="none")`` and with
``"anderson"`` at depths 2 and 5 (MUMPS, the demos' solver). Per run: Picard
iterations per step (mean, max), steps that ended at the iteration cap, wall time
(ratio to the plain run of the same row, measured in this process) and
``max|u - u_plain| / max|u_plain|`` at the end (both stop at the same change of the
solution, so they differ by about the tolerance over one minus the contraction).

Usage::

    python benchmarks/picard_acceleration.py [--quick] [--steps N] [--rtols 1e-2,1e-3]

``--quick``: subduction ``small`` and shear bands ``tiny``, 4 steps. Default:
subduction ``medium`` (cases f and b) and shear bands ``small``, 8 steps, caps 8 and 15
(the demos') at 1e-2 and 40 at 1e-3. The last line of stdout is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

from mpi4py import MPI

import numpy as np
from loader import load_demo

MODES = (("none", 0), ("anderson", 2), ("anderson", 5))


def _subduction_loop(comm, size: str, case: str, rtol: float, cap: int, mode: str, depth: int):
    mod = load_demo("subduction")
    argv = ["--size", size, "--case", case, "--picard-rtol", str(rtol)]
    argv += ["--picard-max-it", str(cap), "--picard-acceleration", mode]
    argv += ["--anderson-depth", str(max(depth, 1))]
    args = mod.parse(argv)
    scene = mod.Scene(comm, dict(mod.SIZES[size]), mod.case_parameters(case), args, None)
    return scene.loop


def _shear_bands_loop(comm, size: str, rtol: float, cap: int, mode: str, depth: int):
    mod = load_demo("shear_bands")
    argv = ["--size", size, "--picard-rtol", str(rtol), "--picard-max-it", str(cap)]
    argv += ["--picard-acceleration", mode, "--anderson-depth", str(max(depth, 1))]
    args = mod.parse(argv)
    cfg = dict(mod.SIZES[size])
    mesh = mod.make_mesh(comm, cfg)
    sw, rheology, _ = mod.build_scene(mesh, args, cfg, mod.LX / cfg["nx"])
    return mod.make_loop(mod.make_solver(sw, cfg), rheology, args, cfg)


def _gmax(comm, a: np.ndarray) -> float:
    return comm.allreduce(float(np.abs(a).max()) if a.size else 0.0, op=MPI.MAX)


def run(comm, build, steps: int) -> dict:
    """Collective. Advance a fresh loop ``steps`` steps; Picard counts, time, end velocity."""
    loop = build()
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # capped steps are counted
        recs = [loop.step() for _ in range(steps)]
    wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    its = [int(r["picard_iterations"]) for r in recs]
    return {
        "picard_iterations": its,
        "picard_mean": float(np.mean(its)),
        "picard_max": int(max(its)),
        "capped_steps": int(sum(not r["picard_converged"] for r in recs)),
        "wall_s": wall,
        "u": loop.solver.u.x.array.copy(),
    }


def main(argv=None) -> dict:
    """Collective. Run the table; print it and (rank 0) the JSON line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--rtols", default="1e-2,1e-3")
    a = ap.parse_args(argv)
    comm = MPI.COMM_WORLD
    steps = a.steps or (4 if a.quick else 8)
    sub_size, sb_size = ("small", "tiny") if a.quick else ("medium", "small")
    scenes = [
        (
            f"subduction {sub_size} f",
            8,
            lambda r, c, m, d: _subduction_loop(comm, sub_size, "f", r, c, m, d),
        ),
        (
            f"subduction {sub_size} b",
            8,
            lambda r, c, m, d: _subduction_loop(comm, sub_size, "b", r, c, m, d),
        ),
        (
            f"shear_bands {sb_size}",
            15,
            lambda r, c, m, d: _shear_bands_loop(comm, sb_size, r, c, m, d),
        ),
    ]
    rows = []
    for name, demo_cap, make in scenes:
        for rtol in (float(x) for x in a.rtols.split(",")):
            cap = demo_cap if rtol >= 1e-2 else 40
            base = None
            for mode, depth in MODES:
                res = run(comm, lambda: make(rtol, cap, mode, depth), steps)
                u = res.pop("u")
                if base is None:
                    base = (res["wall_s"], u, res["picard_mean"])
                scale = _gmax(comm, base[1])
                row = {
                    "scene": name,
                    "rtol": rtol,
                    "cap": cap,
                    "mode": mode if mode == "none" else f"anderson({depth})",
                    **res,
                    "time_vs_plain": res["wall_s"] / base[0],
                    "iterations_vs_plain": res["picard_mean"] / base[2],
                    "du_vs_plain": _gmax(comm, u - base[1]) / scale if scale > 0 else 0.0,
                }
                rows.append(row)
                if comm.rank == 0:
                    print(
                        f"{name:<24} rtol {rtol:<6g} cap {cap:>2} {row['mode']:<12} "
                        f"picard/step {row['picard_mean']:5.2f} (max {row['picard_max']:>2}) "
                        f"capped {row['capped_steps']:>2}/{steps}  {row['wall_s']:7.2f} s "
                        f"({row['time_vs_plain']:.2f}x)  du {row['du_vs_plain']:.1e}",
                        flush=True,
                    )
    out = {"steps": steps, "ranks": comm.size, "quick": a.quick, "rows": rows}
    if comm.rank == 0:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
