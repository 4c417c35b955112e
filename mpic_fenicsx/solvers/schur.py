"""Schur-complement approximations of the particle Stokes system (PCFieldSplit).

The reduced Stokes operator ``[[A, B^T], [B, 0]]`` is solved by FGMRES with an upper
block-triangular preconditioner: one velocity solve with ``A`` (GMRES + GAMG) and one
application of an approximate inverse of the Schur complement ``S = B A^{-1} B^T``.
Four approximations are offered (``StokesSolver(schur=...)``):

``"cell_mean"``, ``"particle"`` (viscosity-weighted pressure mass)
    ``S ~ M_p[1/eta]``: the pressure mass matrix weighted by the inverse viscosity,
    either the weights' mean of the particles' viscosity in each cell (``cell_mean``)
    or ``1/eta`` at the particles. The Schur system is solved by an inner CG with this
    matrix as preconditioner (``-pc_fieldsplit_schur_precondition user``).

``"wbfbt"`` (weighted BFBT, Rudi, Stadler & Ghattas 2017)
    ``S^{-1} ~ (B D^{-1} B^T)^{-1} (B D^{-1} A D^{-1} B^T) (B D^{-1} B^T)^{-1}`` with
    ``D`` the diagonal of the velocity mass matrix weighted by ``sqrt(eta)`` at the
    particles. PETSc's PCLSC applies exactly this operator when ``-pc_lsc_scale_diag`` is
    set and a matrix whose diagonal is ``D`` is composed on the Schur preconditioning
    matrix under the name ``"LSC_Qscale"`` (``PCSetUp_LSC`` inverts its diagonal, forms
    ``L = B D^{-1} B^T`` by a matrix product at every set-up and solves with ``L`` by
    the ``..._lsc_`` KSP, here one GAMG V-cycle). The weights of the free velocity dofs
    on the facets where the velocity is constrained (Dirichlet or free slip) are
    multiplied by ``boundary_factor``, a modification of the weighting at Dirichlet
    boundaries in the spirit of Rudi et al. (2017): the BFBT commutator argument
    assumes no boundary, and its error concentrates where the pressure Laplacian
    ``B D^{-1} B^T`` meets the constrained velocity. No factor from 0.03 to 100 reduced
    the growth of the iteration count with the mesh here, so the default is 1.

``"al"`` (augmented Lagrangian)
    The system is augmented by a grad-div penalty and ``S^{-1} ~ -(1 + g) M_p[1/eta_K]^{-1}``
    is applied exactly (:mod:`~mpic_fenicsx.solvers.stokes_al`; with a continuous
    pressure the mass is lumped).

A velocity solve that stops at its iteration cap is a failure, not a result: the
``fieldsplit_u`` KSP reports ``DIVERGED_ITS`` (PETSc's fieldsplit does not flag it to
the outer solve), :class:`InnerSolveMonitor` counts such solves, and
``StokesSolver.solve_linear`` raises when there was one.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from petsc4py import PETSc

import dolfinx
import dolfinx.fem
import dolfinx.fem.petsc
import numpy as np
import ufl

from mpic_fenicsx.quadrature.forms import form as _form

if TYPE_CHECKING:
    from mpic_fenicsx.solvers.stokes import StokesSolver

__all__ = [
    "SCHUR_APPROXIMATIONS",
    "InnerSolveMonitor",
    "WeightedBFBT",
    "default_schur",
    "schur_options",
]

#: Names accepted by ``StokesSolver(schur=...)``.
SCHUR_APPROXIMATIONS = ("cell_mean", "particle", "wbfbt", "al")


def default_schur(velocity_degree: int, pressure_family: str, pressure_degree: int) -> str:
    """The Schur approximation used when ``schur=None``.

    Not collective.

    Chosen per element pair by ``benchmarks/stokes.py`` (see ``docs/theory_stokes.md``,
    "Schur complement").

    Args:
        velocity_degree: Degree of the (continuous) velocity element.
        pressure_family: Family of the pressure element (``"Lagrange"``, ``"DG"``, ...).
        pressure_degree: Degree of the pressure element.

    Returns:
        ``"al"`` (augmented Lagrangian, :mod:`~mpic_fenicsx.solvers.stokes_al`) for a
        discontinuous pressure (``"DG"``, ``"DPC"``): on 8 particle-carried sinkers
        (P2-P0, direct velocity solve) it needs 4-5 FGMRES iterations from contrast 1 to
        1e8 and on 16 to 64 cells per side, where the cell-mean mass needs 30 and 108 at
        contrast 1 and 1e4 and fails at 1e8. ``"cell_mean"`` for a continuous pressure;
        there ``schur="al"`` (lumped pressure mass) needs 4-5 iterations from contrast 1
        to 1e8 and from 16 to 128 cells per side too, and 20-35 times less CPU time
        than ``"cell_mean"`` at 16 and 32 cells, but 7 times MUMPS' CPU time at 128
        and 2.7 times its memory per unknown (``benchmarks/stokes_scaling.py``): its
        Cholesky velocity solve is a direct method, while ``"cell_mean"`` keeps the
        velocity solve iterative (GAMG). On the particle-carried
        inclusion of ``benchmarks/stokes.py`` (P2-P1, 16 x 16, GMRES + GAMG to 1e-3 on
        the velocity) the cell-mean mass needs 30 and 69 FGMRES iterations at contrast
        1 and 1e4, w-BFBT 52 and more than 300: its quality depends on an accurate
        velocity solve (63 iterations at 1e4 with an exact one), and it grows with
        the mesh at contrast 1 (32, 43, 52 on 16, 32, 64 cells per side with exact
        sub-solves).
    """
    del velocity_degree, pressure_degree
    return "al" if pressure_family in ("DG", "DPC") else "cell_mean"


def schur_options(kind: str) -> dict:
    """PETSc options (without prefix) of the Schur split for the approximation ``kind``.

    Not collective.

    They go on top of :func:`mpic_fenicsx.solvers.stokes._default_fieldsplit_options`.
    """
    if kind not in SCHUR_APPROXIMATIONS:
        raise ValueError(f"schur={kind!r}: expected one of {SCHUR_APPROXIMATIONS}")
    if kind == "al":
        from mpic_fenicsx.solvers.stokes_al import al_options

        return al_options("direct")
    if kind != "wbfbt":
        return {}
    return {
        "pc_fieldsplit_schur_precondition": "user",
        "fieldsplit_p_ksp_type": "preonly",
        "fieldsplit_p_pc_type": "lsc",
        "fieldsplit_p_pc_lsc_scale_diag": None,
        "fieldsplit_p_lsc_ksp_type": "preonly",
        "fieldsplit_p_lsc_pc_type": "gamg",
        "fieldsplit_p_lsc_pc_gamg_threshold": 0.02,
        "fieldsplit_p_lsc_mg_levels_ksp_type": "richardson",
        "fieldsplit_p_lsc_mg_levels_pc_type": "sor",
        "fieldsplit_p_lsc_mg_levels_ksp_max_it": 2,
        # L is singular in a closed box (constant pressure): a zero pivot of the
        # coarse factorisation is shifted, the outer Krylov removes the constant
        "fieldsplit_p_lsc_mg_coarse_sub_pc_factor_shift_type": "nonzero",
    }


class InnerSolveMonitor:
    """Counts the solves and iterations of sub-KSPs.

    Not collective: every rank counts the solves of its own sub-KSPs.

    Also counts the solves that ended at their iteration cap (or diverged otherwise);
    ``reset`` before each outer solve.
    """

    def __init__(self) -> None:
        """Monitor with all counts zero."""
        self.solves = 0
        self.iterations = 0
        self.capped = 0
        self.max_iterations = 0
        self.reasons: set[str] = set()

    def reset(self) -> None:
        """Set all counts back to zero.

        Not collective.
        """
        self.solves = self.iterations = self.capped = self.max_iterations = 0
        self.reasons = set()

    def attach(self, ksp: PETSc.KSP) -> None:
        """Call :meth:`record` after every solve of ``ksp``.

        Not collective.
        """
        ksp.setPostSolve(self._post)

    def _post(self, ksp: PETSc.KSP, b: PETSc.Vec, x: PETSc.Vec) -> None:
        self.record(ksp)

    def record(self, ksp: PETSc.KSP) -> None:
        """Count the last solve of ``ksp`` (its iterations and, if it failed, its reason).

        Not collective.
        """
        its = int(ksp.getIterationNumber())
        self.solves += 1
        self.iterations += its
        self.max_iterations = max(self.max_iterations, its)
        reason = ksp.getConvergedReason()
        if reason < 0:
            from mpic_fenicsx.solvers.stokes import reason_name

            self.capped += 1
            self.reasons.add(reason_name(reason))

    def summary(self) -> dict:
        """The counts of this rank's sub-KSPs as a dict (for solve records).

        Not collective.
        """
        return {
            "inner_solves": self.solves,
            "inner_iterations": self.iterations,
            "inner_max_iterations": self.max_iterations,
            "capped_inner_solves": self.capped,
            "inner_failure_reasons": sorted(self.reasons),
        }


class WeightedBFBT:
    """The ``sqrt(eta)``-weighted lumped velocity mass of w-BFBT.

    Collective (it assembles on the solver's communicator).

    Reduced and composed on the Schur preconditioning matrix for PCLSC.

    Args:
        solver: The Stokes solver (its swarm, spaces, constraint and viscosity).
        boundary_factor: Factor on the weights of the free velocity dofs on the facets
            where the velocity is constrained (1: no modification).
    """

    def __init__(self, solver: StokesSolver, boundary_factor: float = 1.0):
        """Weighted mass form and matrix of ``solver``. Collective."""
        if not (np.isfinite(boundary_factor) and boundary_factor > 0):
            raise ValueError(f"wbfbt_boundary_factor={boundary_factor!r} must be a positive number")
        self.solver = solver
        self.boundary_factor = float(boundary_factor)
        V, Q = solver.V, solver.Q
        u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
        p, q = ufl.TrialFunction(Q), ufl.TestFunction(Q)
        w = ufl.sqrt(solver.eta)
        zero = dolfinx.fem.Constant(solver.mesh, 0.0)
        # the pressure block only gives the matrix the full [V, Q] layout (P^T M P)
        self.form = _form(
            [
                [w * ufl.inner(u, v) * solver.swarm.dx, None],
                [None, zero * p * q * ufl.dx(domain=solver.mesh)],
            ]
        )
        self.M = dolfinx.fem.petsc.create_matrix(self.form, kind="mpi")
        self.Mr = None
        self.Qscale: PETSc.Mat | None = None
        self.Sp: PETSc.Mat | None = None
        self._boundary_scale: np.ndarray | None = None

    def _boundary_dofs_scale(self, is_u: PETSc.IS) -> np.ndarray:
        """Weight factor per free velocity dof of ``is_u`` (owned).

        ``boundary_factor`` on the facets where the velocity is constrained (not
        periodic ones), 1 elsewhere.
        """
        s = self.solver
        c = s.constraint
        lay = c.layout
        msh = s.mesh
        tdim = msh.topology.dim
        nV = lay.block_offsets[1]
        mark = np.zeros(lay.n_owned)
        if self.boundary_factor != 1.0:
            bs = s.V.dofmap.index_map_bs
            fdim = tdim - 1
            msh.topology.create_connectivity(fdim, tdim)
            facets = [
                np.asarray(item[0], dtype=np.int32)
                for item in s._covered
                if not (isinstance(item[0], str) and item[0] == "periodic")
            ]
            facets = np.unique(np.concatenate(facets)) if facets else np.zeros(0, dtype=np.int32)
            dofs = dolfinx.fem.locate_dofs_topological(s.V, fdim, facets)
            dofs = dofs[dofs < nV // bs]
            for k in range(bs):
                mark[dofs * bs + k] = 1.0
        full = lay.create_vector()
        full.array[:] = mark
        red = c.restrict(full)
        idx = is_u.getIndices() - red.getOwnershipRange()[0]
        m = red.array[idx]
        return np.where(m > 0, self.boundary_factor, 1.0)

    def update(self, is_u: PETSc.IS, is_p: PETSc.IS) -> None:
        """Assemble the weighted mass with the current fields, reduce it, set ``Qscale``.

        Collective. ``Qscale`` gets the velocity diagonal of the reduced mass (times the
        boundary factor on constrained facets).
        """
        c = self.solver.constraint
        M = self.M
        M.zeroEntries()
        dolfinx.fem.petsc.assemble_matrix(M, self.form)
        M.assemble()
        if self.Mr is None:
            self.Mr = M.PtAP(c.P)
        else:
            M.PtAP(c.P, result=self.Mr)
        d = self.Mr.createVecLeft()
        self.Mr.getDiagonal(d)
        idx = is_u.getIndices() - d.getOwnershipRange()[0]
        if self._boundary_scale is None:
            self._boundary_scale = self._boundary_dofs_scale(is_u)
        vals = d.array[idx] * self._boundary_scale
        comm = self.solver.comm
        if self.Qscale is None:
            du = PETSc.Vec().createMPI((len(idx), PETSc.DECIDE), comm=comm)
            du.array[:] = vals
            self.Qscale = PETSc.Mat().createDiagonal(du)
            self.Qscale.assemble()
            dp = PETSc.Vec().createMPI((is_p.getLocalSize(), PETSc.DECIDE), comm=comm)
            dp.set(1.0)
            self.Sp = PETSc.Mat().createDiagonal(dp)
            self.Sp.assemble()
            self.Sp.compose("LSC_Qscale", self.Qscale)
        else:
            du = self.Qscale.getDiagonal()
            du.array[:] = vals
            self.Qscale.setDiagonal(du)
