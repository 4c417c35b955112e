"""Newton (PETSc SNES) for the particle Stokes problem of a :class:`StokesSolver`.

The residual ``F(u, p)`` is integrated at the particles and its Jacobian is
``ufl.derivative(F)``; both are reduced with the solver's constraint,
``F_r = P^T F(P x_r + g)`` and ``J_r = P^T J P`` (DOLFINx's ``NonlinearProblem``
cannot impose the P-constraints, hence an own SNES).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import ufl
from petsc4py import PETSc

import dolfinx.fem.petsc

from mpic_fenicsx.quadrature.forms import form as _form

if TYPE_CHECKING:
    from mpic_fenicsx.solvers.stokes import StokesSolver

__all__ = ["solve_newton"]


def solve_newton(
    solver: "StokesSolver",
    viscosity: Callable | None = None,
    rtol: float = 1e-9,
    atol: float = 1e-12,
    max_it: int = 30,
    linear_solver: str | None = None,
    petsc_options: dict | None = None,
    stress: Callable | None = None,
    tangent: float = 1.0,
) -> dict:
    """Newton (PETSc SNES) on the reduced system for a strain-rate dependent viscosity.

    Args:
        viscosity: ``D -> eta`` returning a UFL expression of the strain-rate tensor D
            (and particle fields via ``swarm.ufl_field``); the stress is
            ``2 eta(D) D + tau_e`` with the particle field ``tau_e`` held fixed.
        stress: ``D -> tau`` returning the whole deviatoric stress as a UFL
            expression (e.g. ``rheology.ufl_stress``): use it when the elastic
            history term depends on D as well (a yielding viscoelastic material,
            ``tau_e = eta_eff(D) tau_hat / (mu dt_e)``), so that the residual is the
            one Picard converges to. Exactly one of ``viscosity`` and ``stress``.
        linear_solver: ``"direct"`` (MUMPS) or ``"fieldsplit"``; default: the
            solver type this StokesSolver was built with.
        tangent: ``beta`` in ``J = beta J_Newton + (1 - beta) J_Picard``: 1 is Newton,
            0 is Picard written as a defect correction (``J_Picard`` freezes the
            viscosity at the current iterate), values between damp the part of the
            tangent that the yield cap makes nearly singular. With ``stress=`` and
            ``beta < 1``, ``viscosity=`` must also be given (the frozen viscosity).

    The residual ``F(u, p) = int 2 eta(D(u)) D(u):D(v) - p div v - q div u - rhs``
    is integrated at the particles; ``J = ufl.derivative(F)``; both are reduced with
    the constraint: F_r = P^T F(P x_r + g), J_r = P^T J P. (``NonlinearProblem``
    cannot impose the P-constraints, hence an own SNES.) The current (u, p) is
    the initial guess.
    """
    linear_solver = solver.solver_type if linear_solver is None else linear_solver
    if linear_solver not in ("direct", "fieldsplit"):
        raise ValueError(f"linear_solver={linear_solver!r}: expected 'direct' or 'fieldsplit'")
    if linear_solver == "direct" and solver._attach_ns:
        raise ValueError(
            "linear_solver='direct' needs a StokesSolver built with solver='direct' when the "
            "problem has a null space (its dofs are pinned at construction)"
        )
    if stress is None and viscosity is None:
        raise ValueError("solve_newton needs exactly one of viscosity= and stress= (both only with tangent < 1)")
    beta = float(tangent)
    if not (0.0 <= beta <= 1.0):
        raise ValueError(f"tangent={tangent!r} must lie in [0, 1]")
    if stress is not None and viscosity is not None and beta == 1.0:
        raise ValueError("solve_newton needs exactly one of viscosity= and stress= (both only with tangent < 1)")
    if stress is not None and viscosity is None and beta < 1.0:
        raise ValueError(f"tangent={tangent!r} < 1 with stress= needs viscosity= too (the frozen Picard viscosity)")
    dxp = solver.swarm.dx
    v, q = ufl.TestFunction(solver.V), ufl.TestFunction(solver.Q)
    du, dp = ufl.TrialFunction(solver.V), ufl.TrialFunction(solver.Q)
    u, p = solver.u, solver.p
    D = solver._D
    if stress is None:
        eta = viscosity(D(u))
        F0 = 2 * eta * ufl.inner(D(u), D(v)) * dxp - p * ufl.div(v) * dxp
        rhs = solver._rhs_terms(v)
    else:
        eta = solver.eta if viscosity is None else viscosity(D(u))
        F0 = ufl.inner(stress(D(u)), D(v)) * dxp - p * ufl.div(v) * dxp
        keep = solver.has_elastic
        solver.has_elastic = False  # the history term is part of stress(D)
        try:
            rhs = solver._rhs_terms(v)
        finally:
            solver.has_elastic = keep
    for t in rhs:
        F0 = F0 - t
    if solver.body_force is not None:
        F0 = F0 - ufl.inner(solver.body_force, v) * ufl.dx(domain=solver.mesh)
    F1 = -q * ufl.div(u) * dxp
    J = [
        [ufl.derivative(F0, u, du), ufl.derivative(F0, p, dp)],
        [ufl.derivative(F1, u, du), None],
    ]
    if beta < 1.0:
        J_picard = [2 * eta * ufl.inner(D(du), D(v)) * dxp, -dp * ufl.div(v) * dxp]
        J[0] = [beta * J[0][k] + (1.0 - beta) * J_picard[k] for k in range(2)]
    Fc = _form([F0, F1])
    Jc = _form(J)
    Pc = eta_cell = None
    if linear_solver == "fieldsplit":
        if solver.schur_weight == "cell_mean":  # as in StokesSolver, from the current eta(D(u))
            eta_cell = dolfinx.fem.Function(solver.eta_cell.function_space if solver.eta_cell is not None
                                            else dolfinx.fem.functionspace(solver.mesh, ("DG", 0)))
            kp = solver.Q.element.basix_element.degree
            mq = (1.0 / eta_cell) * dp * q * ufl.dx(domain=solver.mesh, degree=2 * kp)
        else:
            mq = (1.0 / eta) * dp * q * dxp
        Pc = _form([[J[0][0], None], [None, mq]])

    def update_eta_cell():
        if eta_cell is not None:
            solver._update_eta_cell(eta_cell, solver.swarm.evaluate(eta))
    c = solver.constraint
    lay = c.layout
    Jm = dolfinx.fem.petsc.create_matrix(Jc, kind="mpi")
    Pm = dolfinx.fem.petsc.create_matrix(Pc, kind="mpi") if Pc else None
    Fv = dolfinx.fem.petsc.create_vector([solver.V, solver.Q], kind="mpi")

    def set_state(x_r):
        c.expand_to_functions(x_r, [u, p])

    def fn(snes, x_r, F_r):
        set_state(x_r)
        with Fv.localForm() as fl:
            fl.set(0.0)
        dolfinx.fem.petsc.assemble_vector(Fv, Fc)
        Fv.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        t = lay.create_vector()
        with Fv.localForm() as fl:
            t.array[:] = fl.array[: lay.n_owned]
        c.P.multTranspose(t, F_r)
        t.destroy()

    def jac(snes, x_r, Jr, Pr):
        set_state(x_r)
        Jm.zeroEntries()
        dolfinx.fem.petsc.assemble_matrix(Jm, Jc)
        Jm.assemble()
        Jm.PtAP(c.P, result=Jr)
        if Pm is not None:
            update_eta_cell()
            Pm.zeroEntries()
            dolfinx.fem.petsc.assemble_matrix(Pm, Pc)
            Pm.assemble()
            Pm.PtAP(c.P, result=Pr)
        if solver._attach_ns:
            Jr.setNullSpace(solver._nullspace())

    # initial matrices (symbolic PtAP once, reused by every Newton step)
    x0 = solver._state_reduced()
    set_state(x0)
    Jm.zeroEntries()
    dolfinx.fem.petsc.assemble_matrix(Jm, Jc)
    Jm.assemble()
    Jr = Jm.PtAP(c.P)
    Pr = Jr
    if Pm is not None:
        update_eta_cell()
        Pm.zeroEntries()
        dolfinx.fem.petsc.assemble_matrix(Pm, Pc)
        Pm.assemble()
        Pr = Pm.PtAP(c.P)
    snes = PETSc.SNES().create(solver.comm)
    prefix = solver.options_prefix + "newton_"
    snes.setOptionsPrefix(prefix)
    Fr = c.create_reduced_vector()
    snes.setFunction(fn, Fr)
    snes.setJacobian(jac, Jr, Pr)
    snes.setTolerances(rtol=rtol, atol=atol, max_it=max_it)
    opts = PETSc.Options()
    from mpic_fenicsx.solvers.stokes import _clear_options, _default_direct_options, _default_fieldsplit_options, reason_name

    lopts = _default_fieldsplit_options() if linear_solver == "fieldsplit" else _default_direct_options()
    lopts["ksp_rtol"] = min(1e-10, lopts.get("ksp_rtol", 1e-10))
    lopts.update(petsc_options or {})
    for k, val in lopts.items():
        opts[prefix + k] = val
    opts[prefix + "snes_type"] = opts.getString(prefix + "snes_type", "newtonls")
    opts[prefix + "snes_linesearch_type"] = opts.getString(prefix + "snes_linesearch_type", "bt")
    ksp = snes.getKSP()
    if linear_solver == "fieldsplit":
        pc = ksp.getPC()
        pc.setType("fieldsplit")
        is_u, is_p = c.reduced_is(0), c.reduced_is(1)
        is_u.compose("nearnullspace", solver._near_nullspace(is_u))
        pc.setFieldSplitIS(("u", is_u), ("p", is_p))
    snes.setFromOptions()
    if solver._attach_ns:
        Jr.setNullSpace(solver._nullspace())
    snes.setConvergenceHistory()
    t0 = time.perf_counter()
    x = x0.copy()
    try:
        snes.solve(None, x)
    finally:  # sub-solver options are read during the solve
        _clear_options(prefix, lopts)
        _clear_options(prefix, {"snes_type": 0, "snes_linesearch_type": 0})
    reason = snes.getConvergedReason()
    hist = snes.getConvergenceHistory()[0]
    lits = snes.getConvergenceHistory()[1]
    set_state(x)
    solver._remove_null_components()
    info = {
        "newton_iterations": int(snes.getIterationNumber()),
        "reason": reason_name(reason, "SNES"),
        "residual_history": [float(h) for h in hist],
        "ksp_iterations_per_newton": [int(i) for i in lits],
        "time": time.perf_counter() - t0,
        "solver": f"newton+{linear_solver}",
    }
    solver.last_info = info
    if reason < 0:
        raise RuntimeError(f"Newton (SNES) did not converge: {info['reason']} after {info['newton_iterations']} its")
    return info
