"""Incompressible Stokes flow at infinite Prandtl number with particle quadrature.

Seed paper eqs. (11)-(12): ``-div(2 eta_eff D(u)) + grad p = rho g (+ div tau_e)``,
``div u = 0``. The material data are PARTICLE FIELDS read at the integration points
(the particles) through ``swarm.dx``:

* ``eta_eff`` (required) - effective viscosity;
* ``rho`` (optional) - density, buoyancy ``rho g``;
* ``tau_e`` (optional, gdim x gdim) - elastic history stress; the total deviatoric
  stress is ``tau = 2 eta_eff D(u) + tau_e``, so ``tau_e`` enters the right-hand side
  as ``-int tau_e : D(v)``.

Weak form: ``a(u, p; v, q) = int 2 eta D(u):D(v) dx_p - int p div v + q div u dx_G``:
the viscous term and the right-hand side at the particles (``dx_p``), the divergence
terms, which carry no particle field, by a Gauss rule that integrates them exactly
(``dx_G``, degree ``k_u - 1 + k_p`` on simplices; ``divergence_quadrature``).

Matrix layout (choice): one monolithic PETSc AIJ matrix in DOLFINx's block layout of
``[V, Q]`` (``kind="mpi"``), because every boundary condition (Dirichlet, free slip,
periodicity) is a linear constraint u = P u_r + g reduced with ``MatPtAP``
(:mod:`~mpic_fenicsx.solvers.constraints`); the reduced system is monolithic and the
fields are split by index sets of the reduced dofs (PCFieldSplit with IS). FGMRES with
an upper block-triangular Schur preconditioner; GMRES + GAMG on the velocity block
with the rigid body modes as near-null space; the Schur-complement approximation is
chosen by ``schur`` (:mod:`~mpic_fenicsx.solvers.schur`: the inverse-viscosity
pressure mass with the cell-mean viscosity, the default, or at the particles, or
w-BFBT). A velocity solve that stops at its iteration cap makes the solve raise.

Why the cell mean: a particle-carried viscosity jump that cuts a cell locks the
continuous P2 velocity of the whole cell, so the cut cell behaves like the stiff
material. Weighting the mass by ``1/eta`` at the particles (``schur="particle"``)
treats it as mostly soft, and ``M_p[1/eta]^{-1} S`` has a dozen eigenvalues of order
1/contrast: FGMRES needs 19, 45 and 135 iterations at contrasts 1, 1e2, 1e4 and does
not converge at 1e6 even with exact sub-solves (16 x 16 cells). With the cell mean:
25, 37, 51, 68 (and 230 at 1e8).

Pressure null space: in a closed box (the normal velocity is constrained or
periodic on the whole boundary; no stress boundary condition) the constant pressure
is a null vector, exactly so because the divergence is integrated by Gauss (with
``divergence_quadrature="particles"`` only if the weights integrate ``div v`` exactly
in every cell: ``moment:k_u-1`` without fallbacks). The fieldsplit solver attaches it
as null space and projects the right-hand side; the direct solver pins one pressure
dof (chosen by coordinates); both return the zero-mean pressure, so the level depends
neither on round-off nor on the partition. (A prescribed velocity whose interpolant
has a net boundary flux makes the system inconsistent; the pinned solution then
carries a source at the pin, the projected one does not.)
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from petsc4py import PETSc

import basix.ufl
import dolfinx
import dolfinx.fem
import dolfinx.fem.petsc
import numpy as np
import ufl

from mpic_fenicsx.parallel import agreed
from mpic_fenicsx.quadrature.forms import form as _form
from mpic_fenicsx.solvers.anderson import AndersonMixer, max_norm_weights
from mpic_fenicsx.solvers.bcs import BoundaryCondition, Periodic
from mpic_fenicsx.solvers.constraints import LinearConstraint, periodic_constraint
from mpic_fenicsx.solvers.schur import (
    SCHUR_APPROXIMATIONS,
    InnerSolveMonitor,
    WeightedBFBT,
    default_schur,
    schur_options,
)
from mpic_fenicsx.solvers.stokes_al import (
    AL_VELOCITY_SOLVES,
    AL_WEIGHTS,
    AugmentedLagrangian,
    al_options,
)
from mpic_fenicsx.solvers.stokes_elements import ELEMENT_PAIRS
from mpic_fenicsx.solvers.stokes_elements import check_pair as _check_pair
from mpic_fenicsx.solvers.stokes_nullspace import NullSpaceMixin

__all__ = ["ELEMENT_PAIRS", "StokesSolver", "reason_name"]


def reason_name(reason: int, kind: str = "KSP") -> str:
    """Name of a PETSc converged reason (``kind`` "KSP" or "SNES"), else its number as text.

    Not collective.
    """
    cls = PETSc.KSP.ConvergedReason if kind == "KSP" else PETSc.SNES.ConvergedReason
    for k in dir(cls):
        if not k.startswith("_") and getattr(cls, k) == reason:
            return k
    return str(reason)


def _default_fieldsplit_options() -> dict:
    # Measured on benchmarks/stokes.py (particle-carried inclusion, 16 x 16 P2-P1):
    # classical Gram-Schmidt loses orthogonality at contrast >= 1e4 (FGMRES stalls at
    # 1e-5 even with exact sub-solves), hence modified Gram-Schmidt; one GAMG V-cycle
    # is not robust to viscosity jumps, hence a right-preconditioned GMRES + GAMG (SOR
    # smoothing: Chebyshev's eigenvalue estimates fail at high contrast; CG stops with
    # DIVERGED_INDEFINITE_PC at 1e6) to a relative true residual of 1e-3.
    return {
        "ksp_type": "fgmres",
        "ksp_rtol": 1e-9,
        "ksp_atol": 1e-14,
        "ksp_max_it": 500,
        "ksp_gmres_restart": 200,
        "ksp_gmres_modifiedgramschmidt": None,
        "pc_type": "fieldsplit",
        "pc_fieldsplit_type": "schur",
        "pc_fieldsplit_schur_fact_type": "upper",
        "pc_fieldsplit_schur_precondition": "a11",
        "fieldsplit_u_ksp_type": "gmres",
        "fieldsplit_u_ksp_pc_side": "right",
        "fieldsplit_u_ksp_gmres_restart": 100,
        # classical Gram-Schmidt breaks down at the restart from contrast 1e6 on
        # (8 particle-carried sinkers, 16 x 16: the outer solve then fails; with
        # modified Gram-Schmidt it converges in 71 iterations)
        "fieldsplit_u_ksp_gmres_modifiedgramschmidt": None,
        "fieldsplit_u_ksp_rtol": 1e-3,
        # a safety cap, not a tolerance: a velocity solve that stops here is counted
        # and StokesSolver.solve_linear raises (an inexact inner solve hides the cause)
        "fieldsplit_u_ksp_max_it": 1000,
        "fieldsplit_u_pc_type": "gamg",
        "fieldsplit_u_pc_gamg_threshold": 0.02,
        "fieldsplit_u_mg_levels_ksp_type": "richardson",
        "fieldsplit_u_mg_levels_pc_type": "sor",
        "fieldsplit_u_mg_levels_ksp_max_it": 2,
        "fieldsplit_p_ksp_type": "cg",
        "fieldsplit_p_ksp_rtol": 1e-3,
        "fieldsplit_p_pc_type": "jacobi",
    }


def _default_direct_options() -> dict:
    return {
        "ksp_type": "preonly",
        "pc_type": "lu",
        "pc_factor_mat_solver_type": "mumps",
    }


class StokesSolver(NullSpaceMixin):
    """Stokes flow whose coefficients are particle fields of a swarm.

    Collective: creating it and every solve.

    Args:
        swarm: The swarm (integration points); must carry the field ``eta_eff``.
        bcs: Specs from :mod:`mpic_fenicsx.solvers.bcs` (a list, nested lists allowed).
        elements: A key of :data:`ELEMENT_PAIRS` (default Taylor-Hood ``"P2-P1"``) or
            ``((family, degree), (family, degree))``.
        gravity: Gravity vector g (length gdim) multiplying the particle density
            ``rho``; default ``(0, ..., -1)``. Ignored when the swarm has no ``rho``.
        body_force: Extra UFL vector f (integrated with the standard ``dx``).
        solver: ``"fieldsplit"`` (Schur complement, GAMG) or ``"direct"`` (MUMPS).
        schur: Schur-complement approximation of the fieldsplit solver, one of
            :data:`~mpic_fenicsx.solvers.schur.SCHUR_APPROXIMATIONS`: ``"wbfbt"``
            (weighted BFBT), ``"cell_mean"`` or ``"particle"`` (inverse-viscosity
            pressure mass); default :func:`~mpic_fenicsx.solvers.schur.default_schur`
            of the element pair.
        wbfbt_boundary_factor: w-BFBT only: factor on the weights of the velocity dofs
            of cells touching a constrained boundary.
        al_gamma: ``schur="al"`` (augmented Lagrangian,
            :mod:`~mpic_fenicsx.solvers.stokes_al`; the block-diagonal pressure mass of a
            discontinuous pressure, the lumped one of a continuous pressure): the penalty.
        al_velocity: ``schur="al"``: the velocity-block solve, ``"direct"`` (MUMPS
            Cholesky) or ``"gamg"`` (CG + GAMG).
        al_weight: ``schur="al"``: ``"viscosity"`` (penalty ``al_gamma * eta_K``) or
            ``"unit"`` (penalty ``al_gamma``).
        divergence_quadrature: ``"gauss"`` (default) integrates ``p div v`` and
            ``q div u`` exactly with a Gauss rule of degree ``k_u - 1 + k_p`` (simplices;
            ``k_u + k_p`` on quadrilaterals/hexahedra), so that the constant pressure is
            an exact null vector of a closed box whatever the particle weights;
            ``"particles"`` integrates them at the particles like the viscous term.
        petsc_options: Options overriding the defaults (without the prefix).
        options_prefix: PETSc options prefix of the KSP.
        pressure_nullspace: ``None`` (detect a closed box), ``True`` or ``False``.
        fields: Names of the particle fields, keys ``eta``, ``rho``, ``tau``.
        schur_weight: Older name of ``schur`` for the mass approximations
            (``"cell_mean"`` or ``"particle"``); ``schur`` wins when both are given.
        true_residual_tol: After every linear solve the true relative residual
            ``||b_r - A_r x_r|| / ||b_r||`` is computed; above this value the solve
            raises (a Krylov estimate or a factorisation can be wrong at extreme
            viscosity contrasts).

    PETSc options: ``petsc_options`` override the options database, which overrides
    the defaults, so ``-mpic_stokes_ksp_rtol 1e-6`` on the command line works.
    """

    def __init__(
        self,
        swarm,
        bcs: Sequence = (),
        elements: str | tuple = "P2-P1",
        gravity: Sequence[float] | None = None,
        body_force=None,
        solver: str = "fieldsplit",
        petsc_options: dict | None = None,
        options_prefix: str = "mpic_stokes_",
        pressure_nullspace: bool | None = None,
        fields: dict | None = None,
        schur_weight: str | None = None,
        true_residual_tol: float = 1e-6,
        schur: str | None = None,
        wbfbt_boundary_factor: float = 1.0,
        divergence_quadrature: str = "gauss",
        al_gamma: float = 1e4,
        al_velocity: str = "direct",
        al_weight: str = "viscosity",
    ):
        """Build the spaces, constraint, forms and linear solver. Collective."""
        if solver not in ("fieldsplit", "direct"):
            raise ValueError(f"solver={solver!r}: expected 'fieldsplit' or 'direct'")
        if schur_weight not in (None, "cell_mean", "particle"):
            raise ValueError(f"schur_weight={schur_weight!r}: expected 'cell_mean' or 'particle'")
        if schur is not None and schur not in SCHUR_APPROXIMATIONS:
            raise ValueError(f"schur={schur!r}: expected one of {SCHUR_APPROXIMATIONS}")
        if al_velocity not in AL_VELOCITY_SOLVES:
            raise ValueError(f"al_velocity={al_velocity!r}: expected one of {AL_VELOCITY_SOLVES}")
        if al_weight not in AL_WEIGHTS:
            raise ValueError(f"al_weight={al_weight!r}: expected one of {AL_WEIGHTS}")
        if divergence_quadrature not in ("gauss", "particles"):
            raise ValueError(
                f"divergence_quadrature={divergence_quadrature!r}: expected 'gauss' or 'particles'"
            )
        if not (np.isfinite(true_residual_tol) and true_residual_tol > 0):
            raise ValueError(f"true_residual_tol={true_residual_tol!r} must be a positive number")
        if schur is None:
            schur = schur_weight
        self.true_residual_tol = float(true_residual_tol)
        names = {"eta": "eta_eff", "rho": "rho", "tau": "tau_e"}
        if fields:
            bad = set(fields) - set(names)
            if bad:
                raise ValueError(
                    f"fields={fields!r}: unknown keys {sorted(bad)}; valid keys are {sorted(names)}"
                )
            names.update(fields)
        if names["eta"] not in swarm.fields:
            raise ValueError(
                f"the swarm has no viscosity field {names['eta']!r} "
                f"(fields: {sorted(swarm.fields)}); add it with "
                f"swarm.add_field({names['eta']!r}) and fill it (e.g. by the rheology)"
            )
        self.swarm = swarm
        self.mesh = msh = swarm.mesh
        self.comm = msh.comm
        self.solver_type = solver
        self.field_names = names
        gdim = msh.geometry.dim
        self.gdim = gdim
        cell = msh.basix_cell()
        if isinstance(elements, str):
            if elements not in ELEMENT_PAIRS:
                raise ValueError(
                    f"elements={elements!r}: expected one of {sorted(ELEMENT_PAIRS)} or a pair"
                )
            (fu, ku), (fp, kp) = ELEMENT_PAIRS[elements]
        else:
            try:
                (fu, ku), (fp, kp) = elements
                ku, kp = int(ku), int(kp)
            except (TypeError, ValueError) as e:
                raise ValueError(
                    f"elements={elements!r}: expected ((family, degree), (family, degree))"
                ) from e
        _check_pair(str(fu), ku, str(fp), kp, cell)
        Ve = basix.ufl.element(fu, cell, ku, shape=(gdim,))
        Qe = basix.ufl.element(fp, cell, kp, discontinuous=fp in ("DG", "DPC"))
        self.V = dolfinx.fem.functionspace(msh, Ve)
        self.Q = dolfinx.fem.functionspace(msh, Qe)
        self.u = dolfinx.fem.Function(self.V, name="velocity")
        self.p = dolfinx.fem.Function(self.Q, name="pressure")
        if schur is None:
            schur = default_schur(ku, fp, kp)
        self.schur = schur
        # the mass approximation used where a fieldsplit Newton builds its own (stokes_newton)
        self.schur_weight = schur if schur in ("cell_mean", "particle") else "cell_mean"
        self.divergence_quadrature = divergence_quadrature

        # --------------------------------------------------------- forms
        dxp = swarm.dx
        if divergence_quadrature == "gauss":
            simplex = msh.topology.cell_type in (
                dolfinx.mesh.CellType.triangle,
                dolfinx.mesh.CellType.tetrahedron,
            )
            self.dx_div = ufl.dx(domain=msh, degree=int(ku - 1 + kp if simplex else ku + kp))
        else:
            self.dx_div = dxp
        dxd = self.dx_div
        u, v = ufl.TrialFunction(self.V), ufl.TestFunction(self.V)
        p, q = ufl.TrialFunction(self.Q), ufl.TestFunction(self.Q)
        eta = swarm.ufl_field(names["eta"])
        self.eta = eta

        def D(w):
            return ufl.sym(ufl.grad(w))

        self._D = D
        a = [
            [2 * eta * ufl.inner(D(u), D(v)) * dxp, -p * ufl.div(v) * dxd],
            [-q * ufl.div(u) * dxd, None],
        ]
        if self.schur_weight == "cell_mean":
            self.eta_cell = dolfinx.fem.Function(
                dolfinx.fem.functionspace(msh, ("DG", 0)), name="eta_cell"
            )
            mq = (1.0 / self.eta_cell) * p * q * ufl.dx(domain=msh, degree=2 * kp)
        else:
            self.eta_cell = None
            mq = (1.0 / eta) * p * q * dxp
        pre = [[a[0][0], None], [None, mq]]
        g = np.zeros(gdim)
        g[-1] = -1.0
        if gravity is not None:
            g = np.asarray(gravity, dtype=np.float64)
            if g.shape != (gdim,) or not np.all(np.isfinite(g)):
                raise ValueError(f"gravity={gravity!r}: expected {gdim} finite numbers")
        self.gravity = dolfinx.fem.Constant(msh, g)
        zero = dolfinx.fem.Constant(msh, np.zeros(gdim))
        L0 = ufl.inner(zero, v) * ufl.dx(domain=msh)
        self.has_buoyancy = names["rho"] in swarm.fields
        self.has_elastic = names["tau"] in swarm.fields
        rhs = self._rhs_terms(v)
        for t in rhs:
            L0 = L0 + t
        if body_force is not None:
            L0 = L0 + ufl.inner(body_force, v) * ufl.dx(domain=msh)
        self.body_force = body_force
        L1 = dolfinx.fem.Constant(msh, 0.0) * q * ufl.dx(domain=msh)
        self._a_ufl, self._L_ufl, self._pre_ufl = a, [L0, L1], pre
        self.a = _form(a)
        self.L = _form([L0, L1])
        self.a_pre = (
            _form(pre) if (solver == "fieldsplit" and schur not in ("wbfbt", "al")) else None
        )

        # ------------------------------------------------- constraints
        self.constraint = LinearConstraint([self.V, self.Q])
        self.bcs = _flatten(bcs)
        covered = self._apply_bcs(self.bcs)
        self._covered = covered
        if pressure_nullspace is None:
            pressure_nullspace = self._closed(covered)
        self.pressure_nullspace = bool(pressure_nullspace)
        self.velocity_null_modes = self._find_velocity_null_modes()
        self.has_nullspace = self.pressure_nullspace or bool(self.velocity_null_modes)
        # direct solver: pin one dof per null vector instead of a singular factorisation
        # (MUMPS null-pivot detection proved unreliable here); the null components are
        # removed after the solve in both cases.
        self.pinned = self._pin_null_dofs() if (solver == "direct" and self.has_nullspace) else []
        self._attach_ns = self.has_nullspace and not self.pinned

        # ------------------------------------------------------ PETSc
        self.A = dolfinx.fem.petsc.create_matrix(self.a, kind="mpi")
        self.Apre = dolfinx.fem.petsc.create_matrix(self.a_pre, kind="mpi") if self.a_pre else None
        self.b = dolfinx.fem.petsc.create_vector([self.V, self.Q], kind="mpi")
        self.options_prefix = options_prefix
        self.petsc_options = _merge_options(
            options_prefix,
            {
                **_default_fieldsplit_options(),
                **(al_options(al_velocity) if schur == "al" else schur_options(schur)),
            }
            if solver == "fieldsplit"
            else _default_direct_options(),
            petsc_options,
        )
        self.ksp = None
        self.x_r = None
        self.last_info: dict = {}
        self._Ar = self._Pr = None
        self._Pre_r_src = None
        self._P_pre_reuse = None
        self.inner_monitor = InnerSolveMonitor()
        self._wbfbt = (
            WeightedBFBT(self, wbfbt_boundary_factor)
            if (solver == "fieldsplit" and schur == "wbfbt")
            else None
        )
        self._al = (
            AugmentedLagrangian(self, al_gamma, al_weight)
            if (solver == "fieldsplit" and schur == "al")
            else None
        )
        # the set-up's parallel temporaries (petsc4py frees them only collectively)
        PETSc.garbage_cleanup(self.comm)

    # ------------------------------------------------------------- pieces
    def _rhs_terms(self, v) -> list:
        dxp = self.swarm.dx
        out = []
        if self.has_buoyancy:
            rho = self.swarm.ufl_field(self.field_names["rho"])
            out.append(rho * ufl.inner(self.gravity, v) * dxp)
        if self.has_elastic:
            tau = self.swarm.ufl_field(self.field_names["tau"])
            if tau.ufl_shape != (self.gdim, self.gdim):
                raise ValueError(
                    f"particle field {self.field_names['tau']!r} has shape {tau.ufl_shape}; "
                    f"expected ({self.gdim}, {self.gdim})"
                )
            out.append(-ufl.inner(tau, self._D(v)) * dxp)
        return out

    def _apply_bcs(self, bcs) -> list:
        covered = []
        for bc in bcs:
            if isinstance(bc, BoundaryCondition):
                covered += bc.apply(self.constraint, self.V, block=0)
            elif isinstance(bc, Periodic):
                periodic_constraint(self.constraint, axis=bc.axis, bounds=bc.bounds, tol=bc.tol)
                covered.append(("periodic", bc.axis))
            else:
                raise ValueError(
                    f"bcs: {bc!r} is not a boundary condition from mpic_fenicsx.solvers.bcs"
                )
        return covered

    def assemble(self):
        """Assemble A (and the preconditioner) and b with the current particle fields.

        Collective. A negative or non-finite viscosity on any rank raises ``ValueError``
        on every rank (0 is allowed: a fully softened, cohesionless particle carries no
        viscous stress).

        Returns:
            The reduced (A_r, b_r).
        """
        with agreed(self.comm, "StokesSolver.assemble"):
            eta = self.swarm.fields[self.field_names["eta"]]
            flat = eta.reshape(len(eta), -1)
            bad = ~(np.isfinite(flat) & (flat >= 0)).all(axis=1)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(
                    f"viscosity field {self.field_names['eta']!r} must be finite and >= 0 at "
                    f"every particle: {int(bad.sum())} particle(s) are not, e.g. "
                    f"{flat[i].tolist()} at x = {self.swarm.x[i].tolist()}"
                )
        A = self.A
        A.zeroEntries()
        dolfinx.fem.petsc.assemble_matrix(A, self.a)
        A.assemble()
        with self.b.localForm() as bl:
            bl.set(0.0)
        dolfinx.fem.petsc.assemble_vector(self.b, self.L)
        self.b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        c = self.constraint
        self._Ar = c.reduce_matrix(A)
        self._br = c.reduce_vector(A, self.b, out=getattr(self, "_br", None))
        if self.Apre is not None:
            if self.eta_cell is not None:
                self._update_eta_cell()
            Pm = self.Apre
            Pm.zeroEntries()
            dolfinx.fem.petsc.assemble_matrix(Pm, self.a_pre)
            Pm.assemble()
            if self._Pr is None:
                self._Pr = Pm.PtAP(c.P)
            else:
                Pm.PtAP(c.P, result=self._Pr)
        if self._wbfbt is not None:
            self._wbfbt.update(c.reduced_is(0), c.reduced_is(1))
        if self._al is not None:
            self._al.update(self._Ar)
        return self._Ar, self._br

    def _update_eta_cell(self, f=None, eta=None) -> None:
        """eta_K = sum_p w_p eta_p / sum_p w_p over the particles of each owned cell.

        Written into ``f`` (default ``self.eta_cell``) from ``eta`` (default the
        viscosity field).
        """
        sw = self.swarm
        f = self.eta_cell if f is None else f
        ncell = f.function_space.dofmap.index_map.size_local
        eta = sw.fields[self.field_names["eta"]] if eta is None else np.asarray(eta).reshape(-1)
        w = sw.weights
        cells = sw.cells
        num = np.bincount(cells, weights=w * eta, minlength=ncell)[:ncell]
        den = np.bincount(cells, weights=w, minlength=ncell)[:ncell]
        with np.errstate(invalid="ignore", divide="ignore"):
            val = num / den
        bad = ~(np.isfinite(val) & (val > 0))
        if bad.any():  # an empty cell or zero weights: the binding reports it; keep the mass finite
            val[bad] = 1.0
        # through the dofmap: DOLFINx may number the DG0 dofs in another order than the cells
        f.x.array[f.function_space.dofmap.list[:ncell, 0]] = val
        f.x.scatter_forward()

    def _setup_ksp(self):
        c = self.constraint
        ksp = PETSc.KSP().create(self.comm)
        ksp.setOptionsPrefix(self.options_prefix)
        ksp.setOperators(self._Ar, self._Pr if self._Pr is not None else self._Ar)
        opts = PETSc.Options()
        for k, val in self.petsc_options.items():
            opts[self.options_prefix + k] = val
        if self.solver_type == "fieldsplit":
            # the augmented Lagrangian splits K_g inside a shell PC of the outer solve
            pc = ksp.getPC() if self._al is None else self._al.create_pc()
            self._fs_pc = pc
            pc.setType("fieldsplit")
            is_u, is_p = c.reduced_is(0), c.reduced_is(1)
            is_u.compose("nearnullspace", self._near_nullspace(is_u))
            pc.setFieldSplitIS(("u", is_u), ("p", is_p))
            self._is = (is_u, is_p)
            if self.velocity_null_modes:
                vn = [self._reduced_of(w, None) for w in self.velocity_null_modes]
                idx = is_u.getIndices() - vn[0].getOwnershipRange()[0]
                sub = []
                for v in vn:
                    s_ = PETSc.Vec().createMPI((len(idx), PETSc.DECIDE), comm=self.comm)
                    s_.array[:] = v.array[idx]
                    sub.append(s_)
                for i, vi in enumerate(sub):
                    for vj in sub[:i]:
                        vi.axpy(-vi.dot(vj), vj)
                    vi.normalize()
                is_u.compose("nullspace", PETSc.NullSpace().create(vectors=sub, comm=self.comm))
        ksp.setFromOptions()
        if self._wbfbt is not None:
            ksp.getPC().setFieldSplitSchurPreType(
                PETSc.PC.FieldSplitSchurPreType.USER, self._wbfbt.Sp
            )
        if self._al is not None:
            self._al.attach(ksp)
        if self._attach_ns:
            ns = self._nullspace()
            self._Ar.setNullSpace(ns)
            self._ns = ns
        ksp.setUp()  # creates the sub-solvers, which read their (prefixed) options now
        if self.solver_type == "fieldsplit":
            for sub in self._fs_pc.getFieldSplitSubKSP():
                self.inner_monitor.attach(sub)
        _clear_options(self.options_prefix, self.petsc_options)
        self.ksp = ksp
        self.x_r = c.create_reduced_vector()
        self.x_r.set(0.0)

    # -------------------------------------------------------------- solve
    def solve_linear(self):
        """One linear solve with the current particle fields; updates ``u``, ``p``.

        Collective.
        """
        t0 = time.perf_counter()
        Ar, br = self.assemble()
        return self._solve_assembled(Ar, br, t0)

    def _solve_assembled(self, Ar, br, t0: float) -> dict:
        """:meth:`solve_linear` on the system assembled last (``Ar``, ``br``). Collective."""
        ns_res = self._pressure_nullspace_residual() if self.pressure_nullspace else None
        first = self.ksp is None
        if first:
            self._setup_ksp()
        else:
            self.ksp.setOperators(Ar, self._Pr if self._Pr is not None else Ar)
            if self._al is not None:
                self._al.refresh()
        if self._attach_ns:
            Ar.setNullSpace(self._ns)
            self._ns.remove(br)
        self.inner_monitor.reset()
        self.ksp.solve(br, self.x_r)
        reason = self.ksp.getConvergedReason()
        info = {
            "ksp_iterations": int(self.ksp.getIterationNumber()),
            "reason": reason_name(reason),
            "residual_norm": float(self.ksp.getResidualNorm()),
            "time": time.perf_counter() - t0,
            "solver": self.solver_type,
            "num_dofs": int(self.constraint.layout.n_global),
            "num_reduced": int(self.constraint.num_reduced),
            "pressure_nullspace_residual": ns_res,
            "schur": self.schur if self.solver_type == "fieldsplit" else None,
        }
        if self.solver_type == "fieldsplit":
            info.update(self.inner_monitor.summary())
        self.last_info = info
        if reason < 0:
            inner = (
                f"; {info['capped_inner_solves']} inner solve(s) failed first "
                f"({', '.join(info['inner_failure_reasons'])})"
                if info.get("capped_inner_solves")
                else ""
            )
            raise RuntimeError(
                f"Stokes linear solve ({self.solver_type}) did not converge: {info['reason']} "
                f"after {info['ksp_iterations']} iterations "
                f"(residual {info['residual_norm']:.3e}){inner}"
            )
        if info.get("capped_inner_solves", 0) > 0:
            raise RuntimeError(
                f"Stokes linear solve (fieldsplit, schur={self.schur!r}): "
                f"{info['capped_inner_solves']} of {info['inner_solves']} inner solves did not "
                f"converge ({', '.join(info['inner_failure_reasons'])}; longest "
                f"{info['inner_max_iterations']} iterations); the outer result is not used. "
                "Raise fieldsplit_u_ksp_max_it or choose another schur= approximation"
            )
        true = self._relative_residual(Ar, br, self.x_r)
        info["true_residual"] = true
        if not (true <= self.true_residual_tol):
            raise RuntimeError(
                f"Stokes linear solve ({self.solver_type}) reported {info['reason']}, but the "
                f"true relative residual is {true:.3e} > "
                f"true_residual_tol={self.true_residual_tol:g} (an ill-conditioned system: "
                "extreme viscosity contrast?)"
            )
        self._expand()
        if first:  # what the KSP set-up dropped
            PETSc.garbage_cleanup(self.comm)
        return info

    def _relative_residual(self, Ar, br, x) -> float:
        """||b_r - A_r x|| / ||b_r||, without the null-space component."""
        r = br.duplicate()
        Ar.mult(x, r)
        r.aypx(-1.0, br)
        if self._attach_ns and hasattr(self, "_ns"):
            self._ns.remove(r)
        nb = br.norm()
        out = float(r.norm() / (nb if nb > 0 else 1.0))
        r.destroy()  # petsc4py does not free a parallel Vec when it is garbage collected
        return out

    def _expand(self):
        self.constraint.expand_to_functions(self.x_r, [self.u, self.p])
        self._remove_null_components()

    def residual(self) -> float:
        """Relative residual ||A_r(fields) x_r - b_r|| / ||b_r|| of the last solution.

        Collective. A_r and b_r are re-assembled with the current particle fields.
        """
        Ar, br = self.assemble()
        # the reduced solution as solved (before the null components were removed from
        # u, p: with pinned dofs or inexact null vectors the shifted state differs)
        x = self.x_r if self.x_r is not None else self._state_reduced()
        return self._relative_residual(Ar, br, x)

    def _state_reduced(self) -> PETSc.Vec:
        lay = self.constraint.layout
        full = lay.create_vector()
        nV = lay.block_offsets[1]
        full.array[:nV] = self.u.x.array[:nV]
        full.array[nV:] = self.p.x.array[: lay.n_owned - nV]
        return self.constraint.restrict(full)

    def solve(
        self,
        update_viscosity: Callable | None = None,
        rtol: float = 1e-6,
        max_it: int = 50,
        on_fail: str = "raise",
        acceleration: str = "none",
        anderson_depth: int = 2,
    ) -> dict:
        """Solve; with ``update_viscosity`` run Picard iterations.

        ``update_viscosity(u, p)`` refreshes the particle fields (e.g. ``eta_eff`` from
        the strain rate at the particles). After each linear solve the fields are
        updated and the residual of the current state is assembled with them; the
        iteration stops when it is below ``rtol``. With ``acceleration="anderson"`` the
        solution of each solve from the second on is mixed with the previous ones
        (:class:`~mpic_fenicsx.solvers.anderson.AndersonMixer` on the reduced state,
        velocity and pressure weighted by ``1/max^2`` of the first solution) before the
        fields are updated, so the residual tested is that of the mixed state; a
        residual that grows drops the history.

        Collective.

        Args:
            update_viscosity: ``update_viscosity(u, p)`` refreshing the particle fields, or
                None for one linear solve.
            rtol: Relative residual below which the Picard iterations stop.
            max_it: Most Picard iterations (>= 1).
            on_fail: ``"raise"`` (RuntimeError when Picard stops at ``max_it``) or
                ``"return"`` (the info says so: ``converged`` False, ``hit_cap`` True).
            acceleration: ``"none"`` (plain Picard) or ``"anderson"``.
            anderson_depth: Residual differences the Anderson mixer keeps (>= 1).

        Returns:
            ``last_info``, with ``picard_iterations``, ``residual_history``,
            ``converged`` and ``hit_cap`` added.

        Raises:
            RuntimeError: a linear solve diverged, or Picard did not converge.
        """
        if on_fail not in ("raise", "return"):
            raise ValueError(f"on_fail={on_fail!r}: expected 'raise' or 'return'")
        if acceleration not in ("none", "anderson"):
            raise ValueError(f"acceleration={acceleration!r}: expected 'none' or 'anderson'")
        mixer = None
        if acceleration == "anderson":
            mixer = AndersonMixer(self.comm, anderson_depth)  # checks the depth
        if update_viscosity is None:
            info = self.solve_linear()
            info.update(picard_iterations=1, residual_history=[], converged=True, hit_cap=False)
            return info
        if not callable(update_viscosity):
            raise ValueError(
                f"update_viscosity={update_viscosity!r} must be a callable (u, p) -> None"
            )
        if not (max_it >= 1):
            raise ValueError(f"max_it={max_it!r} must be >= 1")
        hist = []
        ksp_its = []
        x_prev = weights = None
        t0 = time.perf_counter()
        for k in range(1, max_it + 1):
            # the residual of the last iterate assembled the system with the current
            # fields: the next solve uses it instead of assembling the same matrix again
            info = (
                self.solve_linear()
                if k == 1
                else self._solve_assembled(self._Ar, self._br, time.perf_counter())
            )
            ksp_its.append(info["ksp_iterations"])
            if mixer is not None:
                x_prev, weights = self._anderson_mix(mixer, k, x_prev, weights)
            update_viscosity(self.u, self.p)
            res = self.residual()
            hist.append(res)
            if res < rtol:
                break
            if mixer is not None and len(hist) > 1 and hist[-1] > hist[-2]:
                mixer.reset()  # the mixed state did worse: a plain step next
        info = dict(self.last_info)
        info.update(
            picard_iterations=k,
            residual_history=hist,
            ksp_iterations_per_picard=ksp_its,
            time=time.perf_counter() - t0,
            converged=bool(hist[-1] < rtol),
            hit_cap=bool(hist[-1] >= rtol),
        )
        self.last_info = info
        if hist[-1] >= rtol and on_fail == "raise":
            raise RuntimeError(
                f"Picard iterations did not converge in max_it={max_it}: "
                f"residual {hist[-1]:.3e} >= rtol={rtol:g}"
            )
        return info

    def _anderson_mix(self, mixer, k: int, x_prev, weights):
        """Mix the solution in ``x_r`` with the earlier ones; expand it to u, p.

        The first solution is only recorded (its input is not a state of the
        iteration). Returns the new ``x_prev`` and the block weights. Collective.
        """
        sizes = self.constraint.reduced_block_sizes()
        g = self.x_r.array
        if k == 1:
            return g.copy(), None
        if weights is None:
            weights = max_norm_weights(self.comm, np.split(x_prev, [sizes[0]]))
        new = mixer.mix_flat(x_prev, g, sizes, weights)
        self.x_r.array[:] = new
        self._expand()
        return new, weights

    # ------------------------------------------------------------- Newton
    def solve_newton(
        self,
        viscosity: Callable | None = None,
        rtol: float = 1e-9,
        atol: float = 1e-12,
        max_it: int = 30,
        linear_solver: str | None = None,
        petsc_options: dict | None = None,
        stress: Callable | None = None,
        tangent: float = 1.0,
        **kwargs,
    ) -> dict:
        """Newton (Picard start, line search, optional SPD tangent) on the reduced system.

        Collective. See :func:`mpic_fenicsx.solvers.stokes_newton.solve_newton` for the
        arguments (``picard_it``, ``spd``, ``max_backtracks``, ``residual_reference``,
        ``on_fail``).
        """
        from mpic_fenicsx.solvers.stokes_newton import solve_newton

        return solve_newton(
            self,
            viscosity,
            rtol=rtol,
            atol=atol,
            max_it=max_it,
            linear_solver=linear_solver,
            petsc_options=petsc_options,
            stress=stress,
            tangent=tangent,
            **kwargs,
        )


def _merge_options(prefix: str, defaults: dict, user: dict | None) -> dict:
    """Defaults, then the options database under ``prefix`` (command line), then ``user``."""
    db = PETSc.Options()
    out = {}
    for k, v in defaults.items():
        if not db.hasName(prefix + k):
            out[k] = v
    out.update(user or {})
    return out


def _clear_options(prefix: str, opts: dict) -> None:
    """Remove the options this solver set (they must not leak into other solvers)."""
    db = PETSc.Options()
    for k in opts:
        db.delValue(prefix + k)


def _flatten(bcs) -> list:
    if isinstance(bcs, (BoundaryCondition, Periodic)):
        return [bcs]
    out = []
    for b in bcs:
        out += _flatten(b) if isinstance(b, (list, tuple)) else [b]
    return out
