# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # Elastoplastic plate with a hole: material particles vs Gauss points
#
# A square plate of half-width $L$ with a circular hole of radius $a$ is stretched in
# $y$ under plane strain; one quarter is modelled with symmetry conditions. The
# material is finite-strain J2 plasticity with Swift hardening (eq. 47 of the seed
# text, $\sigma_y = \sigma_{Y0}(1 + H\bar\varepsilon_p)^n$, ferrite parameters
# $\sigma_{Y0} = 500$ MPa, $H = 93$ (dimensionless), $n = 0.21$). Plastic zones grow
# from the stress concentration at the hole.
#
# The same problem is solved twice with `mpic_fenicsx.solvers.solid.SolidSolver`
# (updated-Lagrangian Newton-Raphson, eqs. 2-6, mesh following the material):
#
# * **FEM**: particles exactly at the Gauss points (`Swarm.gauss`) - a plain FE code;
# * **PIC**: randomly placed material particles with moment-fitted weights as the
#   integration points (Moresi et al. 2003).
#
# Outputs in ``output/plate_with_hole/``: von Mises stress and plastic strain on the
# particles (PNG), force-displacement curves PIC vs FEM (PNG), ``summary.json``.
#
# Run with ``mpiexec -n 2 python demos/plate_with_hole.py [--size tiny|small|paper]``.

# %%
"""Elastoplastic plate with a hole in plane strain: material particles vs Gauss points."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from mpi4py import MPI

import basix.ufl
import numpy as np
from dolfinx import fem, mesh

from mpic_fenicsx import PopulationControl, Swarm
from mpic_fenicsx.compat import versions
from mpic_fenicsx.materials.hardening import SwiftHardening
from mpic_fenicsx.materials.j2 import J2Material, J2Phase
from mpic_fenicsx.solvers.solid import DisplacementBC, SolidSolver, newton_rates

SIZES = {
    # cells in radius and angle, particles per cell, load increments
    "tiny": {"nr": 3, "nt": 4, "per_cell": 6, "steps": 3},
    "small": {"nr": 8, "nt": 12, "per_cell": 12, "steps": 10},
    "paper": {"nr": 16, "nt": 24, "per_cell": 24, "steps": 30},
}
L, A = 1.0, 0.3  # half-width of the plate, hole radius (lengths in units of L)
E, NU = 206.9e3, 0.29  # MPa
SY0, HSW, NSW = 500.0, 93.0, 0.21


def parse(argv=None) -> argparse.Namespace:
    """Parse the command line (size, stretch, weight scheme, seed, output folder)."""
    p = argparse.ArgumentParser(description="Elastoplastic plate with a hole, PIC vs FEM")
    p.add_argument("--size", choices=sorted(SIZES), default="small")
    p.add_argument("--stretch", type=float, default=0.02, help="top displacement / L")
    p.add_argument("--weights", default="moment:2")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--output", default="output/plate_with_hole")
    return p.parse_args(argv)


# %% [markdown]
# ## Mesh
#
# A structured mesh of the unit square in $(\rho, \theta)$ is mapped onto the quarter
# plate: $x = (1-\rho)\,a\,(\cos\theta, \sin\theta) + \rho\,P(\theta)$ with $P$ the point
# of the outer square boundary at angle $\theta$. The geometry is quadratic (P2 nodes),
# so the hole is curved and the P2 displacement moves the mesh exactly in "follow" mode.


# %%
def plate_mesh(comm, nr: int, nt: int) -> mesh.Mesh:
    """Quarter plate with a hole, P2 triangles (curved hole), built on rank 0."""
    serial = mesh.create_unit_square(
        MPI.COMM_SELF, nr, nt, mesh.CellType.triangle, diagonal=mesh.DiagonalType.crossed
    )
    V = fem.functionspace(serial, ("Lagrange", 2))
    rt = V.tabulate_dof_coordinates()[:, :2]
    rho, th = rt[:, 0], rt[:, 1] * np.pi / 2
    c, s = np.cos(th), np.sin(th)
    with np.errstate(divide="ignore"):
        px = np.where(th <= np.pi / 4, L, L * c / np.maximum(s, 1e-300))
        py = np.where(th <= np.pi / 4, L * s / np.maximum(c, 1e-300), L)
    x = np.stack([(1 - rho) * A * c + rho * px, (1 - rho) * A * s + rho * py], axis=1)
    x[np.isclose(th, 0), 1] = 0.0
    x[np.isclose(th, np.pi / 2), 0] = 0.0
    cells = np.asarray(V.dofmap.list, dtype=np.int64)
    el = basix.ufl.element("Lagrange", "triangle", 2, shape=(2,))
    if comm.rank != 0:
        cells = np.zeros((0, cells.shape[1]), dtype=np.int64)
        x = np.zeros((0, 2))
    return mesh.create_mesh(comm, cells, el, x)


def boundary_conditions(stretch: float):
    """Symmetry on the left and bottom edges, the top edge pulled to ``stretch * L`` in y.

    Args:
        stretch: The final top displacement over ``L``, reached at load factor 1.

    Returns:
        The ``DisplacementBC`` list ``left``, ``bottom``, ``top``.
    """

    def top_value(x, t0, t1):
        v = np.zeros((2, x.shape[1]))
        v[1] = stretch * L * (t1 - t0)
        return v

    return [
        DisplacementBC(lambda x: np.isclose(x[0], 0.0), None, components=[0], name="left"),
        DisplacementBC(lambda x: np.isclose(x[1], 0.0), None, components=[1], name="bottom"),
        DisplacementBC(lambda x: np.isclose(x[1], L), top_value, components=[1], name="top"),
    ]


def material() -> J2Material:
    """Finite-strain J2 plasticity with Swift hardening (ferrite parameters)."""
    return J2Material(J2Phase(E, NU, SwiftHardening(SY0, HSW, NSW)))


# %% [markdown]
# ## Solve
#
# `run` builds the swarm (Gauss points or random particles), the solver, and applies
# the top displacement in equal increments; the reaction on the top edge is the
# force (per unit thickness, quarter model).


# %%
def run(
    kind: str,
    p: dict,
    stretch: float,
    weights: str = "moment:2",
    seed: int = 1,
    comm=MPI.COMM_WORLD,
    complete_moments: bool = False,
):
    """Collective. Stretch the plate in ``p["steps"]`` equal increments.

    Args:
        kind: ``"fem"`` (particles at the degree-2 Gauss points) or ``"pic"`` (random
            particles, ``p["per_cell"]`` per cell, with ``weights``).
        p: The size parameters (``nr``, ``nt``, ``per_cell``, ``steps``).
        stretch: The final top displacement over ``L``.
        weights: The weight scheme of the random particles.
        seed: The seed of the random particle positions.
        comm: The communicator of the mesh.
        complete_moments: With ``moment:k`` weights, add particles where a cell's fit is
            infeasible, so that every cell integrates degree k exactly (population
            control's moment completion, applied before the solve and after every
            increment: the mesh follows the body, and a cell whose fit was barely
            feasible, e.g. 3 particles for the 3 moments of k = 1, can lose it).

    Returns:
        The solver, swarm and mesh, the force-displacement curve, the Newton iterations
        and rates, the cut-backs, the time per increment and the largest plastic strain.
    """
    msh = plate_mesh(comm, p["nr"], p["nt"])
    if kind == "fem":
        sw = Swarm.gauss(msh, 2)
    else:
        sw = Swarm.fill(msh, p["per_cell"], seed=seed)
        sw.set_weights(weights)
    completion = PopulationControl(1, 10**5, seed=seed, complete_moments=True)
    complete = kind != "fem" and complete_moments
    if complete:
        completion.apply(sw)
    solver = SolidSolver(sw, material(), degree=2, mode="follow", bcs=boundary_conditions(stretch))
    disp, force = [0.0], [0.0]
    tic = time.perf_counter()
    for t in np.linspace(0, 1, p["steps"] + 1)[1:]:
        solver.step(t)
        if complete:
            completion.apply(sw)
        disp.append(stretch * L * t)
        force.append(solver.history[-1].reactions["top"][1])
    wall = time.perf_counter() - tic
    conv = solver.converged_history
    rates = [newton_rates(r.residuals, 1e-12) for r in conv]
    return {
        "solver": solver,
        "swarm": sw,
        "mesh": msh,
        "displacement": disp,
        "force": force,
        "iterations": [r.iterations for r in conv],
        "cutbacks": sum(1 for r in solver.history if not r.converged),
        "seconds_per_increment": wall / p["steps"],  # per requested increment, cut-backs included
        "newton_rate": float(np.median([q[-1] for q in rates if q]))
        if any(rates)
        else float("nan"),
        "max_eps_p": float(comm.allreduce(float(sw.fields["eps_p"].max(initial=0.0)), op=MPI.MAX)),
        "particles": sw.num_global,
    }


# %% [markdown]
# ## Pictures


# %%
def gather_particles(res):
    """Collective. Positions, von Mises stress, plastic strain of all particles on rank 0.

    Returns:
        ``(x, von_mises, eps_p)`` on rank 0, ``None`` on the other ranks.
    """
    sw, s = res["swarm"], res["solver"]
    comm = sw.comm
    x = comm.gather(sw.x.copy(), root=0)
    vm = comm.gather(s.von_mises(), root=0)
    ep = comm.gather(sw.fields["eps_p"].copy(), root=0)
    if comm.rank != 0:
        return None
    return np.concatenate(x), np.concatenate(vm), np.concatenate(ep)


def pictures(out: Path, pic: dict, fem_: dict) -> list[str]:
    """Collective. Rank 0 writes the particle maps and the force-displacement curves.

    Returns:
        The names of the files written in ``out`` (empty on the other ranks).
    """
    data = gather_particles(pic)
    if MPI.COMM_WORLD.rank != 0:
        return []
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    x, vm, ep = data
    files = []
    for name, val, label in (
        ("von_mises", vm, "von Mises stress [MPa]"),
        ("plastic_strain", ep, "effective plastic strain"),
    ):
        fig, ax = plt.subplots(figsize=(5, 4.5))
        sc = ax.scatter(x[:, 0], x[:, 1], c=val, s=6, cmap="viridis")
        fig.colorbar(sc, ax=ax, label=label)
        ax.set_aspect("equal")
        ax.set_title(f"{label} on particles (deformed)")
        fig.savefig(out / f"{name}.png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        files.append(f"{name}.png")
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.plot(fem_["displacement"], fem_["force"], "k-o", label="FEM (Gauss points)")
    ax.plot(pic["displacement"], pic["force"], "r--s", label="PIC (material particles)")
    ax.set_xlabel("top displacement / L")
    ax.set_ylabel("reaction force per thickness [MPa L]")
    ax.legend()
    fig.savefig(out / "force_displacement.png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    files.append("force_displacement.png")
    return files


# %%
def main(argv=None) -> dict:
    """Collective. Run FEM and PIC, write ``summary.json`` and the figures, return the summary."""
    args = parse(argv)
    comm = MPI.COMM_WORLD
    p = SIZES[args.size]
    out = Path(args.output)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    fem_ = run("fem", p, args.stretch, comm=comm)
    pic = run("pic", p, args.stretch, weights=args.weights, seed=args.seed, comm=comm)
    files = pictures(out, pic, fem_)
    f_fem, f_pic = fem_["force"][-1], pic["force"][-1]
    summary = {
        "versions": versions(),
        "parameters": {
            "size": args.size,
            **p,
            "stretch": args.stretch,
            "weights": args.weights,
            "seed": args.seed,
            "E": E,
            "nu": NU,
            "sigma_y0": SY0,
            "H_swift": HSW,
            "n_swift": NSW,
            "L": L,
            "a": A,
        },
        "ranks": comm.size,
        "fem": {
            k: fem_[k]
            for k in (
                "force",
                "iterations",
                "cutbacks",
                "seconds_per_increment",
                "newton_rate",
                "max_eps_p",
                "particles",
            )
        },
        "pic": {
            k: pic[k]
            for k in (
                "force",
                "iterations",
                "cutbacks",
                "seconds_per_increment",
                "newton_rate",
                "max_eps_p",
                "particles",
            )
        },
        "force_rel_diff": float(abs(f_pic - f_fem) / abs(f_fem)),
        "files": files,
    }
    if comm.rank == 0:
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        print(
            f"reaction FEM {f_fem:.4f}  PIC {f_pic:.4f}  rel diff {summary['force_rel_diff']:.2e}; "
            f"max eps_p {pic['max_eps_p']:.4f}; "
            f"Newton rate FEM {fem_['newton_rate']:.2f} PIC {pic['newton_rate']:.2f}"
        )
    return summary


if __name__ == "__main__":
    main()
