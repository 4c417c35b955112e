"""The true-residual check of a linear solve, and what to say when it fails.

A particle rule can make a stiffness matrix singular: a degree-2 element with one
particle per cell has a per-cell gradient of rank 2 where the element needs 5, and
the assembled matrix has spurious zero-energy modes. A direct solver then returns a
"solution" of arbitrary size with no error. :func:`check_solve` measures
``|b - A x| / |b|`` after the solve and raises where it is not small, with a hint that
counts the cells with too few particles for the element.

Collective: :func:`check_solve` and :func:`particle_count_hint` (norms and counts are
global). Not collective: :func:`min_particles_for_gradient`.
"""

from __future__ import annotations

import math

from mpi4py import MPI

import numpy as np

__all__ = ["check_solve", "min_particles_for_gradient", "particle_count_hint"]


def min_particles_for_gradient(element_dim: int, tdim: int) -> int:
    """Fewest points at which a scalar element's gradient can have full rank.

    The gradient maps the element's ``element_dim`` shape functions (modulo the
    constant) to ``tdim`` values per point, so a rule of fewer than
    ``ceil((element_dim - 1) / tdim)`` points leaves zero-energy modes in every cell.
    Not collective.

    Args:
        element_dim: Shape functions per component (6 for P2 triangles).
        tdim: Topological dimension of the cell.

    Returns:
        The smallest particle count per cell that can give a full-rank stiffness.
    """
    return max(1, math.ceil((element_dim - 1) / tdim))


def particle_count_hint(swarm, space) -> str:
    """What the swarm's particle counts say about the element's rank ("" if enough).

    Collective (the counts are global).
    """
    comm = swarm.mesh.comm
    tdim = swarm.mesh.topology.dim
    elem = space.ufl_element()
    if elem.block_size > 1:
        elem = elem.sub_elements[0]
    degree = elem.embedded_superdegree
    need = min_particles_for_gradient(int(elem.dim), tdim)
    counts = swarm.particles_per_cell
    few = comm.allreduce(int(np.count_nonzero(counts < need)), op=MPI.SUM)
    empty = comm.allreduce(int(np.count_nonzero(counts == 0)), op=MPI.SUM)
    lo = comm.allreduce(int(counts.min()) if counts.size else 2**62, op=MPI.MIN)
    if few == 0:
        return ""
    return (
        f"; {few} cell(s) hold fewer than {need} particle(s) ({empty} empty, fewest {lo}), "
        f"which a degree-{degree} element's gradient needs for full rank in "
        f"{tdim}D: add particles (Swarm.add_particles, PopulationControl), or use a "
        "lower degree"
    )


def check_solve(ksp, A, b, x, tol: float | None, swarm=None, space=None) -> None:
    """Raise where a solve did not solve its system.

    Collective. An iterative KSP must report convergence; a direct one (``preonly``)
    must leave ``|b - A x| / |b| <= tol``. The error is raised on every rank.

    Args:
        ksp: The PETSc KSP that solved ``A x = b``.
        A: The operator (PETSc Mat, any type that has ``mult``).
        b: The right-hand side that was solved for.
        x: The computed solution.
        tol: Largest relative true residual accepted from a direct solve;
            ``None`` checks nothing.
        swarm: The swarm of the forms, for the hint on particle counts.
        space: The unknown's function space, for the hint.

    Raises:
        RuntimeError: The KSP diverged, or the residual exceeds ``tol``.
    """
    if tol is None:
        return
    reason = ksp.getConvergedReason()
    if reason < 0:
        raise RuntimeError(
            f"LinearProblem.solve: the KSP did not converge (reason {reason}, "
            f"{ksp.getIterationNumber()} iterations)"
            + (particle_count_hint(swarm, space) if swarm is not None and space is not None else "")
        )
    if ksp.getType() != "preonly":
        return
    r = b.duplicate()
    A.mult(x, r)
    r.aypx(-1.0, b)
    rn, bn = r.norm(), b.norm()
    r.destroy()
    rel = rn / bn if bn > 0 else rn
    if not np.isfinite(rel) or rel > tol:
        raise RuntimeError(
            f"LinearProblem.solve: the direct solve left a relative residual "
            f"|b - Ax|/|b| = {rel:.3e} (tolerance {tol:.1e}): the matrix is singular or "
            "nearly so"
            + (particle_count_hint(swarm, space) if swarm is not None and space is not None else "")
            + "; pass residual_tol=None to accept the result"
        )
