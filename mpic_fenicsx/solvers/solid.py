r"""Quasi-static updated-Lagrangian Newton-Raphson for solids, integrated at particles.

The equations of section 3.1 of the seed text (eqs. 2-6).  The unknown of an
increment :math:`t_n\to t_{n+1}` is the displacement increment :math:`\Delta u` on the
grid, whose shape is the configuration at :math:`t_n` (moved mesh in ``"follow"``
mode, the original grid in ``"reset"`` mode).  The internal force and the stiffness
come from the kinematics (:mod:`mpic_fenicsx.solvers.kinematics`: ``"finite"``,
updated Lagrangian with :math:`K = K_L + K_{NL}`, or ``"small"``, infinitesimal strain
on the fixed grid), the external force from the loads (:mod:`mpic_fenicsx.solvers.loads`:
tractions, follower pressures with their load stiffness, body forces), all as UFL forms
compiled by :func:`mpic_fenicsx.form` with the particle fields ``mpic_sigma`` (d, d)
and ``mpic_ctan`` (d, d, d, d) refreshed from the material after every iterate.
Residual (eq. 5) :math:`R = F_{int} - F_{ext}`; Newton update (eq. 6) :math:`K\,dU = -R`
(MUMPS LU by default), optionally with a backtracking line search on :math:`\lVert R\rVert`.

Mesh modes after a converged finite-strain increment: ``"follow"`` - mesh nodes move
by :math:`\Delta u`, ``swarm.geometry_changed(follow=True)``; ``"reset"`` - particles
move by :math:`\Delta u(x_p)`, ``swarm.relocate()``.  :attr:`SolidSolver.u` accumulates
the displacement of the grid nodes.

Convergence: :math:`\lVert R_k\rVert \le` ``rtol`` :math:`\cdot\max(\lVert R_0\rVert,
\lVert F_{int}\rVert, \lVert F_{ext}\rVert)` and the energy norm
:math:`|dU_{k-1}\cdot R_{k-1}| \le` ``etol`` :math:`|dU_0\cdot R_0|`.  A failed increment
(iteration limit, non-finite residual, inverted particle, a ``"follow"`` mesh motion
that inverts a cell: :mod:`~mpic_fenicsx.solvers.mesh_motion`) is halved, up to
``max_cutbacks`` times; after ``regrow_after`` converged sub-increments the size doubles
again (up to the requested one).  :meth:`SolidSolver.step` returns a
:class:`~mpic_fenicsx.solvers.increments.StepResult`; on final failure it raises
:class:`IncrementFailed` (carrying the result) or, with ``raise_on_failure=False``,
returns it unconverged.

State is committed only after a successful (sub-)increment: every particle field, the
particle positions, cells, reference coordinates and ids, the mesh geometry and
:attr:`SolidSolver.u` are captured before each attempt and restored bit for bit if the
Newton iterations *or* the commit fail (:mod:`mpic_fenicsx.solvers.increments`).

Reactions (``IncrementRecord.reactions``, per ``DisplacementBC.name``): the residual
summed over the owned constrained dofs of each BC; a dof constrained by several BCs
belongs to the first of them in ``bcs`` only, so no force is counted twice and the
reactions of all BCs sum to the total constrained force.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from mpi4py import MPI
from petsc4py import PETSc

import basix.ufl
import dolfinx
import dolfinx.fem.petsc
import numpy as np
import ufl
from dolfinx import fem

from mpic_fenicsx.parallel import agree
from mpic_fenicsx.quadrature.forms import form as pform
from mpic_fenicsx.quadrature.solve_check import particle_count_hint
from mpic_fenicsx.solvers.increments import (
    IncrementDiverged,
    IncrementFailed,
    IncrementRecord,
    StepResult,
    backtrack,
    newton_rates,
    restore_state,
    save_state,
)
from mpic_fenicsx.solvers.kinematics import make_kinematics
from mpic_fenicsx.solvers.loads import (
    BodyForce,
    DirichletConditions,
    DisplacementBC,
    LoadContext,
    Pressure,
    Traction,
    affine_increment,
    external_forms,
)
from mpic_fenicsx.solvers.mesh_motion import CELL_NAMES, inverted_cells

__all__ = [
    "BodyForce",
    "DisplacementBC",
    "IncrementDiverged",
    "IncrementFailed",
    "IncrementRecord",
    "Pressure",
    "SolidSolver",
    "StepResult",
    "Traction",
    "affine_increment",
    "newton_rates",
]

_Diverged = IncrementDiverged  # former private name


def _zero(vec) -> None:
    with vec.localForm() as loc:
        loc.set(0.0)


class SolidSolver:
    """Incremental-iterative updated-Lagrangian solver on a swarm (particles = integration points).

    Collective: creating it and every solve, step and increment.

    Args:
        swarm: The particles; the state fields of the kinematics (finite: ``F``, ``be``,
            ``eps_p``, ``stress``; small: ``eps``, ``eps_pl``, ``eps_p``, ``stress``) and
            ``material`` (int32 phase index) are created if absent.
        material: A constitutive model: finite strain ``update(f, be_n, eps_p_n, phase)``
            (e.g. :class:`mpic_fenicsx.materials.j2.J2Material`); small strain
            :class:`mpic_fenicsx.materials.j2_small.J2SmallStrain` (a ``J2Material`` is
            converted with the same phases).
        degree: Lagrange degree of the displacement.
        mode: ``"follow"`` (updated-Lagrangian FEM) or ``"reset"`` (PIC/MPM); ignored by
            small kinematics (nothing moves).
        bcs: :class:`DisplacementBC` list (order decides the reaction of shared dofs).
        tractions: :class:`Traction` list (same as passing them in ``loads``).
        body_force: ``b(t) -> gdim floats`` (former API of :class:`BodyForce`), or None.
        loads: :class:`Traction`, :class:`Pressure` and :class:`BodyForce` objects.
        kinematics: ``"finite"`` or ``"small"``.
        rtol, etol: Residual and energy tolerances (see module doc).
        atol: Absolute residual tolerance added to ``rtol * ref``.  Independently, a
            residual that stops decreasing (> half the previous one) below
            ``1e-6 * ref`` counts as converged (round-off floor).
        max_iterations: Newton iterations per increment before a cut-back.
        max_cutbacks: Halvings of a step before :class:`IncrementFailed`.
        petsc_options: KSP/PC options (default: preonly + MUMPS LU).
        relocate_policy: Policy of ``swarm.relocate`` in reset mode.
        line_search: Backtrack a Newton step (halving, up to ``max_line_search`` times)
            whose residual norm does not decrease or whose particle state is invalid.
        regrow_after: Converged sub-increments after a cut-back before the size doubles.
    """

    def __init__(
        self,
        swarm,
        material,
        degree: int = 1,
        mode: str = "follow",
        bcs: Sequence[DisplacementBC] = (),
        tractions: Sequence[Traction] = (),
        body_force: Callable | None = None,
        loads: Sequence = (),
        kinematics: str = "finite",
        rtol: float = 1e-10,
        etol: float = 1e-12,
        atol: float = 0.0,
        max_iterations: int = 20,
        max_cutbacks: int = 5,
        petsc_options: dict | None = None,
        relocate_policy: str = "remove",
        line_search: bool = False,
        max_line_search: int = 5,
        regrow_after: int = 2,
    ):
        """Build the spaces, fields, forms and linear solver. Collective."""
        if mode not in ("follow", "reset"):
            raise ValueError(f"mode must be 'follow' or 'reset', got mode={mode!r}")
        self.kin = make_kinematics(kinematics, material)
        self.kinematics = self.kin.name
        self.FIELDS = self.kin.FIELDS
        self.swarm = swarm
        self.material = self.kin.material
        self.mode = mode
        self.mesh = mesh = swarm.mesh
        self.gdim = d = mesh.geometry.dim
        if d not in (2, 3):
            raise ValueError(f"SolidSolver needs a 2D (plane strain) or 3D mesh, got gdim={d}")
        self.rtol, self.etol, self.atol = float(rtol), float(etol), float(atol)
        self.max_iterations, self.max_cutbacks = int(max_iterations), int(max_cutbacks)
        for name, val in (
            ("max_iterations", max_iterations),
            ("max_line_search", max_line_search),
            ("regrow_after", regrow_after),
        ):
            if int(val) < 1:
                raise ValueError(f"{name} must be >= 1, got {name}={val!r}")
        if int(max_cutbacks) < 0:
            raise ValueError(f"max_cutbacks must be >= 0, got max_cutbacks={max_cutbacks!r}")
        self.line_search, self.max_line_search = bool(line_search), int(max_line_search)
        self.regrow_after = int(regrow_after)
        self.relocate_policy = relocate_policy
        self.history: list[IncrementRecord] = []
        self.last_step: StepResult | None = None
        self.t = 0.0
        self._count = 0

        self.kin.setup_fields(swarm)
        for name, shape in (("mpic_sigma", (d, d)), ("mpic_ctan", (d, d, d, d))):
            if name in swarm.fields:
                swarm.remove_field(name)
            swarm.add_field(name, shape=shape)

        # ----------------------------------------------------------- forms
        self.V = V = fem.functionspace(mesh, ("Lagrange", int(degree), (d,)))
        self.du = du = fem.Function(V, name="du")
        self.u = fem.Function(V, name="u")
        self._grad_du = ufl.grad(du)
        v, w = ufl.TestFunction(V), ufl.TrialFunction(V)
        dxp = swarm.dx
        a, Fint, f = self.kin.forms(
            du, v, w, swarm.ufl_field("mpic_sigma"), swarm.ufl_field("mpic_ctan"), dxp
        )
        self.time = fem.Constant(mesh, 0.0)
        all_loads = list(tractions) + list(loads)
        if body_force is not None:
            all_loads.append(BodyForce(body_force))
        ctx = LoadContext(mesh=mesh, v=v, time=self.time, dx=dxp, f=f)
        Fext, follower, self._load_updaters = external_forms(all_loads, ctx)
        if follower is not None:
            a = a - ufl.derivative(follower, du, w)  # load stiffness of the follower terms
        self.loads = all_loads
        self.a = pform(a)
        self.L_int = pform(Fint)
        self.L_ext = None if Fext is None else pform(Fext)
        self.A = dolfinx.fem.petsc.create_matrix(self.a)
        self.b = dolfinx.fem.petsc.create_vector(V)
        self.b_ext = dolfinx.fem.petsc.create_vector(V)
        self.dU = dolfinx.fem.petsc.create_vector(V)
        self._b_lift = dolfinx.fem.petsc.create_vector(V)

        # ----------------------------------------------------------- BCs
        self.dirichlet = DirichletConditions(V, bcs)
        self.bcs0 = self.dirichlet.homogeneous  # Newton corrections
        self.bcs_g = self.dirichlet.increments  # predictor

        # ----------------------------------------------------------- solver
        self.ksp = PETSc.KSP().create(mesh.comm)
        self.ksp.setOperators(self.A)
        prefix = f"mpic_solid_{id(self)}_"
        self.ksp.setOptionsPrefix(prefix)
        opts = PETSc.Options()
        po = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}
        po.update(petsc_options or {})
        for key, val in po.items():
            opts[prefix + key] = val
        self.ksp.setFromOptions()

        # coordinate space for moving the mesh
        cmap = mesh.geometry.cmaps[0]
        el = basix.ufl.element(
            "Lagrange", mesh.basix_cell(), cmap.degree, lagrange_variant=cmap.variant, shape=(d,)
        )
        self._Vx = fem.functionspace(mesh, el)
        self._ux = fem.Function(self._Vx)
        self._trial = None
        # compile and bind the evaluation of grad(du) at the particles here (setup), not
        # in the first Newton iterate (local: evaluate does not communicate)
        swarm.evaluate(self._grad_du)

    # ---------------------------------------------------------- material
    def _update_material(self) -> None:
        sw = self.swarm
        d = self.gdim
        out = None
        err: BaseException | None = None
        try:
            out = self.kin.update(sw, sw.evaluate(self._grad_du))
        except (IncrementDiverged, FloatingPointError, RuntimeError, np.linalg.LinAlgError):
            out = None
        except Exception as e:
            err = e
        # A material that raises anything else on one rank raises on every rank.
        agree(self.mesh.comm, err, "material update")
        if self.mesh.comm.allreduce(int(out is not None), op=MPI.MIN) == 0:
            raise IncrementDiverged(
                "material update failed (inverted or non-finite particle state)"
            )
        sigma, ctan, self._trial = out
        sw.fields["mpic_sigma"][:] = sigma[:, :d, :d]
        sw.fields["mpic_ctan"][:] = ctan

    # ---------------------------------------------------------- public hooks
    def update_material(self) -> None:
        """Material update at the current iterate ``du``.

        Collective. Refreshes the particle stress and tangent fields of the forms and the
        trial state (:attr:`trial_state`).

        Raises:
            IncrementDiverged: inverted or non-finite particle state (on any rank).
        """
        self._update_material()

    def assemble_residual(self) -> tuple[float, float, dict]:
        """Assemble the residual F_int - F_ext into :attr:`b`.

        Collective. The residual is zero on the Dirichlet dofs of ``bcs``.

        Returns:
            (||F_int||, ||F_ext||, reactions by BC name).
        """
        return self._assemble_residual()

    def assemble_tangent(self) -> None:
        """Assemble the stiffness (material, geometric and load stiffness) into :attr:`A`.

        Collective. The Dirichlet dofs get identity rows.
        """
        A = self.A
        A.zeroEntries()
        dolfinx.fem.petsc.assemble_matrix(A, self.a, bcs=self.bcs0)
        A.assemble()

    def assemble_external(self, t: float, out) -> None:
        """External force at load time t and the current iterate into the vector ``out``.

        Collective. ``out`` is zero on the Dirichlet dofs; the loads are left set to
        time t.
        """
        self.set_time(t)
        _zero(out)
        if self.L_ext is not None:
            dolfinx.fem.petsc.assemble_vector(out, self.L_ext)
            out.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        dolfinx.fem.petsc.set_bc(out, self.bcs0)

    def solve_linear(self, rhs, out) -> None:
        """Solve A out = rhs with the solver's KSP.  Collective.

        Raises:
            IncrementDiverged: the linear solver failed.
        """
        self.ksp.solve(rhs, out)
        if self.ksp.getConvergedReason() < 0:
            raise IncrementDiverged(
                f"linear solver failed (reason {self.ksp.getConvergedReason()})"
            )

    def set_time(self, t: float) -> None:
        """Set the load time of every load (not collective)."""
        self.time.value = float(t)
        for update in self._load_updaters:
            update(float(t))

    @property
    def trial_state(self):
        """The trial state of the last :meth:`update_material` (None before the first).

        Not collective.

        (material result, F_{n+1} (n, 3, 3) or None (small strain), Cauchy stress
        (n, 3, 3)).
        """
        return self._trial

    def increment(self, t0: float, t1: float, rec: IncrementRecord) -> None:
        """Newton iterations of one (sub-)increment t0 -> t1, filling ``rec``.

        Collective. The override point for solvers with other constraints; raise
        :class:`IncrementDiverged` to make :meth:`step` cut back.
        """
        self._increment(t0, t1, rec)

    def commit_increment(self) -> None:
        """Accept the converged iterate.

        Collective. The particle state comes from :attr:`trial_state`, then the mesh
        (``"follow"``) or the particles (``"reset"``) move; the override point for state
        that must be committed before particles move.
        """
        self._commit()

    def _set_loads(self, t: float) -> None:  # former name
        self.set_time(t)

    def _assemble_residual(self) -> tuple[float, float, dict]:
        b = self.b
        _zero(b)
        dolfinx.fem.petsc.assemble_vector(b, self.L_int)
        b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        fint = b.norm()
        fext = 0.0
        if self.L_ext is not None:
            be = self.b_ext
            _zero(be)
            dolfinx.fem.petsc.assemble_vector(be, self.L_ext)
            be.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
            fext = be.norm()
            b.axpy(-1.0, be)
        reactions = self._reactions(b)
        dolfinx.fem.petsc.set_bc(b, self.bcs0)
        return fint, fext, reactions

    def _reactions(self, b) -> dict:
        return self.dirichlet.reactions(b)

    def _set_bc_values(self, t0: float, t1: float) -> bool:
        return self.dirichlet.set_increments(t0, t1)

    # ---------------------------------------------------------- increment
    def _residual_at(self) -> tuple[float, float, dict, float]:
        self._update_material()
        fint, fext, reactions = self._assemble_residual()
        return fint, fext, reactions, self.b.norm()

    def _line_search(self, r_old: float, rec: IncrementRecord):
        """Backtrack along dU from the current du (:func:`~.increments.backtrack`).

        Leaves du at the accepted point and :attr:`b` holding its residual.
        """
        du = self.du.x.petsc_vec
        u0 = du.copy()

        def apply(alpha: float) -> None:
            u0.copy(du)
            du.axpy(alpha, self.dU)
            self.du.x.scatter_forward()

        def evaluate():
            out = self._residual_at()
            return out, out[3]

        return backtrack(apply, evaluate, r_old, self.max_line_search, rec)

    def _increment(self, t0: float, t1: float, rec: IncrementRecord) -> None:
        """Newton iterations of one increment.

        Iteration 0 is the predictor from du = 0 with the prescribed increments imposed
        on the correction (lifting), so that the boundary values enter smoothly; later
        corrections are homogeneous.
        """
        du = self.du
        du.x.array[:] = 0.0
        prescribed = self._set_bc_values(t0, t1)
        self.set_time(t1)
        r0 = e0 = e_prev = None
        pending = None
        for it in range(self.max_iterations + 1):
            fint, fext, reactions, rnorm = pending if pending is not None else self._residual_at()
            pending = None
            rec.residuals.append(rnorm)
            rec.reactions = reactions
            rec.iterations = it
            if not np.isfinite(rnorm):
                raise IncrementDiverged("non-finite residual")
            if r0 is None:
                r0 = rnorm
            ref = max(r0, fint, fext)
            small = rnorm <= self.rtol * ref + self.atol or rnorm == 0.0
            # round-off floor: no more progress at a residual already tiny
            if it >= 2 and rnorm > 0.5 * rec.residuals[-2] and rnorm <= 1e-6 * ref:
                small = True
            if it == 0 and small and not prescribed:
                return
            if it > 0 and small and e_prev <= self.etol * e0:
                return
            if it == self.max_iterations:
                raise IncrementDiverged(f"no convergence in {self.max_iterations} iterations")
            self.assemble_tangent()
            self.b.scale(-1.0)
            if it == 0 and prescribed:
                bl = self._b_lift
                _zero(bl)
                dolfinx.fem.petsc.apply_lifting(bl, [self.a], bcs=[self.bcs_g])
                bl.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
                self.b.axpy(1.0, bl)
                dolfinx.fem.petsc.set_bc(self.b, self.bcs_g)
            self.solve_linear(self.b, self.dU)
            e_prev = abs(self.dU.dot(self.b))
            rec.energies.append(e_prev)
            if e0 is None:
                e0 = e_prev if e_prev > 0 else 1.0
            if self.line_search and not (it == 0 and prescribed):
                pending = self._line_search(rnorm, rec)
            else:
                du.x.petsc_vec.axpy(1.0, self.dU)
                du.x.scatter_forward()

    def _commit(self) -> None:
        sw = self.swarm
        self.kin.commit(sw, self._trial)
        self.u.x.array[:] += self.du.x.array
        if self.kin.moves and self.mode == "follow":
            self._ux.interpolate(self.du)
            self._ux.x.scatter_forward()
            d = self.gdim
            gx = self.mesh.geometry.dofmaps[0]
            dl = self._Vx.dofmap.list
            vals = self._ux.x.array.reshape(-1, d)
            x = self.mesh.geometry.x
            x0 = x[gx.ravel(), :d].copy()
            x1 = x0 + vals[dl.ravel()]
            per_cell = (gx.shape[0], gx.shape[1], d)  # explicit: a rank may own no cell
            self._refuse_folding(x0.reshape(per_cell), x1.reshape(per_cell))
            x[gx.ravel(), :d] = x1
            sw.geometry_changed(follow=True)
        elif self.kin.moves:
            self._move_particles()
        self.du.x.array[:] = 0.0

    def _move_particles(self) -> None:
        """Reset mode: the particles move by du at their positions (collective).

        The override point of solvers whose grid also changes (the RVE's affine reset).
        """
        sw = self.swarm
        sw.x = sw.x + sw.evaluate(self.du)
        sw.relocate(policy=self.relocate_policy)

    def _refuse_folding(self, x0: np.ndarray, x1: np.ndarray) -> None:
        """Refuse a mesh motion x0 -> x1 (node positions per cell) that inverts a cell.

        Collective: raises :class:`IncrementDiverged` on every rank if any rank's owned
        cell is inverted.
        """
        msh = self.mesh
        tdim, name = msh.topology.dim, msh.topology.cell_name()
        if name not in CELL_NAMES or self.gdim != tdim:
            return
        nown = msh.topology.index_map(tdim).size_local
        bad = inverted_cells(name, x0[:nown], x1[:nown])
        n = msh.comm.allreduce(len(bad), op=MPI.SUM)
        if n:
            raise IncrementDiverged(
                f"the mesh motion of the converged increment inverts {n} cell(s) "
                '(mode="follow": a corner Jacobian of the moved mesh changes sign)'
            )

    # ---------------------------------------------------------- transactions
    def _save_state(self):
        """Copy of everything an increment or its commit may change (local)."""
        return save_state(self)

    def _restore_state(self, st) -> None:
        """Put back a :meth:`_save_state` copy bit for bit (local)."""
        restore_state(self, st)

    def step(self, t1: float, raise_on_failure: bool = True) -> StepResult:
        """Advance from ``self.t`` to ``t1``.

        One increment, halved on failure, regrown after ``regrow_after`` successes.

        Collective. Each sub-increment is committed (particle state, then the mesh or
        the particles move) only when its Newton iterations converged; a sub-increment
        that fails, in the iterations or in the commit, leaves the particles, their
        fields and the mesh bit for bit as they were before it.

        Args:
            t1: Target load time.
            raise_on_failure: Raise :class:`IncrementFailed` when a sub-increment fails
                after ``max_cutbacks`` halvings; False: return the unconverged result.

        Returns:
            The :class:`StepResult` (iterates over the committed records); also
            :attr:`last_step`.

        Raises:
            IncrementFailed: a sub-increment failed after ``max_cutbacks`` halvings; the
                message and the exception's attributes (and ``result``) say the time
                reached, up to which the sub-increments before stay committed (``self.t``).
            Exception: any other error of an increment or a commit (e.g. agreed material
                errors), after the state of the failed sub-increment was restored; a
                note gives the time reached.
        """
        t_start, t_end = self.t, float(t1)
        if not np.isfinite(t_end):
            raise ValueError(f"step: t1={t1!r} must be finite")
        index = self._count
        self._count += 1
        dt_full = dt = t_end - t_start
        cuts = streak = depth = 0  # failures of the step; halvings of the current size
        result = StepResult(index=index, t_start=t_start, t_target=t_end, t_reached=t_start)
        self.last_step = result
        while self.t < t_end - 1e-14 * max(1.0, abs(t_end)):
            t0 = self.t
            te = min(t0 + dt, t_end)
            rec = IncrementRecord(
                index=index, t0=t0, t1=te, converged=False, iterations=0, cutbacks=cuts
            )
            tic = time.perf_counter()
            saved = self._save_state()
            try:
                self.increment(t0, te, rec)
                self.commit_increment()
            except IncrementDiverged as e:
                self._restore_state(saved)
                rec.seconds = time.perf_counter() - tic
                rec.reason = str(e)
                self.history.append(rec)
                result.failed.append(rec)
                cuts += 1
                depth += 1
                streak = 0
                if depth > self.max_cutbacks:
                    last = rec.residuals[-1] if rec.residuals else float("nan")
                    result.reason = (
                        f"increment {index} (t = {t_start:g} -> {t_end:g}) did not converge "
                        f"after {self.max_cutbacks} cut-backs: sub-increment {t0:g} -> {te:g} "
                        f"failed ({e}); last residual norm {last:.6e}; reached t = {self.t:g} "
                        f"with {len(result.committed)} sub-increment(s) committed, the "
                        f"particles and the mesh are those at t = {self.t:g}"
                        # collective, as the failure is agreed on every rank
                        + particle_count_hint(self.swarm, self.V)
                    )
                    if raise_on_failure:
                        raise IncrementFailed(
                            result.reason,
                            index,
                            t_start,
                            t_end,
                            self.t,
                            list(result.committed),
                            result,
                        ) from None
                    return result
                dt *= 0.5
                continue
            except BaseException as e:
                self._restore_state(saved)
                rec.seconds = time.perf_counter() - tic
                rec.reason = f"{type(e).__name__}: {e}"
                self.history.append(rec)
                result.failed.append(rec)
                result.reason = rec.reason
                e.add_note(
                    f"SolidSolver.step: increment {index} (t = {t_start:g} -> {t_end:g}) "
                    f"stopped in sub-increment {t0:g} -> {te:g}; reached t = {self.t:g}, "
                    "whose state is kept"
                )
                raise
            rec.converged = True
            rec.seconds = time.perf_counter() - tic
            self.history.append(rec)
            result.committed.append(rec)
            self.t = result.t_reached = te
            streak += 1
            if streak >= self.regrow_after and abs(dt) < abs(dt_full):
                dt, streak, depth = 2.0 * dt, 0, depth - 1
        result.converged = True
        return result

    def solve(self, times: Sequence[float]) -> list[IncrementRecord]:
        """Run increments to each time in ``times`` (increasing, after ``self.t``).  Collective."""
        out = []
        for t in times:
            if t <= self.t:
                continue
            out.extend(self.step(t))
        return out

    # ---------------------------------------------------------- output
    @property
    def converged_history(self) -> list[IncrementRecord]:
        """The records of the converged (committed) sub-increments, oldest first.

        Not collective.
        """
        return [r for r in self.history if r.converged]

    def von_mises(self) -> np.ndarray:
        """Von Mises equivalent Cauchy stress of every local particle.

        Not collective.
        """
        s = self.swarm.fields["stress"]
        dev = s - np.trace(s, axis1=1, axis2=2)[:, None, None] * np.eye(3) / 3.0
        return np.sqrt(1.5 * np.einsum("pij,pij->p", dev, dev))
