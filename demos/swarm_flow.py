# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # Material particles in a reversing vortex
#
# In the particle-in-cell finite element method of Moresi et al. (2003) the material
# history lives on Lagrangian particles that also serve as the integration points of
# the finite element mesh. This demo shows the particle half of the method on its own:
#
# * a unit square is filled with particles carrying a material index (horizontal
#   stripes, an ``int32`` field) and their initial height (a ``float64`` field);
# * the particles are advected with classic RK4 through LeVeque's *single vortex*
#   $\mathbf u = (-\sin^2(\pi x)\sin(2\pi y),\ \sin(2\pi x)\sin^2(\pi y))\cos(\pi t/T)$,
#   a divergence-free flow that winds the stripes into a spiral and unwinds them,
#   so every particle comes back to its start at $t = T$;
# * particles migrate between MPI ranks as they cross partition boundaries, and a
#   `PopulationControl` keeps between ``min`` and ``max`` particles in every cell
#   (splitting, deleting and injecting particles as the flow stretches the stripes).
#
# The return-to-start error of the particles that were never created or deleted
# measures the time integration error. Outputs go to ``output/swarm_flow/``: PNG
# pictures, ParaView particle files (``particles.pvd``) and ``summary.json``.
#
# Run with ``mpiexec -n 2 python demos/swarm_flow.py [--size tiny|small|paper]``.

# %%
"""Material particles in a reversing vortex: RK4 advection, migration, population control."""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from mpi4py import MPI

import dolfinx
import numpy as np

import mpic_fenicsx
from mpic_fenicsx import PopulationControl, Swarm
from mpic_fenicsx.compat import versions

SIZES = {
    # cells per side, particles per cell, time steps per period
    "tiny": {"n": 10, "per_cell": 6, "steps": 60},
    "small": {"n": 40, "per_cell": 9, "steps": 240},
    "paper": {"n": 100, "per_cell": 16, "steps": 960},
}


def parse(argv=None) -> argparse.Namespace:
    """Parse the command line (size, seed, RK order, period, stripes, output folder)."""
    p = argparse.ArgumentParser(description=__doc__ or "Particles in a reversing vortex")
    p.add_argument("--size", choices=sorted(SIZES), default="small")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--order", type=int, choices=[1, 2, 3, 4], default=4)
    p.add_argument("--period", type=float, default=4.0, help="period T of the reversing vortex")
    p.add_argument("--stripes", type=int, default=6)
    p.add_argument("--output", default="output/swarm_flow")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


# %% [markdown]
# ## The flow
#
# The stream function $\psi = \sin^2(\pi x)\sin^2(\pi y)\cos(\pi t/T)/\pi$ gives a
# divergence-free velocity with zero normal component on the boundary. Its time factor
# is antisymmetric about $T/2$, so the flow map over one period is the identity.


# %%
def single_vortex(T: float):
    """LeVeque's single vortex, reversed at ``T / 2``.

    Args:
        T: The period: the flow map from 0 to ``T`` is the identity.

    Returns:
        The velocity ``u(x, t)`` of points ``x`` of shape (n, >= 2), shape (n, 2).
    """

    def u(x: np.ndarray, t: float) -> np.ndarray:
        px, py = np.pi * x[:, 0], np.pi * x[:, 1]
        f = np.cos(np.pi * t / T)
        return np.stack(
            [-(np.sin(px) ** 2) * np.sin(2 * py) * f, np.sin(2 * px) * np.sin(py) ** 2 * f], axis=1
        )

    return u


# %% [markdown]
# ## Pictures
#
# Rank 0 gathers the positions and materials and draws them with matplotlib's
# off-screen ``Agg`` backend.


# %%
def picture(swarm: Swarm, path: Path, title: str) -> None:
    """Collective. Rank 0 draws the particles coloured by material to ``path``."""
    comm = swarm.comm
    x = comm.gather(swarm.x, root=0)
    m = comm.gather(swarm.fields["material"], root=0)
    if comm.rank != 0:
        return
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    x, m = np.concatenate(x), np.concatenate(m)
    fig, ax = plt.subplots(figsize=(5, 5), dpi=120)
    ax.scatter(
        x[:, 0], x[:, 1], c=m, s=max(0.5, 2000.0 / max(len(x), 1)), cmap="viridis", linewidths=0
    )
    ax.set_aspect("equal")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def per_cell_range(swarm: Swarm) -> tuple[int, int]:
    """Collective. The fewest and the most particles in any owned cell, over all ranks."""
    ppc = swarm.particles_per_cell
    lo = swarm.comm.allreduce(int(ppc.min()) if len(ppc) else 1 << 30, op=MPI.MIN)
    hi = swarm.comm.allreduce(int(ppc.max()) if len(ppc) else 0, op=MPI.MAX)
    return lo, hi


# %% [markdown]
# ## The run


# %%
def main(argv=None) -> dict:
    """Collective. Run the demo, write pictures, particle files and ``summary.json``."""
    args = parse(argv)
    comm = MPI.COMM_WORLD
    cfg = SIZES[args.size]
    out = Path(args.output)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    t0 = time.perf_counter()

    mesh = dolfinx.mesh.create_unit_square(comm, cfg["n"], cfg["n"])
    swarm = Swarm.fill(mesh, cfg["per_cell"], layout="random", seed=args.seed)
    swarm.add_field("material", dtype=np.int32)
    swarm.add_field("height")
    swarm.fields["material"][:] = np.minimum(
        (swarm.x[:, 1] * args.stripes).astype(np.int32), args.stripes - 1
    )
    swarm.fields["height"][:] = swarm.x[:, 1]
    count_in = swarm.num_global
    first_new_id = swarm._next_id  # particles created later have ids >= this
    x_start = {"ids": swarm.ids.copy(), "x": swarm.x.copy()}

    pmin, pmax = max(1, cfg["per_cell"] // 3), 3 * cfg["per_cell"]
    pc = PopulationControl(pmin, pmax, seed=args.seed).attach(swarm)

    T, nsteps = args.period, cfg["steps"]
    dt = T / nsteps
    u = single_vortex(T)
    picture(swarm, out / "before.png", "t = 0")
    swarm.write(str(out / "particles"), 0.0)

    # %% [markdown]
    # Each step advects with RK4 (every stage point is located, across ranks if need
    # be), relocates, migrates, and runs the population control.

    # %%
    bar = None
    if comm.rank == 0 and not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=nsteps, desc="swarm_flow", unit="step")
    migrated = removed = 0
    nout = 8
    for i in range(nsteps):
        c = swarm.advect(u, dt, order=args.order, t=i * dt)
        migrated += c.migrated
        removed += c.removed
        if (i + 1) == nsteps // 2:
            picture(swarm, out / "middle.png", f"t = T/2 = {T / 2:g}")
        if (i + 1) % max(1, nsteps // nout) == 0:
            swarm.write(str(out / "particles"), (i + 1) * dt)
        if bar is not None:
            bar.update()
    if bar is not None:
        bar.close()
    picture(swarm, out / "after.png", f"t = T = {T:g}")
    runtime = time.perf_counter() - t0

    # %% [markdown]
    # ## Return-to-start error
    #
    # Compare, by id, the particles that exist from start to end (never deleted, not
    # created by splitting or injection) with their initial positions.

    # %%
    ids0 = np.concatenate(comm.allgather(x_start["ids"]))
    x0 = np.concatenate(comm.allgather(x_start["x"]))
    keep = swarm.ids < first_new_id
    ids1 = np.concatenate(comm.allgather(swarm.ids[keep]))
    x1 = np.concatenate(comm.allgather(swarm.x[keep]))
    o0, o1 = np.argsort(ids0), np.argsort(ids1)
    ids0, x0, ids1, x1 = ids0[o0], x0[o0], ids1[o1], x1[o1]
    x0 = x0[np.searchsorted(ids0, ids1)]
    err = np.linalg.norm(x1 - x0, axis=1)
    lo, hi = per_cell_range(swarm)
    count_out = swarm.num_global
    tot = pc.totals
    summary = {
        "demo": "swarm_flow",
        "count_in": count_in,
        "count_out": count_out,
        "count_balanced": count_out
        == count_in + tot["split"] + tot["injected"] - tot["deleted"] - removed,
        "removed_outside": removed,
        "migrated": migrated,
        "min_per_cell": lo,
        "max_per_cell": hi,
        "population": dict(tot),
        "compared_particles": len(err),
        "return_error_max": float(err.max()) if len(err) else 0.0,
        "return_error_rms": float(np.sqrt(np.mean(err**2))) if len(err) else 0.0,
        "runtime_s": runtime,
        "ranks": comm.size,
        "parameters": {
            **vars(args),
            **cfg,
            "dt": dt,
            "min_per_cell": pmin,
            "max_per_cell": pmax,
            "cells": int(mesh.topology.index_map(2).size_global),
        },
        "seeds": {"fill": args.seed, "population": args.seed},
        "versions": versions(),
        "mpic_fenicsx": mpic_fenicsx.__version__,
    }
    if comm.rank == 0:
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        print(
            json.dumps(
                {
                    k: summary[k]
                    for k in (
                        "count_in",
                        "count_out",
                        "min_per_cell",
                        "max_per_cell",
                        "return_error_max",
                        "return_error_rms",
                        "runtime_s",
                    )
                }
            )
        )
    return summary


if __name__ == "__main__":
    os.environ.setdefault("MPLBACKEND", "Agg")
    main()
