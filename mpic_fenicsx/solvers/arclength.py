r"""Arc-length continuation (Crisfield's cylindrical / spherical method) for :class:`SolidSolver`.

Load control stops at a limit point (the tangent turns singular and beyond it no
equilibrium exists for a larger load).  Arc-length continuation makes the load factor
:math:`\lambda` (the solver's load time ``t``) an unknown and adds the constraint

.. math::
   \Delta u\cdot\Delta u + \psi^2\,\Delta\lambda^2\,q\cdot q = \Delta l^2,
   \qquad q = \partial F_{ext}/\partial\lambda,

on the increment :math:`(\Delta u, \Delta\lambda)` from the last converged state
(:math:`\psi = 0`: cylindrical, Crisfield 1981; :math:`\psi = 1`: spherical).  Each
iteration solves :math:`K\,\delta u_R = -R` and :math:`K\,\delta u_q = q` with one
factorization, then :math:`\delta\lambda` from the quadratic constraint; of its two roots
the one whose new :math:`\Delta u` makes the smaller angle with the current one is taken.
The predictor is
:math:`\Delta\lambda = \pm\Delta l/\sqrt{\delta u_q\cdot\delta u_q + \psi^2 q\cdot q}`,
its sign that of :math:`\delta u_q\cdot\Delta u_{prev}` (the previous converged
increment), so the path turns at a limit point and follows a softening branch.

:math:`q` is the central difference of the assembled external force in
:math:`\lambda` (exact for loads linear or quadratic in the load time), at the current
iterate (follower loads included).  Dirichlet conditions must be fixed (zero
increments): the load factor scales the loads only.

Steps are transactional like :meth:`SolidSolver.step`: a failed step (no convergence,
complex roots, invalid particle state) restores the state bit for bit, halves
:math:`\Delta l` and retries; after a step that converged in at most
``target_iterations`` iterations :math:`\Delta l` grows by ``grow`` (up to
``max_length``), after a slower one it shrinks by :math:`\sqrt{target/iterations}`.
"""

from __future__ import annotations

import math
import time

from mpic_fenicsx.solvers.increments import IncrementDiverged, IncrementFailed, IncrementRecord

__all__ = ["ArcLength"]


class ArcLength:
    r"""Arc-length continuation driver on a :class:`~mpic_fenicsx.solvers.solid.SolidSolver`.

    Collective (the driver's steps solve on the solver's communicator).

    Args:
        solver: The solver (its loads scale with the load time; its BCs fixed).
        length: Initial arc length :math:`\Delta l` (displacement norm units).
        psi: Load scaling of the constraint (0: cylindrical, 1: spherical).
        direction: +1 (load increases on the first step) or -1.
        target_iterations: Iterations of a step above which the arc shrinks.
        grow: Growth factor of the arc after an easy step (>= 1).
        min_length, max_length: Bounds of the arc length (default length/1024, 16 length).
        max_cutbacks: Halvings of one step before :class:`IncrementFailed`
            (default: the solver's).
    """

    def __init__(
        self,
        solver,
        length: float,
        psi: float = 0.0,
        direction: int = 1,
        target_iterations: int = 5,
        grow: float = 1.5,
        min_length: float | None = None,
        max_length: float | None = None,
        max_cutbacks: int | None = None,
    ):
        """Validate the controls; arguments as in the class docstring."""
        length = float(length)
        if not (math.isfinite(length) and length > 0):
            raise ValueError(f"ArcLength: length={length!r} must be a positive number")
        if not (math.isfinite(float(psi)) and psi >= 0):
            raise ValueError(f"ArcLength: psi={psi!r} must be >= 0")
        if direction not in (1, -1):
            raise ValueError(f"ArcLength: direction={direction!r} must be +1 or -1")
        if not grow >= 1.0:
            raise ValueError(f"ArcLength: grow={grow!r} must be >= 1")
        self.solver = solver
        self.length = length
        self.psi = float(psi)
        self.direction = int(direction)
        self.target_iterations = int(target_iterations)
        self.grow = float(grow)
        self.min_length = float(min_length) if min_length is not None else length / 1024
        self.max_length = float(max_length) if max_length is not None else 16 * length
        self.max_cutbacks = solver.max_cutbacks if max_cutbacks is None else int(max_cutbacks)
        self.history: list[IncrementRecord] = []
        V = solver.du.x.petsc_vec
        self._prev = None  # previous converged (du, dlambda)
        self._q, self._qm = V.duplicate(), V.duplicate()
        self._dut, self._dur, self._Du = V.duplicate(), V.duplicate(), V.duplicate()
        self._count = 0

    # ------------------------------------------------------------------ pieces
    def _load_vector(self, lam: float):
        s = self.solver
        h = 1e-4 * max(1.0, abs(lam))
        s.assemble_external(lam + h, self._q)
        s.assemble_external(lam - h, self._qm)
        self._q.axpy(-1.0, self._qm)
        self._q.scale(0.5 / h)
        s.set_time(lam)
        return self._q

    def _set_du(self, vec) -> None:
        du = self.solver.du
        vec.copy(du.x.petsc_vec)
        du.x.scatter_forward()

    def _attempt(self, t0: float, dl: float, rec: IncrementRecord) -> float:
        """Newton iterations of one arc-length step; returns the converged load factor."""
        s = self.solver
        psi2 = self.psi**2
        s.du.x.array[:] = 0.0
        s.set_time(t0)
        s.update_material()
        s.assemble_tangent()
        q = self._load_vector(t0)
        s.solve_linear(q, self._dut)
        qq = q.dot(q)
        denom = math.sqrt(self._dut.dot(self._dut) + psi2 * qq)
        if not (denom > 0 and math.isfinite(denom)):
            raise IncrementDiverged("arc-length predictor: no load (q = 0) or a singular tangent")
        sign = self.direction
        if self._prev is not None:
            du_p, dlam_p = self._prev
            proj = self._dut.dot(du_p) + psi2 * dlam_p * qq
            sign = 1 if proj >= 0 else -1
        dlam = sign * dl / denom
        Du = self._Du
        self._dut.copy(Du)
        Du.scale(dlam)
        r0 = None
        for it in range(s.max_iterations + 1):
            self._set_du(Du)
            lam = t0 + dlam
            s.set_time(lam)
            s.update_material()
            fint, fext, reactions = s.assemble_residual()
            rnorm = s.b.norm()
            rec.residuals.append(rnorm)
            rec.reactions, rec.iterations, rec.t1 = reactions, it, lam
            if not math.isfinite(rnorm):
                raise IncrementDiverged("non-finite residual")
            r0 = rnorm if r0 is None else r0
            ref = max(r0, fint, fext)
            tiny = it >= 2 and rnorm > 0.5 * rec.residuals[-2] and rnorm <= 1e-6 * ref
            if rnorm <= s.rtol * ref + s.atol or rnorm == 0.0 or tiny:
                return lam
            if it == s.max_iterations:
                raise IncrementDiverged(
                    f"arc-length: no convergence in {s.max_iterations} iterations"
                )
            s.assemble_tangent()
            q = self._load_vector(lam)
            qq = q.dot(q)
            s.b.scale(-1.0)
            s.solve_linear(s.b, self._dur)
            s.solve_linear(q, self._dut)
            self._dur.axpy(1.0, Du)  # Du + du_R
            a1 = self._dut.dot(self._dut) + psi2 * qq
            a2 = 2.0 * self._dut.dot(self._dur) + 2.0 * psi2 * dlam * qq
            a3 = self._dur.dot(self._dur) + psi2 * dlam**2 * qq - dl**2
            disc = a2 * a2 - 4.0 * a1 * a3
            if disc < 0 or a1 <= 0:
                raise IncrementDiverged(
                    f"arc-length: no real root of the constraint (discriminant {disc:.3e})"
                )
            sq = math.sqrt(disc)
            roots = ((-a2 + sq) / (2 * a1), (-a2 - sq) / (2 * a1))
            # the root whose new increment makes the smaller angle with the current one
            dd, dt_ = Du.dot(self._dur), Du.dot(self._dut)
            best = max(roots, key=lambda c: dd + c * dt_ + psi2 * dlam * (dlam + c) * qq)
            self._dur.copy(Du)
            Du.axpy(best, self._dut)
            dlam += best
        raise IncrementDiverged("arc-length: iteration limit")  # pragma: no cover

    # ------------------------------------------------------------------ public
    def step(self) -> IncrementRecord:
        """One arc-length increment from the solver's committed state.

        Collective.  The converged state is committed (particles, mesh) and
        ``solver.t`` set to the new load factor; a failed attempt is restored bit for bit
        and retried with half the arc.

        Returns:
            The :class:`IncrementRecord` of the committed step (``t1`` = new load factor).

        Raises:
            ValueError: a Dirichlet condition prescribes a nonzero increment.
            IncrementFailed: no convergence after ``max_cutbacks`` halvings (the state is
                that of the last committed step).
        """
        s = self.solver
        t0 = s.t
        if s._set_bc_values(t0, t0 + 1.0):
            raise ValueError(
                "ArcLength: the solver's DisplacementBCs prescribe nonzero increments; "
                "arc-length continuation scales the loads only (use fixed supports and "
                "Traction/Pressure loads)"
            )
        index = s._count
        s._count += 1
        dl = self.length
        for cut in range(self.max_cutbacks + 1):
            rec = IncrementRecord(
                index=index, t0=t0, t1=t0, converged=False, iterations=0, cutbacks=cut
            )
            tic = time.perf_counter()
            saved = s._save_state()
            try:
                lam = self._attempt(t0, dl, rec)
                du = s.du.x.petsc_vec.copy()
                s.commit_increment()
            except IncrementDiverged as e:
                s._restore_state(saved)
                s.set_time(t0)
                rec.reason, rec.seconds = str(e), time.perf_counter() - tic
                s.history.append(rec)
                self.history.append(rec)
                dl *= 0.5
                if dl < self.min_length:
                    break
                continue
            except BaseException:
                s._restore_state(saved)
                s.set_time(t0)
                raise
            rec.converged, rec.seconds = True, time.perf_counter() - tic
            s.history.append(rec)
            self.history.append(rec)
            s.t = lam
            self._prev = (du, lam - t0)
            it = max(rec.iterations, 1)
            factor = (
                self.grow
                if it <= self.target_iterations
                else math.sqrt(self.target_iterations / it)
            )
            self.length = min(self.max_length, max(self.min_length, dl * factor))
            return rec
        last = self.history[-1]
        raise IncrementFailed(
            f"arc-length step {index} from t = {t0:g} did not converge after {cut} "
            f"cut-back(s) (arc {dl * 2:g}): {last.reason}; the state is the one at "
            f"t = {t0:g}",
            index,
            t0,
            float("nan"),
            t0,
            [],
        )

    def run(self, steps: int, stop=None) -> list[IncrementRecord]:
        """Up to ``steps`` arc-length steps; ``stop(solver) -> bool`` ends the run early.

        Collective.
        """
        out = []
        for _ in range(int(steps)):
            out.append(self.step())
            if stop is not None and stop(self.solver):
                break
        return out
