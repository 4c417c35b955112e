"""Newton (Picard start, line search) for the particle Stokes problem of a StokesSolver.

The solver is :class:`~mpic_fenicsx.solvers.stokes.StokesSolver`.

The residual ``F(u, p)`` is integrated at the particles; both it and its Jacobian are
reduced with the solver's constraint, ``F_r = P^T F(P x_r + g)`` and ``J_r = P^T J P``
(DOLFINx's ``NonlinearProblem`` cannot impose the P-constraints, hence an own loop).

One iteration solves ``J_r dx = -F_r`` and updates ``x_r <- x_r + lambda dx``:

* **Picard** iterations (the first ``picard_it``): ``J`` freezes the viscosity at the
  current iterate (``J_P = 2 eta(D(u_k)) D(du):D(v) - dp div v - q div du``) and
  ``lambda = 1``: exactly the Picard iteration ``A(x_k) x_{k+1} = b`` written as a defect
  correction.
  With ``picard_acceleration="anderson"`` each Picard image ``x_k + dx`` is mixed with
  the previous ones (:class:`~mpic_fenicsx.solvers.anderson.AndersonMixer`, velocity
  and pressure weighted by ``1/max|u|^2`` and ``1/max|p|^2`` of the first image); the
  residual is that of the mixed iterate, and a residual that grows drops the history.
* **Newton** iterations: ``J = ufl.derivative(F)`` (the consistent tangent, including
  the pressure dependence of a Drucker-Prager yield stress), optionally with the
  viscosity-derivative term made symmetric positive definite (Fraters et al. 2019,
  ``spd=c``), and a backtracking line search on ``||F_r||``: ``lambda = 1, 1/2, 1/4, ...``
  until ``||F_r(x + lambda dx)|| <= (1 - 1e-4 lambda) ||F_r(x)||``. A failed line search
  takes the trial of least residual if it decreased at all, else a Picard step
  (counted as ``line_search_failures``).

Closed boxes with a pinned pressure dof (``solver="direct"``): the residual is the one
Picard converges to, the pinned pressure ``p~`` in the momentum balance and the
zero-mean pressure ``p = p~ - mean(p~)`` in the viscosity (and in ``solver.p``). A
pressure-dependent yield stress makes the constant pressure no null vector of this
problem, so its Newton matrix ``J_r - w m^T`` (``w = P^T (dF/d eta)(d eta/dp) 1_p``,
``m`` the mean) is solved by Sherman-Morrison with the one factorisation of ``J_r``;
``w = 0`` for a viscosity that does not depend on the pressure.

The iteration stops at ``||F_r|| <= max(rtol ||F_ref||, atol)`` (``F_ref`` the residual
of the initial guess unless given). The result records whether it converged and
whether it stopped at the iteration cap; with ``on_fail="raise"`` an unconverged solve
raises, with ``"return"`` it returns the record (and keeps the last iterate).

SPD tangent (Fraters et al. 2019, GJI 218): for a stress ``tau = 2 eta(D) a(D)`` (``a``
the effective strain rate, ``b = d eta/dD``) the Newton velocity block is
``2 eta D(du):D(v) + 2 (b:D(du)) (a:D(v))``. Its symmetric part is positive definite iff
``alpha (|a||b| - a:b) < 2 eta`` for the term scaled by ``alpha``; ``spd=c`` (in (0, 1])
symmetrises the term, ``(b:D(du))(a:D(v)) + (a:D(du))(b:D(v))``, and scales it per
particle with ``alpha = min(1, c 2 eta/(|a||b| - a:b))``. Where ``eta`` only weakens with
the strain rate (the yield cap), ``|a||b| = eta`` and ``a:b = -|a||b|``: the unregularised
plastic tangent is singular along ``D`` (``alpha = 1`` hits the bound), ``c < 1`` keeps
a fraction ``1 - c`` of the stiffness.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from petsc4py import PETSc

import dolfinx.fem.petsc
import numpy as np
import ufl

from mpic_fenicsx.quadrature.forms import form as _form
from mpic_fenicsx.solvers.anderson import AndersonMixer, max_norm_weights

if TYPE_CHECKING:
    from mpic_fenicsx.solvers.stokes import StokesSolver

__all__ = ["solve_newton"]

_ARMIJO = 1e-4


def _check_args(
    solver,
    viscosity,
    stress,
    tangent,
    linear_solver,
    picard_it,
    max_it,
    spd,
    max_backtracks,
    on_fail,
    picard_acceleration="none",
    anderson_depth=2,
):
    if picard_acceleration not in ("none", "anderson"):
        raise ValueError(
            f"picard_acceleration={picard_acceleration!r}: expected 'none' or 'anderson'"
        )
    if picard_acceleration == "anderson" and picard_it == 0:
        raise ValueError(
            "picard_acceleration='anderson' accelerates the Picard iterations: it needs "
            "picard_it > 0"
        )
    if linear_solver not in ("direct", "fieldsplit"):
        raise ValueError(f"linear_solver={linear_solver!r}: expected 'direct' or 'fieldsplit'")
    if linear_solver == "direct" and solver._attach_ns:
        raise ValueError(
            "linear_solver='direct' needs a StokesSolver built with solver='direct' when the "
            "problem has a null space (its dofs are pinned at construction)"
        )
    if stress is None and viscosity is None:
        raise ValueError(
            "solve_newton needs exactly one of viscosity= and stress= for the residual "
            "(viscosity= may be added to stress= for the Picard operator)"
        )
    beta = float(tangent)
    if not (0.0 <= beta <= 1.0):
        raise ValueError(f"tangent={tangent!r} must lie in [0, 1]")
    if (
        stress is not None
        and viscosity is None
        and (beta < 1.0 or spd is not None or picard_it > 0)
    ):
        raise ValueError(
            f"tangent={tangent!r}, spd={spd!r}, picard_it={picard_it!r} with stress= needs "
            "viscosity= too (the frozen Picard viscosity)"
        )
    for name, val, lo in (
        ("max_it", max_it, 1),
        ("picard_it", picard_it, 0),
        ("max_backtracks", max_backtracks, 0),
    ):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
            raise ValueError(f"{name}={val!r} must be an int >= {lo}")
    if spd is not None and not (0.0 < float(spd) <= 1.0):
        raise ValueError(
            f"spd={spd!r}: the SPD safety factor lies in (0, 1] (None: the exact tangent)"
        )
    if on_fail not in ("raise", "return"):
        raise ValueError(f"on_fail={on_fail!r}: expected 'raise' or 'return'")
    return beta


def _forms(solver, viscosity, stress, beta, spd, linear_solver):
    """UFL residual blocks, Newton and Picard Jacobians, preconditioner; the viscosity."""
    dxp = solver.swarm.dx
    v, q = ufl.TestFunction(solver.V), ufl.TestFunction(solver.Q)
    du, dp = ufl.TrialFunction(solver.V), ufl.TrialFunction(solver.Q)
    u, p = solver.u, solver.p
    D = solver._D
    Dv = ufl.variable(D(u))
    if stress is None:
        eta = viscosity(Dv)
        tau = 2 * eta * Dv
        rhs = solver._rhs_terms(v)
    else:
        eta = solver.eta if viscosity is None else viscosity(Dv)
        tau = stress(Dv)
        keep = solver.has_elastic
        solver.has_elastic = False  # the history term is part of stress(D)
        try:
            rhs = solver._rhs_terms(v)
        finally:
            solver.has_elastic = keep
    dxd = getattr(solver, "dx_div", dxp)  # the measure of the divergence terms (Gauss by default)
    F0 = ufl.inner(tau, D(v)) * dxp - p * ufl.div(v) * dxd
    for t in rhs:
        F0 = F0 - t
    if solver.body_force is not None:
        F0 = F0 - ufl.inner(solver.body_force, v) * ufl.dx(domain=solver.mesh)
    F1 = -q * ufl.div(u) * dxd
    J_pu = ufl.derivative(F1, u, du)
    J_picard = [[2 * eta * ufl.inner(D(du), D(v)) * dxp, -dp * ufl.div(v) * dxd], [J_pu, None]]
    if spd is None:
        J = [[ufl.derivative(F0, u, du), ufl.derivative(F0, p, dp)], [J_pu, None]]
        if beta < 1.0:
            J[0] = [beta * J[0][k] + (1.0 - beta) * J_picard[0][k] for k in range(2)]
    else:
        a = tau / (2 * eta)  # the effective strain rate: tau = 2 eta a
        b = ufl.diff(eta, Dv)
        na, nb, ab = ufl.sqrt(ufl.inner(a, a)), ufl.sqrt(ufl.inner(b, b)), ufl.inner(a, b)
        den = na * nb - ab
        alpha = ufl.conditional(
            ufl.gt(den, 0.0),
            ufl.min_value(1.0, float(spd) * 2 * eta / ufl.max_value(den, 1e-300)),
            1.0,
        )
        Ddu, Dvv = D(du), D(v)
        sym_term = ufl.inner(b, Ddu) * ufl.inner(a, Dvv) + ufl.inner(a, Ddu) * ufl.inner(b, Dvv)
        J_uu = 2 * eta * ufl.inner(Ddu, Dvv) * dxp + beta * alpha * sym_term * dxp
        J = [[J_uu, ufl.derivative(F0, p, dp)], [J_pu, None]]
    pre = None
    eta_cell = None
    if linear_solver == "fieldsplit":
        if solver.schur_weight == "cell_mean":  # as in StokesSolver, from the current eta(D(u))
            eta_cell = dolfinx.fem.Function(
                solver.eta_cell.function_space
                if solver.eta_cell is not None
                else dolfinx.fem.functionspace(solver.mesh, ("DG", 0))
            )
            kp = solver.Q.element.basix_element.degree
            mq = (1.0 / eta_cell) * dp * q * ufl.dx(domain=solver.mesh, degree=2 * kp)
        else:
            mq = (1.0 / eta) * dp * q * dxp
        pre = (J[0][0], J_picard[0][0], mq)
    return [F0, F1], J, J_picard, pre, eta, eta_cell


class _Operator:
    """A Jacobian form (and its preconditioner), assembled and reduced on demand."""

    def __init__(self, solver, J, pre_blocks, update_eta_cell):
        c = solver.constraint
        self.solver, self.c = solver, c
        self.Jc = _form(J)
        self.Jm = dolfinx.fem.petsc.create_matrix(self.Jc, kind="mpi")
        self.Pc = _form(pre_blocks) if pre_blocks is not None else None
        self.Pm = dolfinx.fem.petsc.create_matrix(self.Pc, kind="mpi") if self.Pc else None
        self.update_eta_cell = update_eta_cell
        self.Jr = self.Pr = None

    def assemble(self):
        self.Jm.zeroEntries()
        dolfinx.fem.petsc.assemble_matrix(self.Jm, self.Jc)
        self.Jm.assemble()
        if self.Jr is None:
            self.Jr = self.Jm.PtAP(self.c.P)
        else:
            self.Jm.PtAP(self.c.P, result=self.Jr)
        self.Pr = self.Jr
        if self.Pm is not None:
            self.update_eta_cell()
            self.Pm.zeroEntries()
            dolfinx.fem.petsc.assemble_matrix(self.Pm, self.Pc)
            self.Pm.assemble()
            if getattr(self, "_Pr", None) is None:
                self._Pr = self.Pm.PtAP(self.c.P)
            else:
                self.Pm.PtAP(self.c.P, result=self._Pr)
            self.Pr = self._Pr
        if self.solver._attach_ns:
            self.Jr.setNullSpace(self.solver._nullspace())
        return self.Jr, self.Pr

    def destroy(self):
        for m in (self.Jm, self.Pm, self.Jr, getattr(self, "_Pr", None)):
            if m is not None:
                m.destroy()


def _make_ksp(solver, linear_solver, petsc_options, prefix):
    from mpic_fenicsx.solvers.stokes import (
        _clear_options,
        _default_direct_options,
        _default_fieldsplit_options,
    )

    c = solver.constraint
    ksp = PETSc.KSP().create(solver.comm)
    ksp.setOptionsPrefix(prefix)
    lopts = (
        _default_fieldsplit_options()
        if linear_solver == "fieldsplit"
        else _default_direct_options()
    )
    lopts["ksp_rtol"] = min(1e-10, lopts.get("ksp_rtol", 1e-10))
    lopts.update(petsc_options or {})
    opts = PETSc.Options()
    for k, val in lopts.items():
        opts[prefix + k] = val
    if linear_solver == "fieldsplit":
        pc = ksp.getPC()
        pc.setType("fieldsplit")
        is_u, is_p = c.reduced_is(0), c.reduced_is(1)
        is_u.compose("nearnullspace", solver._near_nullspace(is_u))
        pc.setFieldSplitIS(("u", is_u), ("p", is_p))
    ksp.setFromOptions()
    return ksp, lambda: _clear_options(prefix, lopts)


def solve_newton(
    solver: StokesSolver,
    viscosity: Callable | None = None,
    rtol: float = 1e-9,
    atol: float = 1e-12,
    max_it: int = 30,
    linear_solver: str | None = None,
    petsc_options: dict | None = None,
    stress: Callable | None = None,
    tangent: float = 1.0,
    picard_it: int = 0,
    spd: float | None = None,
    max_backtracks: int = 8,
    residual_reference: float | str | None = None,
    on_fail: str = "raise",
    picard_acceleration: str = "none",
    anderson_depth: int = 2,
) -> dict:
    """Newton on the reduced system for a strain-rate (and pressure) dependent viscosity.

    Collective. The current ``(u, p)`` of the solver is the initial guess; on return it
    holds the last iterate.

    Args:
        solver: The Stokes solver (its spaces, constraint, particle fields and state).
        viscosity: ``D -> eta`` returning a UFL expression of the strain-rate tensor D
            (and particle fields via ``swarm.ufl_field``, the pressure ``solver.p``);
            the stress is ``2 eta(D) D + tau_e`` with the particle field ``tau_e`` held
            fixed.
        stress: ``D -> tau`` returning the whole deviatoric stress as a UFL expression
            (e.g. ``rheology.ufl_stress``): use it when the elastic history term
            depends on D as well (a yielding viscoelastic material,
            ``tau_e = eta_eff(D) tau_hat / (mu dt_e)``), so that the residual is the
            one Picard converges to. With ``stress``, ``viscosity`` gives the ``eta``
            of the Picard operator (needed by ``tangent < 1``, ``spd``,
            ``picard_it > 0``, and by the Picard step that follows a failed line
            search; without it that step is skipped).
        rtol: Relative tolerance: stop at ``||F_r|| <= max(rtol ||F_ref||, atol)``.
        atol: Absolute tolerance of the same test.
        max_it: The iteration cap (Picard and Newton iterations together).
        linear_solver: ``"direct"`` (MUMPS) or ``"fieldsplit"``; default: the
            solver type this StokesSolver was built with.
        petsc_options: Options of the linear solver (prefix
            ``solver.options_prefix + "newton_"``).
        tangent: ``beta`` in ``J = beta J_Newton + (1 - beta) J_Picard``: 1 is Newton,
            0 is Picard written as a defect correction; values between damp the part
            of the tangent that the yield cap makes nearly singular.
        picard_it: Picard iterations (full steps) before the first Newton iteration.
        spd: None: the exact tangent; ``c`` in (0, 1]: the Fraters et al. (2019)
            symmetric positive definite velocity block with safety factor ``c``
            (module docstring).
        max_backtracks: Halvings of the step in the line search (0: full steps).
        residual_reference: ``||F_ref||`` of the relative residual: a number,
            ``"initial"`` (default, also None: the residual of the initial guess) or
            ``"zero"`` (the residual of the zero state, ``x_r = 0``: the load, which
            suits a time loop whose initial guess is the previous step's solution).
        on_fail: ``"raise"`` (RuntimeError when not converged) or ``"return"``.
        picard_acceleration: ``"none"`` or ``"anderson"``: Anderson mixing of the first
            ``picard_it`` iterations (module docstring; not of the Picard fallback of a
            failed line search).
        anderson_depth: Residual differences the Anderson mixer keeps (>= 1).

    Returns:
        dict: ``converged``, ``hit_cap`` (stopped at ``max_it``), ``reason``,
        ``newton_iterations`` (all iterations), ``picard_iterations`` (those with the
        Picard operator), ``residual_history`` (``||F_r||``, the initial guess first),
        ``relative_residual_history`` (over ``||F_ref||``), ``step_lengths``,
        ``line_search_failures``, ``ksp_iterations_per_newton``, ``time``, ``solver``.

    Raises:
        ValueError: invalid arguments (on every rank: they are the same everywhere).
        RuntimeError: a linear solve failed, or (``on_fail="raise"``) no convergence.
    """
    linear_solver = solver.solver_type if linear_solver is None else linear_solver
    beta = _check_args(
        solver,
        viscosity,
        stress,
        tangent,
        linear_solver,
        picard_it,
        max_it,
        spd,
        max_backtracks,
        on_fail,
        picard_acceleration,
        anderson_depth,
    )
    mixer = None
    if picard_acceleration == "anderson":
        mixer = AndersonMixer(solver.comm, anderson_depth)  # checks the depth
    if not (np.isfinite(rtol) and rtol >= 0 and np.isfinite(atol) and atol >= 0):
        raise ValueError(f"rtol={rtol!r}, atol={atol!r} must be finite and >= 0")
    if residual_reference is None:
        residual_reference = "initial"
    if isinstance(residual_reference, str):
        if residual_reference not in ("initial", "zero"):
            raise ValueError(
                f"residual_reference={residual_reference!r}: expected 'initial', 'zero' or a number"
            )
    elif not (np.isfinite(residual_reference) and residual_reference > 0):
        raise ValueError(
            f"residual_reference={residual_reference!r} must be a positive number, "
            "'initial' or 'zero'"
        )
    Fu, J, J_P, pre, eta, eta_cell = _forms(solver, viscosity, stress, beta, spd, linear_solver)
    # the Picard operator (start, and fallback of a failed line search) needs eta(D)
    need_picard = picard_it > 0 or (
        max_backtracks > 0 and not (stress is not None and viscosity is None)
    )
    c = solver.constraint
    lay = c.layout

    def update_eta_cell():
        if eta_cell is not None:
            solver._update_eta_cell(eta_cell, solver.swarm.evaluate(eta))

    newton_op = _Operator(
        solver, J, None if pre is None else [[pre[0], None], [None, pre[2]]], update_eta_cell
    )
    picard_op = (
        _Operator(
            solver, J_P, None if pre is None else [[pre[1], None], [None, pre[2]]], update_eta_cell
        )
        if need_picard
        else None
    )
    Fc = _form(Fu)
    Fv = dolfinx.fem.petsc.create_vector([solver.V, solver.Q], kind="mpi")
    tmp = lay.create_vector()
    ns = solver._nullspace() if solver._attach_ns else None

    # closed box, pinned pressure: iterate on zero-mean pressures (module docstring)
    shift = bool(solver.pressure_nullspace and solver.pinned)
    nV = lay.block_offsets[1]
    if shift:
        qt = ufl.TestFunction(solver.Q)
        mq = dolfinx.fem.petsc.assemble_vector(dolfinx.fem.form(qt * ufl.dx(domain=solver.mesh)))
        mq.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        vol = solver.comm.allreduce(float(mq.array[: lay.n_owned - nV].sum()))
        full = lay.create_vector()
        full.set(0.0)
        full.array[nV:] = mq.array[: lay.n_owned - nV] / vol
        m_r = c.create_reduced_vector()
        c.P.multTranspose(full, m_r)
        mq_owned = mq.array[: lay.n_owned - nV] / vol
        # d_r = P^T [-int div v dx; 0]: the momentum residual of a unit pressure shift
        dv = dolfinx.fem.petsc.assemble_vector(
            _form(-ufl.div(ufl.TestFunction(solver.V)) * getattr(solver, "dx_div", solver.swarm.dx))
        )
        dv.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        full.set(0.0)
        full.array[:nV] = dv.array[:nV]
        d_r = c.create_reduced_vector()
        c.P.multTranspose(full, d_r)
        dv.destroy()
        ones_p = lay.create_vector()
        ones_p.set(0.0)
        ones_p.array[nV:] = 1.0
        w_full = lay.create_vector()
        w_r = c.create_reduced_vector()
        y_r = c.create_reduced_vector()
        mq.destroy()
        full.destroy()

    def set_state(x_r) -> float:
        """(u, p) of x_r; returns the mean of the pinned pressure removed from p."""
        c.expand_to_functions(x_r, [solver.u, solver.p])
        if not shift:
            return 0.0
        mean = solver.comm.allreduce(float(solver.p.x.array[: lay.n_owned - nV] @ mq_owned))
        solver.p.x.array[:] -= mean
        return mean

    def residual(x_r, F_r) -> float:
        mean = set_state(x_r)
        with Fv.localForm() as fl:
            fl.set(0.0)
        dolfinx.fem.petsc.assemble_vector(Fv, Fc)
        Fv.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        with Fv.localForm() as fl:
            tmp.array[:] = fl.array[: lay.n_owned]
        c.P.multTranspose(tmp, F_r)
        if shift:  # the pinned pressure in the momentum balance
            F_r.axpy(mean, d_r)
        if ns is not None:
            ns.remove(F_r)
        return float(F_r.norm())

    prefix = solver.options_prefix + "newton_"
    ksp, clear = _make_ksp(solver, linear_solver, petsc_options, prefix)
    from mpic_fenicsx.solvers.stokes import reason_name

    t0 = time.perf_counter()
    if shift:  # p~ = p - p(pin): its zero-mean shift is p itself
        full = lay.create_vector()
        full.array[:nV] = solver.u.x.array[:nV]
        full.array[nV:] = solver.p.x.array[: lay.n_owned - nV]
        lo = lay.rank_offset
        loc = [i - lo for i in solver.pinned if lo + nV <= i < lo + lay.n_owned]
        p_pin = solver.comm.allreduce(float(sum(full.array[j] for j in loc)))
        n_pin = solver.comm.allreduce(len(loc))
        if n_pin == 1:
            full.array[nV:] -= p_pin
        x = c.restrict(full)
        full.destroy()
    else:
        x = solver._state_reduced()
    F = c.create_reduced_vector()
    dx, xt, Ft = x.duplicate(), x.duplicate(), F.duplicate()
    best_x = x.duplicate()
    if residual_reference == "zero":
        xt.set(0.0)
        ref = residual(xt, Ft)
    hist = [residual(x, F)]
    if residual_reference == "initial":
        ref = hist[0]
    elif not isinstance(residual_reference, str):
        ref = float(residual_reference)
    if not ref > 0:
        ref = 1.0
    target = max(rtol * ref, atol)
    steps, lits = [], []
    n_picard = ls_fail = 0
    reason = (
        "CONVERGED_ATOL" if hist[0] <= atol else ("CONVERGED_RTOL" if hist[0] <= target else "")
    )

    def lsolve(b, out):
        out.set(0.0)
        ksp.solve(b, out)
        kr = ksp.getConvergedReason()
        lits.append(int(ksp.getIterationNumber()))
        if kr < 0:
            raise RuntimeError(
                f"Newton: the linear solve ({linear_solver}) failed: {reason_name(kr)} "
                f"after {lits[-1]} iterations"
            )

    def direction(op):
        Jr, Pr = op.assemble()
        ksp.setOperators(Jr, Pr)
        rhs = F.copy()
        rhs.scale(-1.0)
        lsolve(rhs, dx)
        rhs.destroy()
        if shift:  # (J_r - w m^T)^{-1}: Sherman-Morrison with y = J_r^{-1} w
            op.Jm.mult(ones_p, w_full)
            c.P.multTranspose(w_full, w_r)
            scale = w_r.norm()
            w_r.axpy(-1.0, d_r)  # the part from d eta/dp
            if w_r.norm() > 1e-10 * scale:
                lsolve(w_r, y_r)
                lits.pop()
                den = 1.0 - m_r.dot(y_r)
                dx.axpy(m_r.dot(dx) / den, y_r)

    if mixer is not None:
        owned_r = c.reduced_block_sizes()
        nu_r = owned_r[0]
        weights = None
    k = 0
    try:
        while not reason and k < max_it:
            k += 1
            r = hist[-1]
            if k <= picard_it:
                direction(picard_op)
                n_picard += 1
                if mixer is None:
                    x.axpy(1.0, dx)
                else:
                    x_in = x.array.copy()
                    x.axpy(1.0, dx)  # the Picard image
                    if weights is None:  # the first image's scales, fixed over the solve
                        weights = max_norm_weights(solver.comm, np.split(x.array, [nu_r]))
                    x.array[:] = mixer.mix_flat(x_in, x.array, owned_r, weights)
                hist.append(residual(x, F))
                if mixer is not None and hist[-1] > hist[-2]:
                    mixer.reset()  # the mixed iterate did worse: a plain step next
                steps.append(1.0)
            else:
                set_state(x)
                direction(newton_op)
                lam, best, best_lam = 1.0, np.inf, 0.0
                for _ in range(max_backtracks + 1):
                    x.copy(xt)
                    xt.axpy(lam, dx)
                    rt = residual(xt, Ft)
                    if rt < best:
                        best, best_lam = rt, lam
                        xt.copy(best_x)
                    if rt <= (1.0 - _ARMIJO * lam) * r or max_backtracks == 0:
                        break
                    lam *= 0.5
                else:
                    ls_fail += 1
                if best < r or max_backtracks == 0 or picard_op is None:
                    best_x.copy(x)
                    hist.append(residual(x, F))
                    steps.append(best_lam)
                else:  # no decrease along the Newton direction: one Picard step
                    set_state(x)
                    direction(picard_op)
                    n_picard += 1
                    x.axpy(1.0, dx)
                    hist.append(residual(x, F))
                    steps.append(-1.0)  # marks the Picard fallback
            if not np.isfinite(hist[-1]):
                reason = "DIVERGED_FNORM_NAN"
            elif hist[-1] <= atol:
                reason = "CONVERGED_ATOL"
            elif hist[-1] <= target:
                reason = "CONVERGED_RTOL"
    finally:
        clear()
    hit_cap = not reason
    if hit_cap:
        reason = "DIVERGED_MAX_IT"
    set_state(x)
    if solver.x_r is not None:  # StokesSolver.residual() reads the reduced state as solved
        x.copy(solver.x_r)
    solver._remove_null_components()
    converged = reason.startswith("CONVERGED")
    info = {
        "converged": converged,
        "hit_cap": hit_cap,
        "reason": reason,
        "newton_iterations": k,
        "picard_iterations": n_picard,
        "residual_history": hist,
        "relative_residual_history": [h / ref for h in hist],
        "step_lengths": steps,
        "line_search_failures": ls_fail,
        "ksp_iterations_per_newton": lits,
        "time": time.perf_counter() - t0,
        "solver": f"newton+{linear_solver}",
    }
    for obj in (ksp, x, F, dx, xt, Ft, best_x, Fv, tmp) + (
        (m_r, d_r, ones_p, w_full, w_r, y_r) if shift else ()
    ):
        obj.destroy()
    newton_op.destroy()
    if picard_op is not None:
        picard_op.destroy()
    solver.last_info = info
    if not converged and on_fail == "raise":
        raise RuntimeError(
            f"Newton did not converge: {reason} after {k} iterations, residual {hist[-1]:.3e} "
            f"(relative {hist[-1] / ref:.3e}, rtol={rtol:g}); pass on_fail='return' to keep the "
            "last iterate"
        )
    return info
