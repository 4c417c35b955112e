"""Nonlinear solvers on the Spiegelman, May & Wilson (2016) brick.

The solvers: Picard (plain and Anderson-mixed), Newton, Picard-then-Newton.

A 120 x 30 km box of incompressible material, shortened from both sides at
``U0 = 2.5 cm/yr`` (``u_x = +U0`` on the left wall, ``-U0`` on the right one, the
vertical velocity free there; free slip at the bottom, a stress-free top). A viscous
layer (``1e21 Pa s``) fills the lowest quarter and a rounded bump of it rises into the
plastic layer at the centre (the weak seed); the upper layer is Drucker-Prager
(cohesion ``C = 1e8 Pa``, friction angle 30 deg, plane strain: ``tau_y = C cos(phi) +
p sin(phi)``), its viscosity the harmonic combination of the background viscosity
``eta_ref`` and the plastic viscosity ``tau_y/(2 edot_II)``, bounded below by 1e21 Pa s
(``Material(yield_law="harmonic", eta_min=...)``; the bound 1e24 above never acts
because ``eta <= eta_ref <= 1e24``). Density 2700 kg/m^3, g = 9.81 m/s^2 (the pressure
enters the yield stress). Where the pressure would make ``tau_y`` negative the yield
stress is 0 (``max(., 0)``), while the usual benchmark set-ups take ``max(p, 0)``; the
pressure is positive in the whole upper layer here, so both are the same.

Geometry of the seed (written from the description of the benchmark, ``H`` = 30 km):
the viscous layer below ``z = H/4``; a block ``|x - 60 km| < H/12``, ``z < H/4 + H/12``
with its two top corners rounded with radius ``0.02 H`` and two concave fillets of the
same radius where it meets the layer.

Units: lengths in km, viscosities in 1e21 Pa s, velocities in ``U0``; stresses in
``1e21 U0 / 1 km = 79.2 MPa``.

Discretisation: P2-P1 on triangles (each square cut into four), random particles per
triangle carrying the material index (particle quadrature, ``moment:1`` weights), MUMPS.
The initial guess of every method is the Stokes solution with the background
viscosity in the upper layer; the relative residual is ``||F_r(x_k)|| / ||F_r(x_0)||``
of the full nonlinear residual, the iteration stops at 1e-8.

Methods (:func:`mpic_fenicsx.solvers.stokes_newton.solve_newton`): Picard (defect
correction with the frozen viscosity, full steps), Picard with Anderson mixing of depth 5
(``picard_acceleration="anderson"``), Newton (consistent tangent including
``d eta/dp``, backtracking line search), Picard-then-Newton (5 Picard iterations first,
as in the benchmark's reproductions), and the same with the SPD tangent of Fraters et
al. (2019) with safety factor 0.9.

Run: ``python benchmarks/spiegelman.py [--quick]`` (``--quick``: 32 x 8 squares, 6
particles per triangle, Picard capped at 40; full: 64 x 16 squares as the 64 x 16 cells
of the benchmark's reproductions, 12 per triangle, Picard capped at 150; then the ideal
cap and its Kelvin regularisation on 32 x 8, 64 x 16 and 128 x 32 squares: does the
plastic zone shrink with the mesh?). The last line
of stdout is one JSON object with ``spiegelman_newton_max_its`` (the most iterations
that a Newton variant took, floor 30) and the table.
"""

from __future__ import annotations

import argparse
import json
import time

from mpi4py import MPI

import dolfinx
import numpy as np
import ufl

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials import Material, Rheology, drucker_prager_from_angle
from mpic_fenicsx.solvers import StokesSolver, bcs

comm = MPI.COMM_WORLD

# ----------------------------------------------------------- parameters (SI)
LX_M, LY_M = 120e3, 30e3
COHESION_PA, FRICTION_DEG = 1e8, 30.0
ETA_LOWER_PA_S, ETA_MIN_PA_S, ETA_MAX_PA_S = 1e21, 1e21, 1e24
U0_M_S = 7.92219116e-11  # 2.5 cm/yr
RHO, G = 2700.0, 9.81
ETA_REFS_PA_S = (1e23, 5e23, 1e24)

# ------------------------------------------------------------------ scaling
L0, ETA0 = 1e3, 1e21
TAU0 = ETA0 * U0_M_S / L0
LX, LY = LX_M / L0, LY_M / L0
H = LY
RTOL = 1e-8
PICARD_START = 5


def say(*a):
    """Print on rank 0 only, flushed."""
    if comm.rank == 0:
        print(*a, flush=True)


def in_viscous(x: np.ndarray) -> np.ndarray:
    """True in the viscous layer and its seed (points ``(n, >=2)`` in km)."""
    X, Z = np.abs(x[:, 0] - LX / 2), x[:, 1]
    layer, half, top, r = H / 4, H / 12, H / 4 + H / 12, 0.02 * H
    inside = Z < layer
    block = (X < half) & (Z < top)
    corner = (X > half - r) & (Z > top - r)  # round the top corners
    block &= ~corner | ((X - (half - r)) ** 2 + (Z - (top - r)) ** 2 < r * r)
    fillet = (X >= half) & (X < half + r) & (Z >= layer) & (Z < layer + r)
    fillet &= (X - (half + r)) ** 2 + (Z - (layer + r)) ** 2 > r * r
    return inside | block | fillet


def materials(eta_ref_pa_s: float, eta_vp_pa_s: float | None = None) -> list[Material]:
    """The two materials of the brick (viscous layer, plastic upper layer).

    With ``eta_vp_pa_s`` given: the ideal cap (``yield_law="cap"``) with that
    viscoplastic regularisation instead of the harmonic law.
    """
    c, mu_f = drucker_prager_from_angle(COHESION_PA / TAU0, FRICTION_DEG)
    rho_g = RHO * G * L0 / TAU0
    law = dict(yield_law="harmonic") if eta_vp_pa_s is None else dict(eta_vp=eta_vp_pa_s / ETA0)
    return [
        Material(
            "upper",
            eta=eta_ref_pa_s / ETA0,
            rho=rho_g,
            cohesion=c,
            friction=mu_f,
            eta_min=ETA_MIN_PA_S / ETA0,
            **law,
        ),
        Material("lower", eta=ETA_LOWER_PA_S / ETA0, rho=rho_g),
    ]


def scene(
    nx: int, ny: int, per_cell: int, eta_ref: float, seed: int = 3, eta_vp: float | None = None
):
    """The brick on nx x ny crossed triangles with its particles, solved once. Collective.

    Returns:
        The swarm, the rheology, the Stokes solver (after a first solve with the
        background viscosity) and the viscosity as a function of the strain rate.
    """
    msh = dolfinx.mesh.create_rectangle(
        comm,
        [[0.0, 0.0], [LX, LY]],
        [nx, ny],
        dolfinx.mesh.CellType.triangle,
        diagonal=dolfinx.mesh.DiagonalType.crossed,
    )
    sw = Swarm.fill(msh, per_cell, layout="random", seed=seed)
    sw.set_weights("moment:1")
    rh = Rheology(materials(eta_ref, eta_vp))
    sw.add_field("material", dtype=np.int32)
    sw.fields["material"][:] = in_viscous(sw.x).astype(np.int32)
    rh.allocate(sw)  # eta_eff: the background viscosity (the initial guess)
    walls = [
        bcs.prescribed_velocity("left", (1.0, 0.0), components=(0,)),
        bcs.prescribed_velocity("right", (-1.0, 0.0), components=(0,)),
        bcs.free_slip("bottom"),
    ]
    st = StokesSolver(sw, walls, solver="direct")
    st.solve()
    coeffs = {"material": sw.ufl_field("material"), "p": st.p}
    return sw, rh, st, (lambda D: rh.ufl_viscosity(D, coeffs))


METHODS = {
    "picard": dict(picard_it=10**6),
    "picard_anderson": dict(picard_it=10**6, picard_acceleration="anderson", anderson_depth=5),
    "newton": dict(picard_it=0),
    "picard_newton": dict(picard_it=PICARD_START),
    "picard_newton_spd0.9": dict(picard_it=PICARD_START, spd=0.9),
}


def run_case(nx, ny, per_cell, eta_ref, method, max_it) -> dict:
    """Solve one brick with one nonlinear method of ``METHODS``. Collective.

    Returns:
        Iterations, convergence, the residual history, the weakened fraction of the
        upper layer and the time.
    """
    sw, rh, st, visc = scene(nx, ny, per_cell, eta_ref)
    kw = dict(METHODS[method])
    kw["picard_it"] = min(kw["picard_it"], max_it)
    t0 = time.perf_counter()
    info = st.solve_newton(visc, rtol=RTOL, atol=0.0, max_it=max_it, on_fail="return", **kw)
    ev = rh.evaluate(sw.fields, sw.evaluate(ufl.sym(ufl.grad(st.u))), sw.evaluate(st.p).reshape(-1))
    upper = sw.fields["material"] == 0
    n_up = comm.allreduce(int(upper.sum()))
    n_y = comm.allreduce(int((ev["eta_eff"][upper] < 0.5 * rh.materials[0].eta).sum()))
    return {
        "iterations": int(info["newton_iterations"]),
        "converged": bool(info["converged"]),
        "hit_cap": bool(info["hit_cap"]),
        "final_relative_residual": float(info["relative_residual_history"][-1]),
        "line_search_failures": int(info["line_search_failures"]),
        "relative_residual_history": [float(r) for r in info["relative_residual_history"]],
        "weakened_fraction_upper": n_y / max(n_up, 1),  # eta below half of eta_ref
        "time_s": time.perf_counter() - t0,
    }


def band_area(nx, ny, per_cell, eta_vp, max_it) -> dict:
    """Ideal cap (``eta_vp = 0``) or Kelvin regularisation at ``eta_ref = 1e24``.

    Newton from 5 Picard iterations, and the participation area
    ``(int e_p)^2 / int e_p^2`` [km^2] of the plastic strain rate ``e_p`` in the upper
    layer (``L w`` for a band of length ``L`` and width ``w``: it shrinks with ``h``
    where the band width follows the mesh).
    """
    from mpic_fenicsx.materials.plasticity import plastic_strain_rate

    sw, rh, st, visc = scene(nx, ny, per_cell, 1e24, eta_vp=eta_vp)
    t0 = time.perf_counter()
    info = st.solve_newton(
        visc, rtol=RTOL, atol=0.0, max_it=max_it, picard_it=PICARD_START, on_fail="return"
    )
    ev = rh.evaluate(sw.fields, sw.evaluate(ufl.sym(ufl.grad(st.u))), sw.evaluate(st.p).reshape(-1))
    ep = plastic_strain_rate(ev["eta_eff"], ev["eta_ve"], ev["edot_II"]) * (
        sw.fields["material"] == 0
    )
    w = sw.weights
    a, b = comm.allreduce(float((w * ep).sum())), comm.allreduce(float((w * ep * ep).sum()))
    return {
        "mesh": [nx, ny],
        "iterations": int(info["newton_iterations"]),
        "converged": bool(info["converged"]),
        "final_relative_residual": float(info["relative_residual_history"][-1]),
        "participation_area_km2": a * a / b if b > 0 else 0.0,
        "time_s": time.perf_counter() - t0,
    }


BAND_ETA_VP = (0.0, 3e23)  # Pa s: off, and 0.3 eta_ref
BAND_MESHES = ((32, 8), (64, 16), (128, 32))
BAND_PER_CELL, BAND_MAX_IT = 6, 40


def method_table(quick: bool) -> tuple[dict, dict]:
    """Iterations of every method at the three background viscosities. Collective.

    Args:
        quick: The coarse mesh (32 x 8 squares, 6 particles per triangle) instead of
            64 x 16 with 12.

    Returns:
        (table, summary): eta_ref -> method -> run record, and the JSON keys
        ``spiegelman_newton_max_its`` (None if a Newton variant did not converge),
        ``spiegelman_newton_floor``, ``iters_table``, ``mesh``, ``particles_per_triangle``.
    """
    nx, ny, per_cell, picard_cap, newton_cap = (
        (32, 8, 6, 40, 40) if quick else (64, 16, 12, 150, 60)
    )
    say(
        f"Spiegelman et al. (2016) brick: {nx} x {ny} squares (x4 triangles), P2-P1, {per_cell} "
        f"particles per triangle, {comm.size} rank(s); iterations to a relative residual of "
        f"{RTOL:g}"
    )
    table: dict = {}
    t_start = time.perf_counter()
    for eta_ref in ETA_REFS_PA_S:
        key = f"{eta_ref:.0e}"
        table[key] = {}
        for method in METHODS:
            cap = newton_cap if "newton" in method else picard_cap
            r = run_case(nx, ny, per_cell, eta_ref, method, cap)
            table[key][method] = r
            its = r["iterations"] if r["converged"] else f">{r['iterations']}"
            say(
                f"  eta_ref {key} Pa s  {method:22s} {its!s:>5} its  final "
                f"{r['final_relative_residual']:.1e}  line-search failures "
                f"{r['line_search_failures']:2d}  weakened "
                f"{100 * r['weakened_fraction_upper']:.0f} %  {r['time_s']:.1f} s"
            )
    say("")
    say(f"{'eta_ref [Pa s]':>15} | " + " | ".join(f"{m:>20}" for m in METHODS))
    for key, row in table.items():
        cells = [
            str(row[m]["iterations"]) if row[m]["converged"] else f">{row[m]['iterations']}"
            for m in METHODS
        ]
        say(f"{key:>15} | " + " | ".join(f"{c:>20}" for c in cells))
    all_conv = all(table[k][m]["converged"] for k in table for m in ("newton", "picard_newton"))
    max_its = max(table[k][m]["iterations"] for k in table for m in ("newton", "picard_newton"))
    summary = {
        "mesh": [nx, ny],
        "particles_per_triangle": per_cell,
        # the most iterations Newton or Picard-then-Newton took (all iterations counted);
        # None if one of them did not converge
        "spiegelman_newton_max_its": max_its if all_conv else None,
        "spiegelman_newton_floor": 30,
        "iters_table": {
            k: {m: (row[m]["iterations"] if row[m]["converged"] else None) for m in METHODS}
            for k, row in table.items()
        },
        "time_s": time.perf_counter() - t_start,
    }
    return table, summary


def main(argv=None) -> dict:
    """Run the method comparison and the regularisation cases; print the JSON. Collective."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    table, summary = method_table(args.quick)
    bands: dict = {}
    if not args.quick:
        say("")
        say(
            "Ideal cap (yield_law='cap') and its Kelvin regularisation at eta_ref = 1e24 Pa s, "
            f"{BAND_PER_CELL} particles per triangle, Newton from {PICARD_START} Picard (at most "
            f"{BAND_MAX_IT} its)"
        )
        for evp in BAND_ETA_VP:
            bands[f"{evp:.0e}"] = []
            for bnx, bny in BAND_MESHES:
                r = band_area(bnx, bny, BAND_PER_CELL, evp, BAND_MAX_IT)
                bands[f"{evp:.0e}"].append(r)
                its = (
                    r["iterations"]
                    if r["converged"]
                    else f">{r['iterations']} ({r['final_relative_residual']:.1e})"
                )
                say(
                    f"  eta_vp {evp:.0e} Pa s  {bnx:4d} x {bny:3d}  Newton {its!s:>14}  "
                    f"participation area {r['participation_area_km2']:8.1f} km^2  "
                    f"{r['time_s']:.1f} s"
                )
    newton_keys = [m for m in METHODS if "newton" in m]
    out = {
        "benchmark": "spiegelman",
        "quick": bool(args.quick),
        "ranks": comm.size,
        "rtol": RTOL,
        **{k: v for k, v in summary.items() if k != "time_s"},
        "picard_final_relative_residual": {
            k: row["picard"]["final_relative_residual"] for k, row in table.items()
        },
        "newton_variants": newton_keys,
        "cases": {
            k: {
                m: {kk: vv for kk, vv in r.items() if kk != "relative_residual_history"}
                for m, r in row.items()
            }
            for k, row in table.items()
        },
        "residual_histories": {
            k: {m: r["relative_residual_history"] for m, r in row.items()}
            for k, row in table.items()
        },
        "band_participation_area_km2": {
            k: [r["participation_area_km2"] for r in v] for k, v in bands.items()
        },
        "band_newton_converged": {k: [r["converged"] for r in v] for k, v in bands.items()},
        "band_meshes": [list(m) for m in BAND_MESHES] if bands else [],
        "time_s": time.perf_counter() - t_start,
    }
    say(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
