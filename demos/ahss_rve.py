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
# Mises stress-strain curves of the material-point (MPIC: random particles, moment
# weights, phases per particle) RVE are compared with the Gauss-point FEM RVE on the
# same regular grid (phases evaluated at the Gauss points).  A tiny macro FE² strip in
# tension closes the loop.  Outputs in ``output/ahss_rve/``: ``summary.json`` and, for
# sizes above tiny, PNG von Mises maps.

# %%
from __future__ import annotations

import argparse
import json
from pathlib import Path

from mpi4py import MPI

import numpy as np

from dolfinx import mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.compat import versions
from mpic_fenicsx.materials.j2 import J2Material, J2Phase, SwiftHardening, von_mises
from mpic_fenicsx.multiscale import DP_FRACTIONS, RVE, TRIP_FRACTIONS, dp_unit_cell, trip_unit_cell
from mpic_fenicsx.multiscale.fe2 import FE2Material, FE2Solver
from mpic_fenicsx.solvers.solid import DisplacementBC

E, NU = 210.0, 0.3
FERRITE = J2Phase(E, NU, SwiftHardening(0.500, 93.0, 0.21))
AUSTENITE = J2Phase(E, NU, SwiftHardening(0.780, 50.0, 0.22))
MARTENSITE = J2Phase(E, NU, SwiftHardening(2.550, 800.0, 0.20))
SIZES = {
    "tiny": dict(n=4, per_cell=4, strains=[0.002, 0.01, 0.02], strip=1),
    "small": dict(n=8, per_cell=9, strains=list(np.linspace(0.002, 0.05, 8)), strip=2),
    "paper": dict(n=16, per_cell=16, strains=list(np.linspace(0.002, 0.1, 20)), strip=4),
}


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="DP/TRIP unit cells: MPIC vs FEM RVEs, linear and periodic BCs, FE2 strip")
    p.add_argument("--size", choices=list(SIZES), default="tiny")
    p.add_argument("--output", default="output/ahss_rve")
    return p.parse_args(argv)


# %% [markdown]
# ## Effective curves of one unit cell

# %%
def curve(steel, bc, method, prm):
    mat, phase, fr = (
        (J2Material([FERRITE, MARTENSITE]), dp_unit_cell(), DP_FRACTIONS)
        if steel == "DP"
        else (J2Material([FERRITE, AUSTENITE, MARTENSITE]), trip_unit_cell(), TRIP_FRACTIONS)
    )
    if method == "MPIC":
        rve = RVE(mat, phase=phase, n=prm["n"], bc=bc, particles="random", per_cell=prm["per_cell"], seed=2)
    else:
        rve = RVE(mat, phase=phase, n=prm["n"], bc=bc, particles="gauss", per_cell=2)
    out = []
    for e in prm["strains"]:
        res = rve.solve(np.diag([1 + e, 1 / (1 + e)]), tangent=False, nsteps=2)
        out.append(float(von_mises(res.cauchy[None])[0]))
    return {"strain": [float(np.log(1 + e)) for e in prm["strains"]], "von_mises": out,
            "fractions": rve.fractions.tolist(), "target_fractions": list(fr)}, rve


# %% [markdown]
# ## Macro FE² strip in tension (each macro particle owns a DP RVE)

# %%
def fe2_strip(prm):
    comm = MPI.COMM_WORLD
    nx = prm["strip"]
    msh = mesh.create_rectangle(comm, [[0, 0], [nx, 1]], [nx, 1], mesh.CellType.triangle)
    sw = Swarm.gauss(msh, 1)
    rve = RVE(J2Material([FERRITE, MARTENSITE]), phase=dp_unit_cell(), n=4, bc="periodic", per_cell=4, seed=1)
    mat = FE2Material(rve, sw)
    bcs = [
        DisplacementBC(lambda x: np.isclose(x[0], 0.0), None, components=[0], name="left"),
        DisplacementBC(lambda x: np.isclose(x[0], 0.0) & np.isclose(x[1], 0.0), None, components=[1]),
        DisplacementBC(lambda x: np.isclose(x[0], nx),
                       lambda x, t0, t1: np.vstack([np.full(x.shape[1], (t1 - t0) * nx), np.zeros(x.shape[1])]),
                       components=[0], name="right"),
    ]
    s = FE2Solver(sw, mat, degree=1, mode="follow", bcs=bcs, rtol=1e-9)
    R = []
    for e in (0.001, 0.004):
        s.step(e)
        R.append(s.history[-1].reactions["right"][0])
    return {"strain": [0.001, 0.004], "reaction": R, "macro_particles": sw.num_global}


# %%
def main(argv=None) -> dict:
    args = parse(argv)
    prm = SIZES[args.size]
    comm = MPI.COMM_WORLD
    out = Path(args.output)
    curves, rves = {}, {}
    for steel in ("DP", "TRIP"):
        for bc in ("linear", "periodic"):
            for method in ("MPIC", "FEM"):
                key = f"{steel}/{bc}/{method}"
                curves[key], rves[key] = curve(steel, bc, method, prm)
    diff = {}
    for steel in ("DP", "TRIP"):
        for bc in ("linear", "periodic"):
            a = np.array(curves[f"{steel}/{bc}/MPIC"]["von_mises"])
            b = np.array(curves[f"{steel}/{bc}/FEM"]["von_mises"])
            diff[f"{steel}/{bc}"] = float(np.abs(a - b).max() / np.abs(b).max())
    strip = fe2_strip(prm)
    if comm.rank == 0 and args.size != "tiny":
        out.mkdir(parents=True, exist_ok=True)
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        for key, rve in rves.items():
            fig, ax = plt.subplots(figsize=(4, 4))
            x = rve.swarm.x
            sc = ax.scatter(x[:, 0], x[:, 1], c=rve.von_mises(), s=6, cmap="viridis")
            fig.colorbar(sc, label="von Mises (GPa)")
            ax.set_aspect("equal")
            ax.set_title(key)
            fig.savefig(out / (key.replace("/", "_") + ".png"), dpi=120)
            plt.close(fig)
    summary = {
        "curves": curves,
        "mpic_vs_fem_rel_diff": diff,
        "fe2_strip": strip,
        "parameters": {"size": args.size, **{k: v for k, v in prm.items() if k != "strains"},
                       "strains": [float(e) for e in prm["strains"]], "E_GPa": E, "nu": NU},
        "ranks": comm.size,
        "versions": versions(),
    }
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        print(json.dumps({"mpic_vs_fem_rel_diff": diff, "fe2_reaction": strip["reaction"]}))
    return summary


if __name__ == "__main__":
    main()
