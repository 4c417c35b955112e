"""Analytic and multi-sinker Stokes cases of ``benchmarks/stokes.py``.

* :func:`inclusion_solution`: the circular inclusion of Schmid & Podladchikov (2003) in
  pure shear at infinity, in the complex-potential form that Duretz, May, Gerya &
  Tackley (2011) use for their benchmark. A disc of radius ``r_c`` and viscosity
  ``eta_c`` in a matrix of viscosity ``eta_m``, far-field strain rate ``e`` (``u = e x``,
  ``v = -e y``). With ``z = x + i y``, ``A = eta_m (eta_c - eta_m) / (eta_c + eta_m)``:

  - inside (``|z| < r_c``): ``u + i v = 2 e eta_m / (eta_c + eta_m) conj(z)``, ``p = 0``;
  - outside: ``phi = -2 e A r_c^2 / z``, ``psi = -2 e eta_m z - 2 e A r_c^4 / z^3``,
    ``2 eta_m (u + i v) = phi - z conj(phi') - conj(psi)``, ``p = -2 Re(phi')``.

  Written out (``r^2 = x^2 + y^2``, ``B = e A / eta_m``)::

      u = e x + B (-r_c^2 x / r^2 + (r_c^4 / r^6 - r_c^2 / r^4) (x^3 - 3 x y^2))
      v = -e y + B (r_c^2 y / r^2 + (r_c^4 / r^6 - r_c^2 / r^4) (3 x^2 y - y^3))
      p = -4 e A r_c^2 (x^2 - y^2) / r^4

  Checked symbolically: both pieces solve the Stokes equations, velocity and traction
  are continuous on ``|z| = r_c``, and the far field is the pure shear.

* :func:`multi_sinker`: ``k`` discs (radius 0.05 in the unit square, centres from a
  seeded generator, overlaps allowed as in May et al. 2015) of viscosity ``contrast``
  and density 1 in a matrix of viscosity 1 and density 0, no slip on all walls,
  particle-carried (16 random particles per triangle, ``moment:1`` weights).
"""

from __future__ import annotations

import time
import warnings

from mpi4py import MPI

import dolfinx
import numpy as np
import ufl

from mpic_fenicsx import Swarm
from mpic_fenicsx.solvers.bcs import no_slip, prescribed_velocity
from mpic_fenicsx.solvers.stokes import StokesSolver

comm = MPI.COMM_WORLD
RC = 0.2  # inclusion radius in the box [-1, 1]^2 (its boundary cuts cells on every mesh)


def inclusion_solution(
    x, y, eta_c: float, eta_m: float = 1.0, rc: float = RC, e: float = 1.0, lib=np
):
    """(u, v, p) of the circular inclusion at points (x, y).

    ``lib`` is numpy (arrays) or :mod:`ufl` (spatial coordinates).
    """
    A = eta_m * (eta_c - eta_m) / (eta_c + eta_m)
    B = e * A / eta_m
    r2 = x**2 + y**2
    g = rc**4 / r2**3 - rc**2 / r2**2
    uo = e * x + B * (-(rc**2) * x / r2 + g * (x**3 - 3 * x * y**2))
    vo = -e * y + B * (rc**2 * y / r2 + g * (3 * x**2 * y - y**3))
    po = -4 * e * A * rc**2 * (x**2 - y**2) / r2**2
    k = 2 * e * eta_m / (eta_c + eta_m)
    if lib is np:
        inside = r2 < rc**2
        return np.where(inside, k * x, uo), np.where(inside, -k * y, vo), np.where(inside, 0.0, po)
    inside = ufl.lt(r2, rc**2)
    return (
        ufl.conditional(inside, k * x, uo),
        ufl.conditional(inside, -k * y, vo),
        ufl.conditional(inside, 0.0, po),
    )


def _l2(msh, a, degree: int = 8) -> float:
    dxh = ufl.dx(domain=msh, metadata={"quadrature_degree": degree})
    return float(
        np.sqrt(
            msh.comm.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(ufl.inner(a, a) * dxh)))
        )
    )


def inclusion(n: int, eta_c: float, quadrature: str, per_cell: int = 16) -> dict:
    """The circular inclusion, P2-P1 on n x n (right-diagonal) triangles of [-1, 1]^2.

    The analytic velocity is on the whole boundary (closed box: zero-mean pressure),
    solved with MUMPS. The viscosity is read at Gauss points of degree 4
    (``quadrature="gauss"``) or at ``per_cell`` random particles with ``moment:2``
    weights (``"particles"``). Returns the relative L2 errors of velocity and pressure
    (pressure against the analytic one minus its mean).
    """
    msh = dolfinx.mesh.create_rectangle(
        comm, [[-1, -1], [1, 1]], [n, n], dolfinx.mesh.CellType.triangle
    )
    if quadrature == "gauss":
        sw = Swarm.gauss(msh, 4)
    else:
        sw = Swarm.fill(msh, per_cell, seed=7)
        sw.set_weights("moment:2")
    r2 = np.sum(sw.x[:, :2] ** 2, axis=1)
    sw.add_field("eta_eff")
    sw.fields["eta_eff"][:] = np.where(r2 < RC**2, eta_c, 1.0)

    def bc(x):
        u, v, _ = inclusion_solution(x[0], x[1], eta_c)
        return np.vstack([u, v])

    st = StokesSolver(sw, [prescribed_velocity("all", bc)], solver="direct", true_residual_tol=1e-4)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        info = st.solve()
    dt = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    X = ufl.SpatialCoordinate(msh)
    ue, ve, pe = inclusion_solution(X[0], X[1], eta_c, lib=ufl)
    area = 4.0
    one = dolfinx.fem.Constant(msh, 1.0)
    pmean = (
        comm.allreduce(
            dolfinx.fem.assemble_scalar(
                dolfinx.fem.form(pe * one * ufl.dx(domain=msh, metadata={"quadrature_degree": 8}))
            )
        )
        / area
    )
    uvec = ufl.as_vector([ue, ve])
    eu = _l2(msh, st.u - uvec) / _l2(msh, uvec)
    ep = _l2(msh, st.p - (pe - pmean)) / _l2(msh, pe - pmean)
    return {
        "n": n,
        "eta_c": eta_c,
        "quadrature": quadrature,
        "u_l2_rel": eu,
        "p_l2_rel": ep,
        "true_residual": info.get("true_residual"),
        "time_s": dt,
    }


def sinker_centres(k: int, seed: int = 2, dim: int = 2) -> np.ndarray:
    """K centres in [0.1, 0.9]^dim from a seeded generator (the same on every rank)."""
    return np.random.default_rng(seed).uniform(0.1, 0.9, size=(k, dim))


def multi_sinker(
    n: int,
    k: int,
    contrast: float,
    solver: str = "fieldsplit",
    schur: str | None = None,
    petsc_options: dict | None = None,
    radius: float = 0.05,
    per_cell: int = 16,
    elements: str = "P2-P1",
    dim: int = 2,
    width: float = 0.0,
    **solver_kwargs,
) -> dict:
    """One solve of the k-sinker problem with the element pair ``elements``.

    The mesh has n x n (x n for ``dim=3``) simplices; ``solver_kwargs`` go to
    :class:`StokesSolver`. With ``width`` > 0 the sinkers' edge is smooth: the indicator
    ``phi = 1 / (1 + exp((d - radius) / width))`` of the distance d to the nearest
    centre gives ``eta = contrast**phi`` and ``rho = phi`` (0: the sharp disc). Returns
    iterations, inner-solve counts, time and whether it converged (a failure is recorded
    with its message, never a number).
    """
    if dim == 3:
        msh = dolfinx.mesh.create_unit_cube(comm, n, n, n)
    else:
        msh = dolfinx.mesh.create_unit_square(comm, n, n)
    sw = Swarm.fill(msh, per_cell, seed=1)
    sw.set_weights("moment:1")
    c = sinker_centres(k, dim=dim)
    d2 = (
        np.min(np.sum((sw.x[:, None, :dim] - c[None, :, :]) ** 2, axis=2), axis=1)
        if len(sw.x)
        else np.zeros(0)
    )
    if width > 0.0:
        z = np.clip((np.sqrt(d2) - radius) / width, -700.0, 700.0)
        phi = 1.0 / (1.0 + np.exp(z))
    else:
        phi = (d2 < radius**2).astype(float)
    sw.add_field("eta_eff")
    sw.fields["eta_eff"][:] = np.where(phi == 1.0, contrast, contrast**phi)
    sw.add_field("rho")
    sw.fields["rho"][:] = phi
    opts = {"ksp_max_it": 500, "ksp_rtol": 1e-8}
    opts.update(petsc_options or {})
    st = StokesSolver(
        sw,
        [no_slip("all")],
        solver=solver,
        schur=schur,
        elements=elements,
        petsc_options=opts if solver == "fieldsplit" else None,
        **solver_kwargs,
    )
    comm.barrier()
    t0 = time.perf_counter()
    out = {
        "n": n,
        "sinkers": k,
        "contrast": contrast,
        "solver": solver,
        "schur": st.schur if solver == "fieldsplit" else None,
        "elements": elements,
        "dim": dim,
        "width": width,
        "dofs": int(st.constraint.layout.n_global),
    }
    try:
        info = st.solve()
        out.update(
            converged=True,
            iterations=int(info["ksp_iterations"]),
            reason=info["reason"],
            capped_inner_solves=int(info.get("capped_inner_solves", 0)),
            inner_iterations=int(info.get("inner_iterations", 0)),
            inner_max_iterations=int(info.get("inner_max_iterations", 0)),
        )
    except RuntimeError as e:
        li = st.last_info
        out.update(
            converged=False,
            iterations=None,
            reason=str(e)[:300],
            capped_inner_solves=int(li.get("capped_inner_solves", 0)),
            inner_iterations=int(li.get("inner_iterations", 0)),
            inner_max_iterations=int(li.get("inner_max_iterations", 0)),
        )
    out["time_s"] = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    return out
