# ---
# jupytext:
#   formats: py:percent
# ---

# %% [markdown]
# # Multiscale PIC for advanced high-strength steels (seed text section 5.3)
#
# Simplified DP (ferrite + 23.24 % martensite) and TRIP (ferrite + 14.75 % austenite
# + 8.13 % martensite) unit cells (Fig. 8a,b) under a macroscopic isochoric
# plane-strain stretch ``F = diag(1 + e, 1/(1 + e))``.  Phases are J2 with Swift
# hardening (eq. 47) ``sigma_y = sigma_y0 (1 + H eps_p)^n``: ferrite (500 MPa, 93, 0.21),
# austenite (780 MPa, 50, 0.22), martensite (2550 MPa, 800, 0.2); the paper gives no
# elastic constants, so all phases take steel's E = 210 GPa, nu = 0.3.  Stresses are in GPa.
#
# For both RVE boundary conditions (linear displacement, periodic) the effective von
# Mises stress-strain curves of the material-point RVE (MPIC: random particles, moment
# weights, phases per particle, on a regular background grid) are compared with the
# body-fitted FEM RVE (Gauss points on a periodic gmsh mesh of ``meshes/dp_unit_cell.geo``
# and ``meshes/trip_unit_cell.geo``, phases per cell): Fig. 9.  Without the ``gmsh``
# module (extra ``demos``) the FEM RVE falls back to Gauss points on the regular grid
# (phases evaluated at the Gauss points); ``summary["fem_mesh"]`` says which.
# A macro FE² strip in tension, whose macro particles each own a DP RVE, closes the
# loop: macro von Mises stress and effective plastic strain per macro particle, and the
# time per macro increment without and with the reuse policies.  Outputs in
# ``output/ahss_rve/``: ``summary.json`` and, for sizes above tiny, the PNG figures
# (``fig9_curves.png``, ``fig8_von_mises.png``, ``fe2_strip.png``).
#
# The unit cells use second-order displacements from ``small`` up (Q2 on the MPIC grid,
# P2 on the body-fitted mesh): under the isochoric plastic flow of the ferrite, Q1/P1
# cells lock volumetrically and converge slowly from above (at 5 % strain the P1 FEM
# cell at h = 0.1 is 38 % stiffer than the extrapolated P2 curve of the DP cell, and
# still 4 % at h = 0.0125), while the Q2 MPIC cell on 8 x 8 is within 2-7 % of it
# (``benchmarks/ahss_accuracy.py``, ``docs/ahss_rve.md``). ``tiny`` stays first order.

# %%
"""Multiscale PIC for DP and TRIP steels: MPIC vs FEM unit-cell RVEs and an FE² strip."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from mpi4py import MPI

import numpy as np
from dolfinx import mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.compat import versions
from mpic_fenicsx.materials.j2 import J2Material, J2Phase, SwiftHardening, von_mises
from mpic_fenicsx.multiscale import (
    DP_FRACTIONS,
    MESHES_DIR,
    RVE,
    TRIP_FRACTIONS,
    dp_unit_cell,
    mesh_from_geo,
    trip_unit_cell,
)
from mpic_fenicsx.multiscale.fe2 import FE2Material, FE2Solver
from mpic_fenicsx.solvers.solid import DisplacementBC

E, NU = 210.0, 0.3
FERRITE = J2Phase(E, NU, SwiftHardening(0.500, 93.0, 0.21))
AUSTENITE = J2Phase(E, NU, SwiftHardening(0.780, 50.0, 0.22))
MARTENSITE = J2Phase(E, NU, SwiftHardening(2.550, 800.0, 0.20))
SIZES = {
    "tiny": dict(
        n=4,
        per_cell=4,
        h=0.25,
        degree=1,
        strains=[0.002, 0.01, 0.02],
        strip=1,
        strip_strains=[0.001, 0.004],
    ),
    "small": dict(
        n=8,
        per_cell=9,
        h=0.1,
        degree=2,
        strains=list(np.linspace(0.002, 0.05, 8)),
        strip=4,
        strip_strains=[0.001, 0.002, 0.004, 0.006],
    ),
    "paper": dict(
        n=16,
        per_cell=16,
        h=0.05,
        degree=2,
        strains=list(np.linspace(0.002, 0.1, 20)),
        strip=8,
        strip_strains=list(np.linspace(0.001, 0.01, 8)),
    ),
}
POLICIES = {
    "none": {},
    "a_skip_elastic": dict(skip_tol=2e-3),
    "b_shared_elastic_tangent": dict(shared_elastic_tangent=True),
    "c_modified_newton": dict(modified_newton=True),
}


def parse(argv=None) -> argparse.Namespace:
    """Parse the command line (``--size``, ``--output``)."""
    p = argparse.ArgumentParser(
        description="DP/TRIP unit cells: MPIC vs FEM RVEs, linear and periodic BCs, FE2 strip"
    )
    p.add_argument("--size", choices=list(SIZES), default="tiny")
    p.add_argument(
        "--rve-mode",
        choices=("follow", "reset"),
        default="follow",
        help="mode of the MPIC unit cells: the grid follows the particles, or it returns "
        "to the affine image F X after every increment while the particles move",
    )
    p.add_argument(
        "--max-strain",
        type=float,
        default=None,
        help="run the unit-cell curves to this stretch e (F = diag(1 + e, 1/(1 + e))) in "
        "steps of at most 0.05 instead of the size's strains",
    )
    p.add_argument("--output", default="output/ahss_rve")
    a = p.parse_args(argv)
    if a.max_strain is not None and not (0.0 < a.max_strain <= 5.0):
        p.error(f"--max-strain must be in (0, 5], got {a.max_strain}")
    return a


# %% [markdown]
# ## Effective curves of one unit cell


# %%
def body_fitted() -> bool:
    """Whether the FEM RVE uses the body-fitted gmsh cells (gmsh importable, sources present)."""
    try:
        import gmsh  # noqa: F401
    except ImportError:
        return False
    return (MESHES_DIR / "dp_unit_cell.geo").is_file()


def curve(steel, bc, method, prm, mode="follow"):
    """Effective von Mises stress-strain curve of one unit cell under isochoric stretch.

    Args:
        steel: ``"DP"`` or ``"TRIP"``.
        bc: RVE boundary condition, ``"linear"`` or ``"periodic"``.
        method: ``"MPIC"`` (random particles on a regular grid) or ``"FEM"`` (Gauss points
            on the body-fitted gmsh mesh, or on the regular grid without gmsh).
        prm: The size parameters (``n``, ``per_cell``, ``h``, ``degree``, ``strains``).
        mode: The MPIC cell's ``RVE(mode=...)`` (the FEM cell always follows).

    Returns:
        The curve (logarithmic strain, von Mises stress in GPa, phase fractions against
        their targets, the particles moment completion added, the most cells whose
        ``moment:k`` fit fell back to Voronoi weights in any solve, and where the micro
        Newton failed, None if it did not; the curve stops there) and the RVE.
    """
    mat, phase, fr = (
        (J2Material([FERRITE, MARTENSITE]), dp_unit_cell(), DP_FRACTIONS)
        if steel == "DP"
        else (J2Material([FERRITE, AUSTENITE, MARTENSITE]), trip_unit_cell(), TRIP_FRACTIONS)
    )
    degree = prm.get("degree", 1)
    if method == "MPIC":
        rve = RVE(
            mat,
            phase=phase,
            n=prm["n"],
            degree=degree,
            bc=bc,
            particles="random",
            per_cell=prm["per_cell"],
            seed=2,
            mode=mode,
        )
    elif body_fitted():
        msh, cell_phase = mesh_from_geo(f"{steel.lower()}_unit_cell", h=prm["h"])
        rve = RVE(
            mat,
            mesh=msh,
            cell_phase=cell_phase,
            bc=bc,
            degree=degree,
            particles="gauss",
            per_cell=2,
        )
    else:
        rve = RVE(mat, phase=phase, n=prm["n"], degree=degree, bc=bc, particles="gauss", per_cell=2)
    out, fallbacks, failed = [], [rve.weight_fallbacks], None
    for e in prm["strains"]:
        try:
            res = rve.solve(np.diag([1 + e, 1 / (1 + e)]), tangent=False, nsteps=2)
        except RuntimeError as err:  # e.g. a body-fitted cell that folds at large strain
            failed = {"stretch": float(e), "error": str(err)[:400]}
            break
        out.append(float(von_mises(res.cauchy[None])[0]))
        fallbacks.append(res.weight_fallbacks)
    return {
        "strain": [float(np.log(1 + e)) for e in prm["strains"][: len(out)]],
        "von_mises": out,
        "mode": mode if method == "MPIC" else "follow",
        "failed": failed,
        "fractions": rve.fractions.tolist(),
        "target_fractions": list(fr),
        "degree": degree,
        "particles_completed": rve.particles_completed,
        "weight_fallbacks_max": int(max(fallbacks)),
    }, rve


# %% [markdown]
# ## Macro FE² strip in tension (each macro particle owns a DP RVE)
#
# Plane-strain strip [0, nx] x [0, 1], left edge clamped (so that the field is not
# homogeneous near it), right edge pulled in x (free in y); one
# Gauss point per triangle is a macro particle whose RVE (periodic DP cell, 4 x 4 grid)
# supplies P and dP/dF.  The same loading runs without and with each reuse policy.


# %%
def fe2_strip(prm, policy=None):
    """Collective. Pull the macro FE² strip through ``prm["strip_strains"]``.

    Args:
        prm: The size parameters (``strip``: cells along the strip, ``strip_strains``).
        policy: A key of ``POLICIES`` (RVE reuse policy); ``None`` is ``"none"``.

    Returns:
        Reactions, time per macro increment (slowest rank), RVE solve counts, and the
        macro particles' positions, von Mises stress and plastic strain in global id order.
    """
    comm = MPI.COMM_WORLD
    nx = prm["strip"]
    msh = mesh.create_rectangle(comm, [[0, 0], [nx, 1]], [nx, 1], mesh.CellType.triangle)
    sw = Swarm.gauss(msh, 1)
    rve = RVE(
        J2Material([FERRITE, MARTENSITE]),
        phase=dp_unit_cell(),
        n=4,
        bc="periodic",
        per_cell=4,
        seed=1,
    )
    mat = FE2Material(rve, sw, **POLICIES[policy or "none"])
    bcs = [
        DisplacementBC(lambda x: np.isclose(x[0], 0.0), None, name="left"),  # clamped
        DisplacementBC(
            lambda x: np.isclose(x[0], nx),
            lambda x, t0, t1: np.vstack(
                [np.full(x.shape[1], (t1 - t0) * nx), np.zeros(x.shape[1])]
            ),
            components=[0],
            name="right",
        ),
    ]
    s = FE2Solver(sw, mat, degree=1, mode="follow", bcs=bcs, rtol=1e-9)
    R, secs = [], []
    for e in prm["strip_strains"]:
        comm.Barrier()
        tic = time.perf_counter()
        s.step(e)
        secs.append(comm.allreduce(time.perf_counter() - tic, op=MPI.MAX))
        R.append(s.history[-1].reactions["right"][0])
    vm = von_mises(sw.fields["stress"])
    gather = lambda a: np.concatenate(comm.allgather(np.asarray(a)))  # noqa: E731
    order = np.argsort(gather(sw.ids))
    stats = {k: comm.allreduce(v) for k, v in mat.stats.items()}
    return {
        "strain": list(prm["strip_strains"]),
        "reaction": R,
        "macro_particles": sw.num_global,
        "seconds_per_increment": float(np.mean(secs)),
        "stats": stats,
        "macro_iterations": sum(r.iterations for r in s.history if r.converged),
        "x": gather(sw.x[:, :2])[order].tolist(),
        "von_mises": gather(vm)[order].tolist(),
        "eps_p": gather(sw.fields["rve_eps_p"])[order].tolist(),
    }


# %% [markdown]
# ## Figures: effective curves (Fig. 9), von Mises maps (Fig. 8c,d), macro strip


# %%
def plot(out: Path, curves: dict, rves: dict, strip: dict) -> None:
    """Write the Fig. 9 curves, the Fig. 8 von Mises maps and the FE² strip as PNGs."""
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
    for ax, steel in zip(axes, ("DP", "TRIP")):
        for bc, color in (("linear", "C0"), ("periodic", "C3")):
            for method, style in (("FEM", "-"), ("MPIC", "o--")):
                c = curves[f"{steel}/{bc}/{method}"]
                ax.plot(
                    c["strain"],
                    c["von_mises"],
                    style,
                    color=color,
                    ms=4,
                    label=f"{method}, {bc} BC",
                )
        ax.set_title(f"{steel} unit cell")
        ax.set_xlabel("macro log strain")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("effective von Mises stress (GPa)")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "fig9_curves.png", dpi=90)
    plt.close(fig)

    fig, axes = plt.subplots(2, 2, figsize=(7, 6.4))
    for row, steel in enumerate(("DP", "TRIP")):
        for col, method in enumerate(("MPIC", "FEM")):
            rve = rves[f"{steel}/periodic/{method}"]
            x = rve.swarm.x
            ax = axes[row, col]
            sc = ax.scatter(
                x[:, 0],
                x[:, 1],
                c=rve.von_mises(),
                s=5 if method == "MPIC" else 3,
                cmap="viridis",
                edgecolors="none",
            )
            fig.colorbar(sc, ax=ax, shrink=0.8, label="von Mises (GPa)")
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{steel}, {method}, periodic BC", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "fig8_von_mises.png", dpi=64)
    plt.close(fig)

    fig, axes = plt.subplots(2, 1, figsize=(7, 3.8))
    x = np.array(strip["x"])
    for ax, key, label in zip(
        axes, ("von_mises", "eps_p"), ("von Mises (GPa)", "RVE mean plastic strain")
    ):
        sc = ax.scatter(x[:, 0], x[:, 1], c=strip[key], s=90, marker="o", cmap="magma")
        ax.set_xlim(0, x[:, 0].max() + x[:, 0].min())
        ax.set_ylim(0, 1)
        fig.colorbar(sc, ax=ax, label=label)
        ax.set_aspect("equal")
    axes[0].set_title(
        f"FE2 strip at strain {strip['strain'][-1]:g} ({strip['macro_particles']} macro particles)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(out / "fe2_strip.png", dpi=80)
    plt.close(fig)


# %%
def main(argv=None) -> dict:
    """Collective. Run the demo, write ``summary.json`` (and figures), return the summary."""
    args = parse(argv)
    prm = dict(SIZES[args.size])
    if args.max_strain is not None:
        npts = max(len(prm["strains"]), int(np.ceil(args.max_strain / 0.05 - 1e-9)))
        prm["strains"] = list(np.linspace(args.max_strain / npts, args.max_strain, npts))
    comm = MPI.COMM_WORLD
    out = Path(args.output)
    curves, rves = {}, {}
    t_start = time.perf_counter()
    for steel in ("DP", "TRIP"):
        for bc in ("linear", "periodic"):
            for method in ("MPIC", "FEM"):
                key = f"{steel}/{bc}/{method}"
                tic = time.perf_counter()
                curves[key], rves[key] = curve(steel, bc, method, prm, args.rve_mode)
                # the cost of the curve: the RVE build and its solves (every rank runs it)
                curves[key]["seconds"] = comm.allreduce(time.perf_counter() - tic, op=MPI.MAX)
                curves[key]["particles"] = rves[key].swarm.num_local
                if comm.rank == 0:
                    c = curves[key]
                    print(
                        f"curve {key}: {c['particles']} particles, {c['seconds']:.1f} s", flush=True
                    )
    diff = {}
    for steel in ("DP", "TRIP"):
        for bc in ("linear", "periodic"):
            a = np.array(curves[f"{steel}/{bc}/MPIC"]["von_mises"])
            b = np.array(curves[f"{steel}/{bc}/FEM"]["von_mises"])
            m = min(len(a), len(b))  # up to where both converged
            diff[f"{steel}/{bc}"] = (
                float(np.abs(a[:m] - b[:m]).max() / np.abs(b[:m]).max()) if m else None
            )
    strips = {}
    for name in POLICIES:
        tic = time.perf_counter()
        strips[name] = fe2_strip(prm, name)
        strips[name]["seconds"] = comm.allreduce(time.perf_counter() - tic, op=MPI.MAX)
        if comm.rank == 0:
            print(f"FE2 strip, policy {name}: {strips[name]['seconds']:.1f} s", flush=True)
    strip = strips["none"]
    R0 = np.array(strip["reaction"])
    reuse = {
        name: {
            "seconds_per_increment": r["seconds_per_increment"],
            "speedup": strip["seconds_per_increment"] / r["seconds_per_increment"],
            "reaction_rel_err": float(
                np.abs(np.array(r["reaction"]) - R0).max() / np.abs(R0).max()
            ),
            "seconds": r["seconds"],
            "rve_solves": r["stats"]["solves"],
            "tangents": r["stats"]["tangents"],
            "skipped": r["stats"]["skipped"],
            "macro_iterations": r["macro_iterations"],
        }
        for name, r in strips.items()
    }
    if comm.rank == 0 and args.size != "tiny":
        out.mkdir(parents=True, exist_ok=True)
        plot(out, curves, rves, strip)
    summary = {
        "curves": curves,
        "mpic_vs_fem_rel_diff": diff,
        "fe2_strip": strip,
        "fe2_reuse": reuse,
        "fem_mesh": "body-fitted gmsh" if body_fitted() else "regular grid",
        "parameters": {
            "size": args.size,
            "rve_mode": args.rve_mode,
            **{k: v for k, v in prm.items() if k != "strains"},
            "strains": [float(e) for e in prm["strains"]],
            "E_GPa": E,
            "nu": NU,
        },
        "ranks": comm.size,
        "seconds": comm.allreduce(time.perf_counter() - t_start, op=MPI.MAX),
        "versions": versions(),
    }
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        for name, r in reuse.items():
            print(
                f"FE2 strip, policy {name}: {r['seconds_per_increment']:.3f} s per macro increment "
                f"(speed-up {r['speedup']:.2f}), reaction error {r['reaction_rel_err']:.1e}"
            )
        print(json.dumps({"mpic_vs_fem_rel_diff": diff, "fe2_reaction": strip["reaction"]}))
    return summary


if __name__ == "__main__":
    main()
