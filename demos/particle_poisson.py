# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # Poisson with a particle-carried discontinuous conductivity
#
# In the particle-in-cell finite element method the material lives on the particles:
# each particle knows which phase it belongs to, and the element integrals are sums
# over the particles of the cell. An interface between two materials can therefore
# cut straight through the elements; a cell that is 30 % inclusion simply has about
# 30 % of its particles (weighted by their integration weights) in the inclusion —
# the point of Fig. 7 of Moresi, Dufour & Mühlhaus (2003).
#
# We solve
#
# $$
# -\nabla\cdot(k\,\nabla u) = 1 \ \text{in}\ \Omega=(0,1)^2,\qquad u = 0\ \text{on}\ \partial\Omega,
# $$
#
# with $k = 100$ inside the disc $|x - c| < r$ ($c = (0.52, 0.47)$, $r = 0.3$) and
# $k = 1$ outside. The circle cuts through the cells of the mesh everywhere. Three
# ways to integrate the stiffness on the same P1 mesh are compared:
#
# * **particles**: a particle field ``k`` (the exact indicator at each particle),
#   integrated through ``swarm.dx`` with ``swarm.ufl_field("k")``, for several
#   particle counts per cell and weight schemes;
# * **DG0 midpoint**: standard Gauss FEM with $k$ interpolated to DG0 (its value at
#   the cell midpoint — the usual "one material per element" model);
# * **DG0 average**: standard FEM with the exact cell average of $k$ (what the
#   particle integral tends to, for P1, as the particle count grows);
#
# against a **reference** solution on a 4x finer mesh with P2 elements and $k$ taken
# from the exact indicator (a UFL conditional) at degree-8 quadrature points.
#
# Outputs in ``output/particle_poisson/`` (or ``--output``): ``summary.json``,
# ``solution.png``, ``particles.png``, ``errors.png``, ``solution.bp`` (VTX, ParaView)
# and ``particles.pvd`` (the swarm with its ``k`` field).
#
# Run with ``mpiexec -n 2 python demos/particle_poisson.py [--size tiny|small|paper]``.

# %%
"""Poisson with a particle-carried discontinuous conductivity: particles vs DG0 vs reference."""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

from mpi4py import MPI

import dolfinx
import dolfinx.fem.petsc
import dolfinx.io
import numpy as np
import ufl
from dolfinx import fem

import mpic_fenicsx
from mpic_fenicsx import Swarm
from mpic_fenicsx.compat import versions
from mpic_fenicsx.quadrature.weights import moment_dimension, weight_report

SIZES = {
    # coarse cells per side, particles per cell to try, weight schemes to try
    "tiny": {"n": 8, "per_cell": [4, 16], "schemes": ["volume", "voronoi", "moment:1"]},
    "small": {"n": 32, "per_cell": [4, 16, 64], "schemes": ["volume", "voronoi", "moment:1"]},
    "paper": {
        "n": 64,
        "per_cell": [4, 16, 64, 256],
        "schemes": ["volume", "voronoi", "moment:1", "moment:2"],
    },
}
CENTRE = (0.52, 0.47)
RADIUS = 0.3
LU = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}


def parse(argv=None) -> argparse.Namespace:
    """Parse the command line (size, seed, inside conductivity, refinement, output folder)."""
    p = argparse.ArgumentParser(
        description="Poisson with a particle-carried discontinuous conductivity"
    )
    p.add_argument("--size", choices=sorted(SIZES), default="small")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--k-inside", type=float, default=100.0)
    p.add_argument("--refine", type=int, default=4, help="reference mesh is this many times finer")
    p.add_argument("--output", default="output/particle_poisson")
    return p.parse_args(argv)


# %% [markdown]
# ## The conductivity
#
# The same indicator is used three ways: evaluated at particles (NumPy), at cell
# midpoints (DG0 interpolation), and at quadrature points (UFL conditional).


# %%
def inside(x: np.ndarray) -> np.ndarray:
    """True where points (n, >= 2) lie in the disc."""
    return (x[:, 0] - CENTRE[0]) ** 2 + (x[:, 1] - CENTRE[1]) ** 2 < RADIUS**2


def k_ufl(mesh, k_in: float):
    """The conductivity as a UFL conditional: ``k_in`` inside the disc, 1 outside."""
    x = ufl.SpatialCoordinate(mesh)
    r2 = (x[0] - CENTRE[0]) ** 2 + (x[1] - CENTRE[1]) ** 2
    return ufl.conditional(ufl.lt(r2, RADIUS**2), k_in, 1.0)


# %% [markdown]
# ## One solver for all variants
#
# ``mpic_fenicsx.LinearProblem`` is ``dolfinx.fem.petsc.LinearProblem`` compiling its
# forms with ``mpic_fenicsx.form``: forms over ``swarm.dx`` get particle quadrature,
# all others go to DOLFINx unchanged.


# %%
def boundary_bc(V):
    """Homogeneous Dirichlet condition on the whole boundary for the space ``V``."""
    mesh = V.mesh
    mesh.topology.create_connectivity(1, 2)
    facets = dolfinx.mesh.exterior_facet_indices(mesh.topology)
    return fem.dirichletbc(0.0, fem.locate_dofs_topological(V, 1, facets), V)


def solve(V, k, dx, name: str) -> fem.Function:
    """Collective. Solve ``-div(k grad u) = 1``, ``u = 0`` on the boundary, by LU.

    Args:
        V: The P1 or P2 space of ``u``.
        k: The conductivity (a UFL expression or a particle field).
        dx: The measure of both forms (``ufl.dx`` with a degree, or ``swarm.dx``).
        name: The name of the solution, also in its PETSc options prefix.

    Returns:
        The solution.
    """
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    a = k * ufl.inner(ufl.grad(u), ufl.grad(v)) * dx
    L = fem.Constant(V.mesh, 1.0) * v * dx
    problem = mpic_fenicsx.LinearProblem(
        a, L, bcs=[boundary_bc(V)], petsc_options=LU, petsc_options_prefix=f"pp_{name}_"
    )
    uh = problem.solve()
    uh.name = name
    return uh


# %% [markdown]
# ## Errors against the reference
#
# The coarse mesh is nested in the fine one (``create_unit_square`` with the same
# diagonal direction), so a coarse P1 function is interpolated *exactly* into the fine
# P2 space. The energy norm uses the exact $k$:
# $\|e\|_E^2 = \int_\Omega k\,|\nabla e|^2\,\mathrm dx$; both errors are relative.


# %%
class Reference:
    """The P2 reference solution on a finer mesh and relative errors against it.

    Construction is collective: it solves on an ``n`` x ``n`` unit square with P2 and
    degree-8 quadrature.

    Args:
        comm: The communicator of the mesh.
        n: Cells per side of the reference mesh.
        k_in: The conductivity inside the disc.
    """

    def __init__(self, comm, n: int, k_in: float):
        self.mesh = dolfinx.mesh.create_unit_square(comm, n, n)
        self.V = fem.functionspace(self.mesh, ("Lagrange", 2))
        self.k = k_ufl(self.mesh, k_in)
        self.dx = ufl.dx(metadata={"quadrature_degree": 8})
        self.u = solve(self.V, self.k, self.dx, "reference")
        self.l2_ref, self.e_ref = self.norms(self.u)
        tdim = self.mesh.topology.dim
        self.cells = np.arange(self.mesh.topology.index_map(tdim).size_local, dtype=np.int32)
        self._data = {}

    def norms(self, w) -> tuple[float, float]:
        """Collective. The L2 norm and the energy norm (exact ``k``) of ``w``."""
        comm = self.mesh.comm
        l2 = comm.allreduce(fem.assemble_scalar(fem.form(w * w * self.dx)), op=MPI.SUM)
        en = comm.allreduce(
            fem.assemble_scalar(fem.form(self.k * ufl.inner(ufl.grad(w), ufl.grad(w)) * self.dx)),
            op=MPI.SUM,
        )
        return math.sqrt(l2), math.sqrt(en)

    def errors(self, uh: fem.Function) -> dict:
        """Collective. Relative L2 and energy errors of a coarse solution.

        Args:
            uh: A solution on a mesh nested in the reference mesh, interpolated exactly
                into the reference space.

        Returns:
            ``{"l2_rel_err": ..., "energy_rel_err": ...}``.
        """
        key = id(uh.function_space)
        if key not in self._data:
            self._data[key] = fem.create_interpolation_data(
                self.V, uh.function_space, self.cells, padding=1e-10
            )
        w = fem.Function(self.V)
        w.interpolate_nonmatching(uh, self.cells, self._data[key])
        w.x.scatter_forward()
        w.x.array[:] -= self.u.x.array
        l2, en = self.norms(w)
        return {"l2_rel_err": l2 / self.l2_ref, "energy_rel_err": en / self.e_ref}


# %% [markdown]
# ## Pictures
#
# Rank 0 gathers dof coordinates, values and particles and draws them with
# matplotlib's off-screen ``Agg`` backend.


# %%
def _plt():
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _circle(ax):
    t = np.linspace(0, 2 * np.pi, 200)
    ax.plot(CENTRE[0] + RADIUS * np.cos(t), CENTRE[1] + RADIUS * np.sin(t), "w--", lw=0.8)


def picture_solution(uh: fem.Function, path: Path, title: str) -> None:
    """Collective. Rank 0 draws a filled contour plot of ``uh`` with the circle to ``path``."""
    V = uh.function_space
    nl = V.dofmap.index_map.size_local
    comm = V.mesh.comm
    xy = comm.gather(V.tabulate_dof_coordinates()[:nl, :2], root=0)
    val = comm.gather(uh.x.array[:nl].copy(), root=0)
    if comm.rank != 0:
        return
    plt = _plt()
    xy, val = np.concatenate(xy), np.concatenate(val)
    fig, ax = plt.subplots(figsize=(5.4, 4.6), dpi=120)
    tc = ax.tricontourf(xy[:, 0], xy[:, 1], val, levels=24, cmap="viridis")
    fig.colorbar(tc, ax=ax, label="u")
    _circle(ax)
    ax.set_aspect("equal")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def picture_particles(swarm: Swarm, n: int, path: Path) -> None:
    """Collective. Rank 0 draws the particles coloured by log10 k over the n x n mesh."""
    comm = swarm.comm
    x = comm.gather(swarm.x, root=0)
    k = comm.gather(swarm.fields["k"], root=0)
    if comm.rank != 0:
        return
    plt = _plt()
    x, k = np.concatenate(x), np.concatenate(k)
    fig, ax = plt.subplots(figsize=(5, 5), dpi=120)
    for g in np.linspace(0, 1, n + 1):  # the mesh lines (and diagonals) of create_unit_square
        ax.plot([g, g], [0, 1], color="0.7", lw=0.3)
        ax.plot([0, 1], [g, g], color="0.7", lw=0.3)
    for s in np.linspace(-1, 1, 2 * n + 1):
        ax.plot([max(0, -s), min(1, 1 - s)], [max(0, s), min(1, 1 + s)], color="0.85", lw=0.2)
    ax.scatter(
        x[:, 0],
        x[:, 1],
        c=np.log10(k),
        s=max(0.3, 3000.0 / max(len(x), 1)),
        cmap="coolwarm",
        linewidths=0,
    )
    ax.set_aspect("equal")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(f"particles coloured by log10 k ({len(x)} particles)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def picture_errors(rows: list[dict], baselines: dict, path: Path) -> None:
    """Plot the particle errors against particles per cell, with the DG0 baselines."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8), dpi=120)
    for ax, key in zip(axes, ("l2_rel_err", "energy_rel_err")):
        for scheme in sorted({r["scheme"] for r in rows}):
            rr = [r for r in rows if r["scheme"] == scheme]
            ax.loglog(
                [r["per_cell"] for r in rr],
                [r[key] for r in rr],
                "o-",
                label=f"particles, {scheme}",
            )
        for (name, b), style in zip(baselines.items(), ("k--", "k:")):
            ax.axhline(b[key], ls=style[1:], color="k", label=name)
        ax.set_xlabel("particles per cell")
        ax.set_ylabel(key.replace("_", " "))
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# %% [markdown]
# ## The run


# %%
def main(argv=None) -> dict:
    """Collective. Run the demo, write its outputs and return the summary."""
    args = parse(argv)
    comm = MPI.COMM_WORLD
    cfg = SIZES[args.size]
    out = Path(args.output)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    t0 = time.perf_counter()
    n = cfg["n"]
    mesh = dolfinx.mesh.create_unit_square(comm, n, n)
    V = fem.functionspace(mesh, ("Lagrange", 1))
    tdim = mesh.topology.dim
    ncells = mesh.topology.index_map(tdim).size_global

    # %% [markdown]
    # Reference, and the two DG0 baselines. ``dolfinx.fem.Function.interpolate`` into
    # DG0 evaluates at the cell midpoint; the cell average is the L2 projection onto
    # DG0 of the exact indicator, integrated at degree-12 points.

    # %%
    ref = Reference(comm, args.refine * n, args.k_inside)
    Q = fem.functionspace(mesh, ("DG", 0))
    k_mid = fem.Function(Q, name="k_midpoint")
    k_mid.interpolate(lambda x: np.where(inside(x.T), args.k_inside, 1.0))
    q = ufl.TestFunction(Q)
    dxh = ufl.dx(metadata={"quadrature_degree": 12})
    num = fem.assemble_vector(fem.form(k_ufl(mesh, args.k_inside) * q * dxh))
    vol = fem.assemble_vector(fem.form(q * dxh))
    k_avg = fem.Function(Q, name="k_average")
    nq = Q.dofmap.index_map.size_local  # owned cells are complete; ghosts come by scatter
    k_avg.x.array[:nq] = num.array[:nq] / vol.array[:nq]
    k_avg.x.scatter_forward()
    ka = k_avg.x.array[:nq]
    cut = comm.allreduce(int(np.count_nonzero((ka > 1 + 1e-9) & (ka < args.k_inside - 1e-9))))
    dx = ufl.dx(metadata={"quadrature_degree": 2})
    baselines = {
        "DG0 midpoint": ref.errors(solve(V, k_mid, dx, "dg0_midpoint")),
        "DG0 average": ref.errors(solve(V, k_avg, dx, "dg0_average")),
    }

    # %% [markdown]
    # ## Particles
    #
    # For each particle count, one random swarm (rank-independent layout); the field
    # ``k`` is the exact indicator at each particle. The stiffness integrates
    # ``swarm.ufl_field("k")`` at the particles; the weight scheme only changes
    # ``swarm.weights``, the compiled form is the same.

    # %%
    rows = []
    best = None
    for ppc in cfg["per_cell"]:
        swarm = Swarm.fill(mesh, ppc, layout="random", seed=args.seed)
        swarm.add_field("k")
        swarm.fields["k"][:] = np.where(inside(swarm.x), args.k_inside, 1.0)
        for scheme in cfg["schemes"]:
            if (
                scheme.startswith("moment:")
                and moment_dimension(mesh.basix_cell(), int(scheme[7:])) > ppc
            ):
                continue  # no cell holds dim P_k particles: set_weights refuses the degree
            swarm.set_weights(scheme)
            ts = time.perf_counter()
            uh = solve(V, swarm.ufl_field("k"), swarm.dx, "u_particles")
            ts = comm.allreduce(time.perf_counter() - ts, op=MPI.MAX)
            rep = weight_report(swarm)
            row = {
                "per_cell": ppc,
                "scheme": scheme,
                **ref.errors(uh),
                "fallback_cells": rep["fallbacks"],
                "solve_s": ts,
            }
            rows.append(row)
            if best is None or row["energy_rel_err"] < best[0]["energy_rel_err"]:
                best = (row, uh, swarm)
        if ppc == cfg["per_cell"][-1]:
            last_swarm = swarm
    runtime = time.perf_counter() - t0

    # %% [markdown]
    # ## Output

    # %%
    row, uh, _ = best
    picture_solution(
        uh, out / "solution.png", f"u, particles ({row['per_cell']}/cell, {row['scheme']})"
    )
    picture_particles(last_swarm, n, out / "particles.png")
    last_swarm.write(str(out / "particles"))
    u_mid = solve(V, k_mid, dx, "u_dg0_midpoint")
    with dolfinx.io.VTXWriter(comm, str(out / "solution.bp"), [uh, u_mid], engine="BP4") as w:
        w.write(0.0)
    if comm.rank == 0:
        picture_errors(rows, baselines, out / "errors.png")
    summary = {
        "demo": "particle_poisson",
        "cells": int(ncells),
        "cut_cells": cut,
        "dofs": int(V.dofmap.index_map.size_global),
        "reference_dofs": int(ref.V.dofmap.index_map.size_global),
        "baselines": baselines,
        "particles": rows,
        "best": {k: row[k] for k in ("per_cell", "scheme", "l2_rel_err", "energy_rel_err")},
        "runtime_s": runtime,
        "ranks": comm.size,
        "parameters": {
            **vars(args),
            **cfg,
            "centre": CENTRE,
            "radius": RADIUS,
            "element": "P1",
            "reference": f"P2 on {args.refine * n}x{args.refine * n}, k at degree-8 points",
        },
        "seeds": {"fill": args.seed},
        "versions": versions(),
        "mpic_fenicsx": mpic_fenicsx.__version__,
    }
    if comm.rank == 0:
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        print(
            f"particle_poisson ({args.size}, {comm.size} rank(s)): {ncells} cells, "
            f"{cut} cut by the interface"
        )
        print(f"{'variant':>24} {'L2 rel err':>11} {'energy rel err':>15}")
        for name, b in baselines.items():
            print(f"{name:>24} {b['l2_rel_err']:>11.3e} {b['energy_rel_err']:>15.3e}")
        for r in rows:
            print(
                f"{str(r['per_cell']) + '/cell ' + r['scheme']:>24} "
                f"{r['l2_rel_err']:>11.3e} {r['energy_rel_err']:>15.3e}"
            )
        print(json.dumps({"best": summary["best"], "runtime_s": runtime}))
    return summary


# %% [markdown]
# ## What the numbers say
#
# ``--size small`` (32x32 P1 triangles, 121 of 2048 cells cut by the circle, 1 and 2
# ranks give the same numbers to 1e-11):
#
# | variant | L2 rel. err. | energy rel. err. |
# |---|---|---|
# | DG0 midpoint (Gauss FEM) | 1.64e-2 | 0.439 |
# | DG0 cell average (Gauss FEM) | 4.12e-2 | 0.171 |
# | particles, 4/cell (volume / voronoi / moment:1) | 3.84e-2 / 3.74e-2 / 3.74e-2 | 0.185 |
# | particles, 16/cell | 3.93e-2 / 3.86e-2 / 3.92e-2 | 0.179 |
# | particles, 64/cell | 4.05e-2 / 4.05e-2 / 4.07e-2 | 0.171 |
#
# * In the energy norm the particles are 2.4x better than one material per element
#   already at 4 particles per cell: each cut cell gets the share of inclusion its
#   particles see, not all or nothing.
# * For P1 on affine cells the stiffness of a cell is
#   $(\sum_p w_p k_p)\,\nabla\phi_i\cdot\nabla\phi_j$, so the particle solution
#   tends to the *cell-average* (arithmetic) solution as the count grows; the weight
#   scheme matters little here because the integrand is an indicator, not a
#   polynomial (it matters for smooth integrands: see ``benchmarks/assembly.py``).
# * The L2 error of the arithmetic average is *larger* than the midpoint one: with
#   $k_{in}/k_{out} = 100$, averaging makes every cut cell nearly as stiff as the
#   inclusion, which enlarges the inclusion by about half a cell; the midpoint rule's
#   all-or-nothing errors partly cancel in u. This is the known weakness of
#   arithmetic averaging for high-contrast coefficients (harmonic averaging of k, or
#   a finer mesh, is the usual remedy) and not a quadrature error.
# * The reference (P2, 4x finer, unfitted interface too) has its own interface error,
#   so differences below a few percent of the errors above are not significant.


if __name__ == "__main__":
    os.environ.setdefault("MPLBACKEND", "Agg")
    main()
