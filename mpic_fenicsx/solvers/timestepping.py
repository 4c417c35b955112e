"""Time loop of the particle-in-cell Stokes method: solve, advance, advect, output.

One :meth:`TimeLoop.step` of length ``dt`` (seed paper §3.4; Moresi et al. 2003):

1. ``dt = min(C h_min / max|u|, dt_max, dt_e, t_next_output - t)`` from the velocity of
   the previous solve (``C`` the Courant number, ``h_min`` the shortest mesh edge,
   ``max|u|`` over the velocity nodes); the very first step solves once with ``dt_max``
   to get a velocity to measure;
2. Stokes with Picard iterations: the rheology writes ``eta_eff``/``tau_e`` from
   ``D = sym(grad u)``, ``W = skew(grad u)`` and ``p`` of the latest iterate, evaluated
   at the particles (:meth:`Swarm.evaluate`), then ``StokesSolver.solve`` alternates
   linear solves and updates until the residual is below ``picard_rtol``;
3. ``rheology.advance`` with the converged ``D, W, p`` (stress history rotation and
   moving-window average, plastic strain);
4. advection of the particles with explicit Runge-Kutta (``order``) in the converged
   velocity, with a wrap into ``[x0, x1)`` along periodic axes, and relocation;
5. population control (unless the control is attached to the swarm, in which case the
   relocation already applied it);
6. output at a cadence (every ``output_every`` steps and at ``output_times``, which the
   time step is clipped to hit): particles with :meth:`Swarm.write`, u and p with
   ``dolfinx.io.VTXWriter``, then the ``on_output`` callbacks.

Every step appends a record (time, dt, Picard and Krylov iterations, residuals, wall
times, relocation and population counts, rheology statistics) to :attr:`TimeLoop.records`.

Checkpoint / restart (:mod:`mpic_fenicsx.solvers.loop_state`): :meth:`TimeLoop.checkpoint`
writes the swarm (:meth:`Swarm.checkpoint`), the velocity and pressure keyed by their dof
coordinates (independent of the partition), the time, the step count, the
population-control counters (they key its random draws), the records and the caller's
data. Rebuild the scene on the restored swarm (:func:`restart_swarm`), construct a new
loop and call :meth:`TimeLoop.restore`: the continued run equals the uninterrupted one to
round-off.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import dolfinx.fem
import dolfinx.mesh
import numpy as np
import ufl

from mpic_fenicsx.solvers import loop_state
from mpic_fenicsx.solvers.anderson import AndersonMixer
from mpic_fenicsx.solvers.bcs import Periodic
from mpic_fenicsx.solvers.loop_state import (
    function_by_coordinates,
    restart_swarm,
    set_function_by_coordinates,
)

__all__ = [
    "TimeLoop",
    "configure_fieldsplit",
    "function_by_coordinates",
    "restart_swarm",
    "set_function_by_coordinates",
]


def _finite_positive(name: str, v, allow_inf: bool = False) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}={v!r} must be a positive number") from e
    if not (f > 0) or (not allow_inf and not math.isfinite(f)) or math.isnan(f):
        raise ValueError(
            f"{name}={v!r} must be a positive {'number' if allow_inf else 'finite number'}"
        )
    return f


def configure_fieldsplit(solver) -> None:
    """Set up the KSP of a fieldsplit ``StokesSolver`` with its sub-solver options applied.

    Collective; idempotent.

    Workaround: ``StokesSolver._setup_ksp`` removes its options from the PETSc database
    right after ``KSP.setFromOptions``, but PCFieldSplit creates and configures its
    sub-KSPs only at ``PCSetUp`` (the first solve), so the ``fieldsplit_u_*`` /
    ``fieldsplit_p_*`` options never reach them and the velocity block is solved with
    PETSc's defaults (GMRES + ILU to rtol 1e-5 inside every outer iteration). This
    assembles, creates the KSP, puts the options back, calls ``KSP.setUp`` and removes
    them again. A no-op for the direct solver. ``StokesSolver`` now calls
    ``KSP.setUp`` before removing its options itself; this stays harmless (the options
    are applied again, unchanged) for solvers built before that fix. Also a no-op for
    ``schur="al"``, whose outer PC is the augmented Lagrangian's own (it sets up its
    inner solvers when it is attached).
    """
    if getattr(solver, "solver_type", None) != "fieldsplit" or getattr(
        solver, "_fieldsplit_configured", False
    ):
        return
    if getattr(solver, "schur", None) == "al":
        solver._fieldsplit_configured = True
        return
    solver.assemble()
    if solver.ksp is None:
        solver._setup_ksp()
    opts = PETSc.Options()
    pre = solver.options_prefix
    for k, v in solver.petsc_options.items():
        opts[pre + k] = v
    try:
        solver.ksp.setFromOptions()
        solver.ksp.setUp()
        for sub in solver.ksp.getPC().getFieldSplitSubKSP():
            sub.setFromOptions()
            sub.getPC().setFromOptions()
    finally:
        for k in solver.petsc_options:
            opts.delValue(pre + k)
    solver._fieldsplit_configured = True


# -------------------------------------------------------------------- loop
class TimeLoop:
    """Time stepping of a :class:`~mpic_fenicsx.solvers.stokes.StokesSolver` scene.

    Collective: creating it, every step, solve, output and checkpoint.

    Args:
        solver: The Stokes solver (its swarm carries the particles).
        rheology: A :class:`~mpic_fenicsx.materials.composite.Rheology` (allocated on
            the swarm), or None for fixed particle fields (one linear solve a step).
        courant: Courant number ``C`` in ``dt = C h_min / max|u|`` (> 0).
        dt_max: Largest time step (default inf).
        dt_e: Elastic time step (required if the rheology is elastic; also caps dt).
        order: Runge-Kutta order of the advection (1-4; default 2).
        periodic: ``{axis: (lo, hi)}`` to wrap particles in; default: detected from the
            solver's :class:`~mpic_fenicsx.solvers.bcs.Periodic` conditions.
        population: A :class:`~mpic_fenicsx.swarm.PopulationControl` applied after each
            advection (if it is attached to the swarm, the relocation applies it).
        picard_rtol, picard_max_it: Picard tolerance and iteration limit.
        picard_norm: Stopping measure of the Picard iterations: ``"solution"`` (default;
            relative max-norm change of u and of p between iterates) or ``"residual"``
            (``StokesSolver.solve``: the relative residual re-assembled with the updated
            fields). The solution measure does not depend on how the solver fixes the
            pressure level in a closed box (before commit bb886e6 the re-assembled
            residual had a floor of 1e-3..1e-1 there, from the zero-mean shift of p
            with particle weights that do not integrate ``div v`` exactly).
        picard_acceleration: ``"none"`` (default: the next iterate is the last solution)
            or ``"anderson"``: Anderson acceleration of the Picard iterations stopped by
            the solution measure (:class:`~mpic_fenicsx.solvers.anderson.AndersonMixer`;
            the next iterate combines the last ``anderson_depth + 1`` solutions, and the
            particle fields are evaluated at it). The stopping test is the same: the
            relative change from the input of a solve to its solution. Needs
            ``picard_norm="solution"`` and ``nonlinear="picard"`` (ValueError otherwise).
        anderson_depth: Number of residual differences the Anderson mixer keeps.
        on_picard_fail: ``"warn"`` (record ``picard_converged=False``, continue with the
            last iterate) or ``"raise"``. A diverged linear solve always raises.
        nonlinear: ``"picard"`` (default) or ``"newton"``: each step is solved by
            :func:`~mpic_fenicsx.solvers.stokes_newton.solve_newton` on the rheology's
            UFL stress (``Rheology.ufl_stress``, with the spin of the iterate rotating the
            history), stopped at the relative residual ``newton_options["rtol"]``
            (default 1e-8); ``picard_converged`` then records whether Newton converged,
            ``picard_iterations`` its iterations, and ``on_picard_fail`` applies.
        newton_options: Keyword arguments of ``solve_newton`` (default ``picard_it=3,
            max_it=30, rtol=1e-8, residual_reference="zero"``: relative to the residual
            of the zero state, the load; e.g. ``spd=0.9``).
        output: Output directory (None: no files).
        output_every: Write every this many steps (0: only at ``output_times``).
        output_times: Times at which to write; the time step is clipped to hit them.
        write_particles, write_fields: What to write at an output.
        on_output: Callables ``f(loop)`` run at every output (after the files).
        relocate_policy: Policy for particles leaving a non-periodic domain.
        progress: tqdm progress bar on rank 0 in :meth:`run`.
        coupling: How flow and transport are coupled in a step. ``"explicit"``
            (default): one solve with the particles at ``t``, then the particles move
            in that velocity, frozen over the step (first order in ``dt``).
            ``"predictor_corrector"``: the particles move tentatively in ``u^n``, the
            flow is solved again there (``u*``, at ``t + dt``), and the particles move
            from where they were in ``(u^n + u*) / 2`` (second order in ``dt``; two
            solves a step). The stress history is advanced once, with the solution at
            ``t``, as in the explicit coupling.
    """

    def __init__(
        self,
        solver,
        rheology=None,
        *,
        courant: float = 0.5,
        dt_max: float = math.inf,
        dt_e: float | None = None,
        order: int = 2,
        periodic: Mapping[int, tuple[float, float]] | None = None,
        population=None,
        picard_rtol: float = 1e-3,
        picard_max_it: int = 25,
        picard_norm: str = "solution",
        picard_acceleration: str = "none",
        anderson_depth: int = 5,
        on_picard_fail: str = "warn",
        nonlinear: str = "picard",
        newton_options: Mapping[str, Any] | None = None,
        output: str | os.PathLike | None = None,
        output_every: int = 0,
        output_times: Sequence[float] = (),
        write_particles: bool = True,
        write_fields: bool = True,
        on_output: Sequence[Callable] = (),
        relocate_policy: str = "remove",
        progress: bool = True,
        coupling: str = "explicit",
    ):
        """Validate the controls and measure the mesh; arguments as in the class docstring.

        Collective (the smallest cell size and periodic extents are reduced over ranks).
        """
        from mpic_fenicsx.swarm.advect import TABLEAUS, _check_periodic

        self.solver = solver
        self.swarm = solver.swarm
        self.mesh = solver.mesh
        self.comm = self.mesh.comm
        self.rheology = rheology
        self.courant = _finite_positive("courant", courant)
        self.dt_max = _finite_positive("dt_max", dt_max, allow_inf=True)
        if rheology is not None and getattr(rheology, "elastic", False):
            if dt_e is None:
                raise ValueError(
                    "dt_e is required: the rheology has an elastic material "
                    "(choose dt_e, e.g. eta/mu)"
                )
        self.dt_e = None if dt_e is None else _finite_positive("dt_e", dt_e)
        if isinstance(order, bool) or order not in TABLEAUS:
            raise ValueError(f"order={order!r} must be one of {sorted(TABLEAUS)}")
        self.order = int(order)
        gdim = self.mesh.geometry.dim
        if periodic is None:
            periodic = self._detect_periodic()
        self.periodic = _check_periodic(periodic, gdim)
        self.population = population
        self.picard_rtol = _finite_positive("picard_rtol", picard_rtol)
        if (
            isinstance(picard_max_it, bool)
            or not isinstance(picard_max_it, (int, np.integer))
            or picard_max_it < 1
        ):
            raise ValueError(f"picard_max_it={picard_max_it!r} must be an int >= 1")
        self.picard_max_it = int(picard_max_it)
        if on_picard_fail not in ("warn", "raise"):
            raise ValueError(f"on_picard_fail={on_picard_fail!r}: expected 'warn' or 'raise'")
        self.on_picard_fail = on_picard_fail
        if picard_norm not in ("solution", "residual"):
            raise ValueError(f"picard_norm={picard_norm!r}: expected 'solution' or 'residual'")
        self.picard_norm = picard_norm
        if picard_acceleration not in ("none", "anderson"):
            raise ValueError(
                f"picard_acceleration={picard_acceleration!r}: expected 'none' or 'anderson'"
            )
        if picard_acceleration == "anderson" and (
            picard_norm != "solution" or nonlinear != "picard"
        ):
            raise ValueError(
                f"picard_acceleration='anderson' accelerates the Picard iterations stopped by "
                f"the solution change: it needs picard_norm='solution' and nonlinear='picard' "
                f"(got picard_norm={picard_norm!r}, nonlinear={nonlinear!r})"
            )
        self.picard_acceleration = picard_acceleration
        self._mixer = (
            AndersonMixer(self.comm, anderson_depth) if picard_acceleration == "anderson" else None
        )
        if nonlinear not in ("picard", "newton"):
            raise ValueError(f"nonlinear={nonlinear!r}: expected 'picard' or 'newton'")
        self.nonlinear = nonlinear
        self.newton_options = {
            "picard_it": 3,
            "max_it": 30,
            "rtol": 1e-8,
            "residual_reference": "zero",
            **dict(newton_options or {}),
        }
        bad = set(self.newton_options) & {"viscosity", "stress", "on_fail"}
        if bad:
            raise ValueError(
                f"newton_options={newton_options!r}: {sorted(bad)} are set by the time loop"
            )
        self._newton_dt = None
        self.output = None if output is None else Path(output)
        if (
            isinstance(output_every, bool)
            or not isinstance(output_every, (int, np.integer))
            or output_every < 0
        ):
            raise ValueError(f"output_every={output_every!r} must be an int >= 0")
        self.output_every = int(output_every)
        ot = np.asarray(sorted(float(t) for t in output_times), dtype=np.float64)
        if ot.size and not np.all(np.isfinite(ot)):
            raise ValueError(f"output_times={output_times!r} must be finite")
        self.output_times = ot
        self.write_particles = bool(write_particles)
        self.write_fields = bool(write_fields)
        self.on_output = list(on_output)
        self.relocate_policy = relocate_policy
        self.progress = bool(progress)
        if coupling not in ("explicit", "predictor_corrector"):
            raise ValueError(f"coupling={coupling!r}: expected 'explicit' or 'predictor_corrector'")
        self.coupling = coupling
        self._u_mean = None

        self.t = 0.0
        self.step_count = 0
        self.records: list[dict[str, Any]] = []
        self.outputs: list[dict[str, Any]] = []
        self._solved = False
        self._writers: dict[str, Any] = {}
        u, p = solver.u, solver.p
        self._D = ufl.sym(ufl.grad(u))
        self._W = ufl.skew(ufl.grad(u))
        self._p = p
        self.h_min = self._h_min()

    # ----------------------------------------------------------- helpers
    def _detect_periodic(self) -> dict[int, tuple[float, float]]:
        out = {}
        x = self.mesh.geometry.x
        for bc in getattr(self.solver, "bcs", []):
            if isinstance(bc, Periodic):
                if bc.bounds is not None:
                    lo, hi = bc.bounds
                else:
                    a = bc.axis
                    lo = self.comm.allreduce(
                        float(x[:, a].min()) if len(x) else math.inf, op=MPI.MIN
                    )
                    hi = self.comm.allreduce(
                        float(x[:, a].max()) if len(x) else -math.inf, op=MPI.MAX
                    )
                out[int(bc.axis)] = (float(lo), float(hi))
        return out

    def _h_min(self) -> float:
        msh = self.mesh
        msh.topology.create_entities(1)
        ne = msh.topology.index_map(1).size_local
        h = math.inf
        if ne:
            g = dolfinx.mesh.entities_to_geometry(msh, 1, np.arange(ne, dtype=np.int32))
            xe = msh.geometry.x[g]  # (ne, nodes per edge, 3); the first two are the vertices
            h = float(np.linalg.norm(xe[:, 1] - xe[:, 0], axis=1).min())
        return float(self.comm.allreduce(h, op=MPI.MIN))

    def max_velocity(self) -> float:
        """Global max of ``|u|`` over the velocity nodes.

        Collective.
        """
        u = self.solver.u
        bs = u.function_space.dofmap.index_map_bs
        n = u.function_space.dofmap.index_map.size_local
        a = u.x.array.reshape(-1, bs)[:n]
        m = float(np.sqrt((a**2).sum(axis=1)).max()) if n else 0.0
        return float(self.comm.allreduce(m, op=MPI.MAX))

    def _next_output_time(self) -> float | None:
        tol = 1e-12 * max(1.0, abs(self.t))
        later = self.output_times[self.output_times > self.t + tol]
        return float(later[0]) if later.size else None

    def choose_dt(self) -> float:
        """Courant time step from the current velocity, with the caps (see module doc).

        Collective.
        """
        vmax = self.max_velocity()
        dt = self.courant * self.h_min / vmax if vmax > 0 else math.inf
        dt = min(dt, self.dt_max)
        if self.dt_e is not None:
            dt = min(dt, self.dt_e)
        tn = self._next_output_time()
        if tn is not None:
            dt = min(dt, tn - self.t)
        if not math.isfinite(dt):
            raise ValueError(
                "no finite time step: the velocity is zero and dt_max, dt_e and output_times "
                "give no bound; set dt_max"
            )
        return dt

    def particle_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(D, W, p) of the current velocity/pressure at the particles.

        Not collective.
        """
        sw = self.swarm
        return sw.evaluate(self._D), sw.evaluate(self._W), sw.evaluate(self._p).reshape(-1)

    # ------------------------------------------------------------- solve
    def solve(self, dt: float) -> dict[str, Any]:
        """Picard-converged Stokes solve for a step of length ``dt`` (no advance).

        Collective.
        """
        st, rh, sw = self.solver, self.rheology, self.swarm
        t0 = time.perf_counter()
        configure_fieldsplit(st)
        if rh is None:
            info = dict(st.solve())
            info["picard_converged"] = True
        else:

            def update(u, p):
                D, W, pp = self.particle_state()
                rh.update(sw.fields, D, W, pp, dt, self.dt_e)

            update(st.u, st.p)
            if self.nonlinear == "newton":
                info = self._newton(dt, update)
            elif self.picard_norm == "residual":
                try:
                    info = dict(
                        st.solve(
                            update_viscosity=update,
                            rtol=self.picard_rtol,
                            max_it=self.picard_max_it,
                        )
                    )
                    info["picard_converged"] = True
                except RuntimeError:
                    info = dict(st.last_info)
                    linear_failed = "residual_history" not in info or str(
                        info.get("reason", "")
                    ).startswith("DIVERGED")
                    if linear_failed or self.on_picard_fail == "raise":
                        raise
                    info["picard_converged"] = False
            else:
                info = self._picard_velocity(update)
            if not info["picard_converged"]:
                if self.nonlinear == "newton":
                    what, tol, cap, norm = (
                        "Newton",
                        self.newton_options["rtol"],
                        self.newton_options["max_it"],
                        "residual",
                    )
                else:
                    what, tol, cap, norm = (
                        "Picard",
                        self.picard_rtol,
                        self.picard_max_it,
                        self.picard_norm,
                    )
                if self.on_picard_fail == "raise":
                    raise RuntimeError(
                        f"step {self.step_count}: {what} did not reach rtol={tol:g} in "
                        f"{cap} iterations (history {info['residual_history']})"
                    )
                if self.comm.rank == 0:
                    warnings.warn(
                        f"step {self.step_count}: {what} did not reach rtol={tol:g} in "
                        f"{cap} iterations ({norm} {info['residual_history'][-1]:.3e}); "
                        "continuing with the last iterate",
                        RuntimeWarning,
                        stacklevel=3,
                    )
        info["solve_time"] = time.perf_counter() - t0
        self._solved = True
        return info

    def _newton(self, dt: float, update) -> dict[str, Any]:
        """Newton on the rheology's UFL stress for a step of length ``dt`` (collective)."""
        st, rh, sw = self.solver, self.rheology, self.swarm
        if self._newton_dt is None:  # Constants: one compiled form for every dt
            self._newton_dt = (
                dolfinx.fem.Constant(self.mesh, 1.0),
                dolfinx.fem.Constant(self.mesh, 1.0),
            )
        c_dt, c_dte = self._newton_dt
        c_dt.value = float(dt)
        c_dte.value = float(self.dt_e) if self.dt_e is not None else 1.0
        dt_e = c_dte if self.dt_e is not None else None
        coeffs = {
            k: sw.ufl_field(k) for k in ("material", "tau_hat", "plastic_strain") if k in sw.fields
        }
        coeffs["p"] = st.p
        if rh.elastic:
            coeffs["W"] = self._W
        info = dict(
            st.solve_newton(
                stress=lambda D: rh.ufl_stress(D, coeffs, dt_e, c_dt),
                viscosity=lambda D: rh.ufl_viscosity(D, coeffs, dt_e, c_dt),
                on_fail="return",
                **self.newton_options,
            )
        )
        update(st.u, st.p)  # the particle fields of the last iterate
        info.update(
            picard_converged=info["converged"],
            picard_iterations=info["newton_iterations"],
            ksp_iterations_per_picard=info["ksp_iterations_per_newton"],
            residual_history=info["relative_residual_history"],
        )
        return info

    def _picard_velocity(self, update) -> dict[str, Any]:
        """Picard iterations stopped by the relative change of the solution.

        Collective. The change is
        ``max(||u_k - u_{k-1}||_inf / ||u_k||_inf, ||p_k - p_{k-1}||_inf / ||p_k||_inf)``;
        the rheology fields are updated after each linear solve. With Anderson
        acceleration they are updated at the mixed iterate, the next solve's input, and
        at the solution where the iteration stops; a mixed iterate whose solution changed
        more than the previous one restarts the mixer (a plain Picard step).
        """
        st = self.solver
        hist, its = [], []
        converged = False
        u_old = st.u.x.array.copy()
        p_old = st.p.x.array.copy()
        names = [n for n in getattr(st, "field_names", {}).values() if n in self.swarm.fields]
        mixer = self._mixer
        if mixer is not None:
            mixer.reset()
            owned = [
                f.function_space.dofmap.index_map.size_local * f.function_space.dofmap.index_map_bs
                for f in (st.u, st.p)
            ]
            weights = None
        for k in range(1, self.picard_max_it + 1):
            info = st.solve_linear()  # raises on a diverged linear solve
            its.append(int(info["ksp_iterations"]))
            # with mixing, the fields at a solution are needed only where the iteration
            # stops (and at the first, to detect a linear problem): the next solve's
            # input is the mixed iterate
            lazy = mixer is not None and k > 1
            if not lazy:
                before = [self.swarm.fields[n].copy() for n in names]
                update(st.u, st.p)
                # the fields the solver reads did not change (a linear problem): the next
                # solve would repeat this one, so the step is converged after one solve
                same = all(np.array_equal(b, self.swarm.fields[n]) for b, n in zip(before, names))
                if names and self.comm.allreduce(int(same), op=MPI.MIN):
                    hist.append(0.0)
                    converged = True
                    break
            ch, scales = [], []
            for new, old in ((st.u.x.array, u_old), (st.p.x.array, p_old)):
                num = self.comm.allreduce(
                    float(np.abs(new - old).max()) if new.size else 0.0, op=MPI.MAX
                )
                den = self.comm.allreduce(float(np.abs(new).max()) if new.size else 0.0, op=MPI.MAX)
                ch.append(num / den if den > 0 else 0.0)
                scales.append(den)
            # the first iterate is measured against the previous step's solution
            hist.append(max(ch))
            converged = hist[-1] < self.picard_rtol
            if lazy and (converged or k == self.picard_max_it):
                update(st.u, st.p)
            if converged:
                break
            if mixer is not None and k < self.picard_max_it:
                if len(hist) > 1 and hist[-1] > hist[-2]:
                    mixer.reset()  # the mixed iterate did worse: a plain step, fresh history
                if weights is None:  # the first solution's scales, fixed over the step
                    weights = [1.0 / d**2 if d > 0 else 1.0 for d in scales]
                x_new = mixer.mix([u_old, p_old], [st.u.x.array, st.p.x.array], owned, weights)
                u_old[:] = x_new[0]
                p_old[:] = x_new[1]
                st.u.x.array[:] = x_new[0]
                st.p.x.array[:] = x_new[1]
                if lazy or mixer.last_gamma.size:
                    update(st.u, st.p)
            else:
                u_old[:] = st.u.x.array
                p_old[:] = st.p.x.array
        out = dict(st.last_info)
        out.update(
            picard_iterations=k,
            residual_history=hist,
            ksp_iterations_per_picard=its,
            picard_converged=converged,
        )
        return out

    # -------------------------------------------------------------- step
    def step(self, dt: float | None = None) -> dict[str, Any]:
        """One time step (collective). Returns its record (also in :attr:`records`)."""
        from mpic_fenicsx.swarm.advect import advect

        t_start = time.perf_counter()
        pre = None
        if not self._solved:
            pre = self.solve(self.dt_max if math.isfinite(self.dt_max) else (self.dt_e or 1.0))
        if dt is None:
            dt = self.choose_dt()
        dt = _finite_positive("dt", dt)
        info = self.solve(dt)
        rec: dict[str, Any] = {"step": self.step_count + 1, "t_start": self.t, "dt": dt}
        t1 = time.perf_counter()
        if self.rheology is not None:
            D, W, pp = self.particle_state()
            stats = self.rheology.advance(self.swarm.fields, D, W, pp, dt, self.dt_e)
            rec.update(self._reduce_stats(stats))
        t2 = time.perf_counter()
        if self.coupling == "predictor_corrector":
            counts, info_pred = self._predictor_corrector(dt)
            rec["predictor"] = {
                k: info_pred[k] for k in ("picard_iterations", "picard_converged") if k in info_pred
            }
            info["solve_time"] += info_pred["solve_time"]
        else:
            counts = advect(
                self.swarm,
                self.solver.u,
                dt,
                order=self.order,
                policy=self.relocate_policy,
                periodic=self.periodic or None,
            )
        t3 = time.perf_counter()
        pop = None
        pc = self.population
        if pc is not None and self.swarm.population_control is not pc:
            pop = pc.apply(self.swarm)
        t4 = time.perf_counter()
        self.t += dt
        self.step_count += 1
        ksp = info.get("ksp_iterations_per_picard", [info.get("ksp_iterations", 0)])
        rec.update(
            t=self.t,
            picard_iterations=int(info.get("picard_iterations", 1)),
            picard_converged=bool(info["picard_converged"]),
            ksp_iterations=[int(k) for k in ksp],
            ksp_iterations_total=int(sum(ksp)),
            ksp_reason=str(info.get("reason", "")),
            residual_history=[float(r) for r in info.get("residual_history", [])],
            residual=float(info["residual_history"][-1]) if info.get("residual_history") else None,
            relocation=counts.as_dict(),
            population=pop,
            num_particles=int(self.swarm.num_global),
            max_velocity=self.max_velocity(),
            time_solve=info["solve_time"] + (pre["solve_time"] if pre else 0.0),
            time_advance=t2 - t1,
            time_advect=t3 - t2,
            time_population=t4 - t3,
        )
        t5 = time.perf_counter()
        wrote = self._maybe_output()
        rec["output"] = wrote
        rec["time_output"] = time.perf_counter() - t5
        rec["wall_time"] = time.perf_counter() - t_start
        self.records.append(rec)
        # petsc4py queues parallel objects that Python drops (their destruction is
        # collective) instead of freeing them; without this a long parallel run grows by
        # the temporaries of every step (12 GiB per rank after 122 steps at 288 x 48)
        PETSc.garbage_cleanup(self.comm)
        return rec

    def _predictor_corrector(self, dt: float):
        """Move the particles by the predictor-corrector coupling (collective).

        Returns:
            The relocation counts of the corrector and the info of the predicted solve.
        """
        from mpic_fenicsx.swarm.advect import advect

        st, sw = self.solver, self.swarm
        if self._u_mean is None:
            self._u_mean = dolfinx.fem.Function(st.u.function_space, name="velocity_mean")
        w = self._u_mean
        u_n = st.u.x.array.copy()
        snap = sw._snapshot()
        pc = self.population
        kw = {
            "order": self.order,
            "policy": self.relocate_policy,
            "periodic": self.periodic or None,
        }
        advect(sw, st.u, dt, **kw)  # predictor: the configuration at t + dt
        if pc is not None and sw.population_control is not pc:
            pc.apply(sw)
        info = self.solve(dt)  # u* at t + dt (the solver keeps it: next step's first iterate)
        w.x.array[:] = 0.5 * (u_n + st.u.x.array)
        sw._restore(snap)
        counts = advect(sw, w, dt, **kw)  # corrector, from the configuration at t
        return counts, info

    def _reduce_stats(self, stats: Mapping[str, Any]) -> dict[str, Any]:
        comm = self.comm
        out = {
            "n_yielding": int(comm.allreduce(int(stats.get("n_yielding", 0)), op=MPI.SUM)),
            "eta_eff_min": float(
                comm.allreduce(float(stats.get("eta_eff_min", math.inf)), op=MPI.MIN)
            ),
            "eta_eff_max": float(
                comm.allreduce(float(stats.get("eta_eff_max", -math.inf)), op=MPI.MAX)
            ),
            "tau_II_max": float(comm.allreduce(float(stats.get("tau_II_max", 0.0)), op=MPI.MAX)),
        }
        if "plastic_strain_max" in stats:
            out["plastic_strain_max"] = float(
                comm.allreduce(float(stats["plastic_strain_max"]), op=MPI.MAX)
            )
        return out

    def run(
        self,
        t_end: float | None = None,
        steps: int | None = None,
        desc: str = "time loop",
        until: Callable[[dict[str, Any]], bool] | None = None,
    ) -> list[dict]:
        """Step until ``t >= t_end`` (to round-off), ``steps`` more steps, or ``until`` says so.

        Collective.

        Args:
            t_end: Stop time.
            steps: Largest number of steps of this call.
            desc: Progress-bar label.
            until: Called after every step with its record (on every rank); the loop
                stops after the first step at which it returns True on any rank (the
                answers are combined, so a callback that looks at rank-local data
                cannot leave the ranks in different steps). E.g. a steady-state test.

        Returns:
            The records of these steps.
        """
        if t_end is None and steps is None and until is None:
            raise ValueError("run: give t_end, steps and/or until")
        if until is not None and not callable(until):
            raise TypeError(f"until={until!r} must be callable (record -> bool)")
        if steps is not None and (
            isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0
        ):
            raise ValueError(f"steps={steps!r} must be an int >= 0")
        t_end = None if t_end is None else float(t_end)
        if (
            t_end is not None
            and self.t < t_end
            and not np.any(np.isclose(self.output_times, t_end))
        ):
            self.output_times = np.sort(np.append(self.output_times, t_end))
        bar = None
        if self.progress and self.comm.rank == 0:
            from tqdm import tqdm

            bar = tqdm(total=steps if t_end is None else None, desc=desc, unit="step", leave=False)
        recs = []
        try:
            while True:
                if steps is not None and len(recs) >= steps:
                    break
                if t_end is not None and self.t >= t_end - 1e-12 * max(1.0, abs(t_end)):
                    break
                r = self.step()
                recs.append(r)
                if bar is not None:
                    bar.set_postfix(
                        t=f"{self.t:.4g}",
                        dt=f"{r['dt']:.2e}",
                        picard=r["picard_iterations"],
                        ksp=r["ksp_iterations_total"],
                    )
                    bar.update()
                if until is not None and self.comm.allreduce(bool(until(r)), op=MPI.LOR):
                    break
        finally:
            if bar is not None:
                bar.close()
        return recs

    # ------------------------------------------------------------ output
    def _maybe_output(self) -> bool:
        tol = 1e-12 * max(1.0, abs(self.t))
        hit = bool(self.output_times.size and np.any(np.abs(self.output_times - self.t) <= tol))
        if self.output_every and self.step_count % self.output_every == 0:
            hit = True
        if hit:
            self.write()
        return hit

    def write(self) -> None:
        """Write the output files now and run the ``on_output`` callbacks.

        Collective.
        """
        if self.output is not None:
            if self.comm.rank == 0:
                self.output.mkdir(parents=True, exist_ok=True)
            self.comm.barrier()
            if self.write_particles:
                self.swarm.write(str(self.output / "particles"), self.t)
            if self.write_fields:
                from dolfinx.io import VTXWriter

                for name, f in (("velocity", self.solver.u), ("pressure", self.solver.p)):
                    if name not in self._writers:
                        self._writers[name] = VTXWriter(
                            self.comm, str(self.output / f"{name}.bp"), [f], engine="BP4"
                        )
                    self._writers[name].write(self.t)
        self.outputs.append({"step": self.step_count, "t": self.t})
        for cb in self.on_output:
            cb(self)

    def close(self) -> None:
        """Close the VTX writers.

        Collective.
        """
        for w in self._writers.values():
            w.close()
        self._writers = {}

    # ------------------------------------------------- checkpoint/restart
    def _pc(self):
        return self.population if self.population is not None else self.swarm.population_control

    def checkpoint(self, path: str | os.PathLike, user_data: dict | None = None) -> Path:
        """Save the whole state to directory ``path`` (collective).

        Files: ``swarm/`` (every particle and field, exactly: one file per rank and an
        index, see :mod:`mpic_fenicsx.swarm.checkpoint`), ``state_<token>.npz`` (rank 0:
        u and p keyed by dof coordinates, time, step count, population-control
        counters, records, ``user_data``). The swarm's index names the state file and
        is replaced last, atomically, so a checkpoint overwritten in place is either
        the old one or the new one whole, whenever the run is stopped; the old state
        file is deleted after that.

        Args:
            path: The checkpoint directory (created if needed).
            user_data: JSON-serialisable data of the caller (a demo's diagnostics),
                saved with the state and returned by :meth:`restore` on every rank;
                rank 0's is saved (the other ranks may pass None).

        Returns:
            The checkpoint directory.

        Raises:
            OSError: (on every rank) a file could not be written.
            TypeError: (on every rank) ``user_data`` is not a JSON-serialisable dict.
        """
        return loop_state.save(self, path, user_data)

    def restore(self, path: str | os.PathLike) -> dict | None:
        """Load u, p, time, step count, population counters and records of :meth:`checkpoint`.

        Collective. The loop must be built on the restored swarm.

        Returns:
            The ``user_data`` given to :meth:`checkpoint` (None if none), on every rank.
        """
        return loop_state.load(self, path)

    # ------------------------------------------------------------ summary
    def summary(self) -> dict[str, Any]:
        """Totals over :attr:`records`.

        Not collective.
        """
        R = self.records
        if not R:
            return {"steps": 0}
        return {
            "steps": len(R),
            "t": self.t,
            "picard_iterations_total": int(sum(r["picard_iterations"] for r in R)),
            "ksp_iterations_total": int(sum(r["ksp_iterations_total"] for r in R)),
            "picard_unconverged_steps": int(sum(not r["picard_converged"] for r in R)),
            "wall_time_total": float(sum(r["wall_time"] for r in R)),
            "wall_time_per_step": float(np.mean([r["wall_time"] for r in R])),
        }
