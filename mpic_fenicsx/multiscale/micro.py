r"""The micro (RVE) solver: :class:`~mpic_fenicsx.solvers.solid.SolidSolver` with constraints.

The constraints are ``u = P u_r``, with prescribed reduced dofs and homogenization (eqs.
30-46).  Used by :class:`mpic_fenicsx.multiscale.rve.RVE`, which builds the constraint
and sets ``F_of``, ``V0`` and ``force_floor``.  The increment
(:meth:`MicroSolver.increment`) replaces SolidSolver's Dirichlet-BC Newton loop by one
on the free reduced dofs *d*: :math:`K_{r,dd}\,\delta u_d = -f_{r,d}`, the prescribed
dofs *b* carrying :math:`(F_M - I)X_b` exactly.  At convergence it stores the
homogenized stress and, on request, the Schur-complement tangent in
:attr:`MicroSolver.homog`.

``mode="reset"`` (particle-in-cell): after a converged increment to :math:`F_{n+1}`
the particles move by :math:`\Delta u(x_p)`, the grid is put back on the affine image
:math:`F_{n+1} X` of the reference grid (a parallelogram, not the reference square:
the cell keeps its macroscopic shape, only the fluctuation is discarded from the grid),
and the particles are relocated in it; with periodic BCs a particle that left the
parallelogram re-enters through the opposite face (wrapped by the lattice vectors
:math:`F_{n+1} L e_k`), with linear BCs round-off outside it is clamped back. The
owner's :attr:`MicroSolver.after_reset` then renews what belongs to the particle
layout (moment completion, the phase volumes of each cell).

With ``line_search`` (the RVE's default) each Newton step on the free dofs is halved
until the residual norm decreases (:meth:`MicroSolver._backtrack`).
"""

from __future__ import annotations

import time

from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import dolfinx.fem.petsc
import numpy as np

from mpic_fenicsx.quadrature.phase_volumes import clear_phase_fractions
from mpic_fenicsx.solvers.constraints import LinearConstraint
from mpic_fenicsx.solvers.increments import IncrementRecord, backtrack
from mpic_fenicsx.solvers.solid import IncrementDiverged, SolidSolver

__all__ = ["MicroSolver"]


class MicroSolver(SolidSolver):
    """SolidSolver whose increment imposes u = P u_r with prescribed reduced dofs b.

    Not collective across ranks: an RVE's solver lives on ``MPI.COMM_SELF``.

    Attributes set by the owner (:class:`~mpic_fenicsx.multiscale.rve.RVE`):
        F_of: ``F_of(t) -> (3, 3)`` macroscopic deformation gradient at load time t.
        V0: reference volume of the cell.
        force_floor: absolute residual floor (round-off of the nodal forces).
        guess: full-dof initial guess of a one-increment solve, or None.
        want_tangent: True, False or ``"if_yielded"``.
    """

    def setup_constraints(
        self, constraint: LinearConstraint, b_full: np.ndarray, Xb: np.ndarray, cb: np.ndarray
    ) -> None:
        """Reduced dofs of ``constraint`` and the prescribed set *b*.

        Not collective.

        Args:
            constraint: The ``u = P u_r`` constraint of the cell.
            b_full: Full dof indices of the prescribed set *b*.
            Xb: Their reference positions.
            cb: Their displacement components.
        """
        self.constraint = C = constraint
        C.finalize()
        self.P = C.P
        lay = C.layout
        idx = lay.create_vector()
        idx.array[:] = np.arange(lay.n_owned, dtype=np.float64)
        self.red_full = np.rint(C.restrict(idx).array).astype(
            np.int64
        )  # full index of reduced dofs
        pos = {int(j): k for k, j in enumerate(self.red_full)}
        missing = [int(j) for j in b_full if int(j) not in pos]
        if missing:  # pragma: no cover - construction guarantees it
            raise RuntimeError(f"prescribed dofs {missing[:5]} are constrained")
        self.rb = np.array([pos[int(j)] for j in b_full], dtype=np.int32)
        nr = len(self.red_full)
        mask = np.ones(nr, dtype=bool)
        mask[self.rb] = False
        self.rd = np.flatnonzero(mask).astype(np.int32)
        self.is_b = PETSc.IS().createGeneral(self.rb, comm=MPI.COMM_SELF)
        self.is_d = PETSc.IS().createGeneral(self.rd, comm=MPI.COMM_SELF)
        self.Xb, self.cb = Xb, cb
        self.ur = C.create_reduced_vector()
        self.fr = C.create_reduced_vector()
        self.full = lay.create_vector()
        self.Kdd = None
        self.kspd = PETSc.KSP().create(MPI.COMM_SELF)
        self.kspd.setType("preonly")
        pc = self.kspd.getPC()
        pc.setType("lu")
        pc.setFactorSolverType("mumps")
        self.guess = None
        self.F_of = None
        self.x_dofs = None  # current dof coordinates (n_nodes, d), refreshed by the RVE
        self.want_tangent: bool | str = True  # or "if_yielded"
        self.lattice = None  # reset mode: (reference geometry, L, periodic), set by the RVE
        self.after_reset = None  # reset mode: callable(complete) renewing layout-bound data
        self._t1 = None
        self.homog = None
        self.timing = {"assemble": 0.0, "factor_solve": 0.0, "material": 0.0, "iterations": 0}

    # helpers ---------------------------------------------------------------
    def _set_du_from_reduced(self):
        self.P.mult(self.ur, self.full)
        n = len(self.full.array)
        self.du.x.array[:n] = self.full.array
        self.du.x.scatter_forward()

    def _reduced_forces(self):
        self.full.array[:] = self.b.array_r[: len(self.full.array)]
        self.P.multTranspose(self.full, self.fr)
        return self.fr.array

    def _assemble_K(self):
        A = self.A
        A.zeroEntries()
        dolfinx.fem.petsc.assemble_matrix(A, self.a, bcs=[])
        A.assemble()
        return self.constraint.reduce_matrix(A)

    def _factor(self, Kr):
        if self.Kdd is None:
            self.Kdd = Kr.createSubMatrix(self.is_d, self.is_d)
        else:
            Kr.createSubMatrix(self.is_d, self.is_d, submat=self.Kdd)
        self.kspd.setOperators(self.Kdd)
        self.kspd.setUp()

    def increment(self, t0: float, t1: float, rec: IncrementRecord) -> None:
        """Newton iterations on the free reduced dofs from ``F_of(t0)`` to ``F_of(t1)``.

        Not collective.

        Raises:
            IncrementDiverged: non-finite residual, no convergence or a failed linear solve.
        """
        F0, F1 = self.F_of(t0), self.F_of(t1)
        self._t1 = t1
        d = self.gdim
        self.x_dofs = self.V.tabulate_dof_coordinates()[:, :d]
        dF = (F1 - F0)[:d, :d]
        target = np.einsum("nL,nL->n", dF[self.cb], self.Xb)  # (dF X_b)_{c_b}
        if self.guess is not None and t0 == 0.0 and t1 == 1.0:
            self.full.array[:] = self.guess
            self.constraint.restrict(self.full, self.ur)
        else:
            # affine (Taylor) predictor on the configuration at t_n: du = (F1 F0^-1 - I) x_n
            G = (F1 @ np.linalg.inv(F0) - np.eye(3))[:d, :d]
            self.full.array[:] = (self.x_dofs @ G.T).reshape(-1)
            self.constraint.restrict(self.full, self.ur)
        ura = self.ur.array
        ura[self.rb] = target
        self._set_du_from_reduced()
        r0 = None
        fr = None  # reduced forces of the current iterate when the line search has them
        for it in range(self.max_iterations + 1):
            if fr is None:
                tic = time.perf_counter()
                fr = self._forces_at_iterate()
                self.timing["material"] += time.perf_counter() - tic
            rdn = float(np.linalg.norm(fr[self.rd]))
            rec.residuals.append(rdn)
            rec.iterations = it
            if not np.isfinite(rdn):
                raise IncrementDiverged("non-finite residual")
            ref = max(r0 if r0 is not None else rdn, float(np.linalg.norm(fr[self.rb])))
            if r0 is None:
                r0 = rdn
            small = rdn <= self.rtol * ref + self.atol + self.force_floor or rdn == 0.0
            if it >= 2 and rdn > 0.5 * rec.residuals[-2] and rdn <= 1e-8 * ref:
                small = True
            if small:
                self._homogenize(fr, t1)
                return
            if it == self.max_iterations:
                raise IncrementDiverged(f"no convergence in {self.max_iterations} iterations")
            tic = time.perf_counter()
            Kr = self._assemble_K()
            self.timing["assemble"] += time.perf_counter() - tic
            tic = time.perf_counter()
            self._factor(Kr)
            rhs = PETSc.Vec().createWithArray(-fr[self.rd].copy(), comm=MPI.COMM_SELF)
            sol = rhs.duplicate()
            self.kspd.solve(rhs, sol)
            if self.kspd.getConvergedReason() < 0:
                raise IncrementDiverged(
                    f"linear solver failed (reason {self.kspd.getConvergedReason()})"
                )
            self.timing["factor_solve"] += time.perf_counter() - tic
            self.timing["iterations"] += 1
            if self.line_search:
                fr = self._backtrack(sol.array, rdn, rec)
            else:
                ura = self.ur.array
                ura[self.rd] += sol.array
                self._set_du_from_reduced()
                fr = None

    def _forces_at_iterate(self) -> np.ndarray:
        """Material update and reduced forces at the current du (raises on a bad state)."""
        self.update_material()
        self.assemble_residual()
        return self._reduced_forces().copy()

    def _backtrack(self, step: np.ndarray, r_old: float, rec: IncrementRecord) -> np.ndarray:
        """Halve the Newton step on the free dofs until the residual decreases.

        :func:`~mpic_fenicsx.solvers.increments.backtrack` with the reduced forces on the
        free dofs; leaves du at the accepted point and returns its reduced forces.

        Raises:
            IncrementDiverged: every trial step gave an invalid particle state.
        """
        base = self.ur.array[self.rd].copy()

        def apply(alpha: float) -> None:
            self.ur.array[self.rd] = base + alpha * step
            self._set_du_from_reduced()

        def evaluate():
            fr = self._forces_at_iterate()
            return fr, float(np.linalg.norm(fr[self.rd]))

        return backtrack(apply, evaluate, r_old, self.max_line_search, rec)

    # reset mode --------------------------------------------------------------
    def _move_particles(self) -> None:
        """Reset mode: particles by du, grid to F_{n+1} X, wrap or clamp, relocate."""
        if self.lattice is None:  # pragma: no cover - the RVE sets it
            raise RuntimeError("MicroSolver in reset mode needs its lattice")
        X0, L, periodic = self.lattice
        sw = self.swarm
        d = self.gdim
        x1 = sw.x[:, :d] + sw.evaluate(self.du)
        F1 = self.F_of(self._t1)[:d, :d]
        g = self.mesh.geometry.x
        g[:, :d] = X0[:, :d] @ F1.T
        xi = np.linalg.solve(F1, x1.T).T / L  # lattice coordinates of the new positions
        xi = np.mod(xi, 1.0) if periodic else np.clip(xi, 0.0, 1.0)
        x = sw.x.copy()
        x[:, :d] = (L * xi) @ F1.T
        sw.x = x
        sw.locator.geometry_changed()
        clear_phase_fractions(sw)  # they belong to the old layout
        sw.relocate(policy="error")  # nothing is lost: wrapped or clamped into the cell
        if self.after_reset is not None:
            self.after_reset(complete=True)

    def _restore_state(self, st) -> None:
        super()._restore_state(st)
        if self.mode == "reset" and self.after_reset is not None:
            self.after_reset(complete=False)

    def _homogenize(self, fr, t1):

        d = self.gdim
        V0 = self.V0
        F = self.F_of(t1)
        P = np.zeros((3, 3))
        fb = fr[self.rb]
        for k in range(d):
            m = self.cb == k
            P[k, :d] = fb[m] @ self.Xb[m] / V0
        # particle volume average (reference volume dV0 = w_n / J_n)
        res, Fn1, _sigma = self.trial_state
        sw = self.swarm
        w0 = sw.weights / np.linalg.det(sw.fields["F"])
        Pp = np.einsum("pij,pkj->pik", res.tau, np.linalg.inv(Fn1))
        Pv = np.einsum("p,pij->ij", w0, Pp) / V0
        if d == 2:
            P[2, 2] = Pv[2, 2]
        A = None
        tt = 0.0
        yielded = bool(np.any(res.yielded))
        if self.want_tangent is True or (self.want_tangent == "if_yielded" and yielded):
            tic = time.perf_counter()
            A = self._tangent()
            tt = time.perf_counter() - tic
        self.homog = dict(
            F=F,
            P=P,
            P_volume=Pv,
            A=A,
            tangent_seconds=tt,
            yielded=yielded,
            eps_p_max=float(res.eps_p.max()) if len(res.eps_p) else 0.0,
        )
        self.last_du = self.du.x.array[: len(self.full.array)].copy()

    def _tangent(self) -> np.ndarray:
        d = self.gdim
        Kr = self._assemble_K()
        self._factor(Kr)
        Kbb = Kr.createSubMatrix(self.is_b, self.is_b)
        Kbd = Kr.createSubMatrix(self.is_b, self.is_d)
        Kdb = Kr.createSubMatrix(self.is_d, self.is_b)
        nb, nd = len(self.rb), len(self.rd)
        U = np.zeros((nb, d * d))
        for k in range(d):
            for L in range(d):
                m = self.cb == k
                U[m, k * d + L] = self.Xb[m, L]
        Um = PETSc.Mat().createDense((nb, d * d), array=U.copy(), comm=MPI.COMM_SELF)
        Um.assemble()
        Bd = Kdb.matMult(Um)  # dense (nd, d*d)
        Bd.convert(PETSc.Mat.Type.SEQDENSE)
        X = PETSc.Mat().createDense((nd, d * d), comm=MPI.COMM_SELF)
        X.setUp()
        X.assemble()
        self.kspd.matSolve(Bd, X)
        Z = Kbb.matMult(Um)
        Z.convert(PETSc.Mat.Type.SEQDENSE)
        Y = Kbd.matMult(X)
        Y.convert(PETSc.Mat.Type.SEQDENSE)
        Zt = Z.getDenseArray().copy() - Y.getDenseArray()
        for M in (Kbb, Kbd, Kdb, Um, Bd, X, Z, Y):
            M.destroy()
        A = np.zeros((d, d, d, d))
        for i in range(d):
            m = self.cb == i
            # A_iJkL = 1/V0 sum_a X_aJ Zt_a,(kL)
            A[i] = np.einsum("aJ,akl->Jkl", self.Xb[m], Zt[m].reshape(-1, d, d)) / self.V0
        return A
