"""Incompressible Stokes flow at infinite Prandtl number with particle quadrature.

Seed paper eqs. (11)-(12): ``-div(2 eta_eff D(u)) + grad p = rho g (+ div tau_e)``,
``div u = 0``. The material data are PARTICLE FIELDS read at the integration points
(the particles) through ``swarm.dx``:

* ``eta_eff`` (required) - effective viscosity;
* ``rho`` (optional) - density, buoyancy ``rho g``;
* ``tau_e`` (optional, gdim x gdim) - elastic history stress; the total deviatoric
  stress is ``tau = 2 eta_eff D(u) + tau_e``, so ``tau_e`` enters the right-hand side
  as ``-int tau_e : D(v)``.

Weak form: ``a(u, p; v, q) = int 2 eta D(u):D(v) - p div v - q div u dx_p``.

Matrix layout (choice): one monolithic PETSc AIJ matrix in DOLFINx's block layout of
``[V, Q]`` (``kind="mpi"``), because every boundary condition (Dirichlet, free slip,
periodicity) is a linear constraint u = P u_r + g reduced with ``MatPtAP``
(:mod:`~mpic_fenicsx.solvers.constraints`); the reduced system is monolithic and the
fields are split by index sets of the reduced dofs (PCFieldSplit with IS). The
preconditioner matrix is ``diag(A_uu, M_p[1/eta_K])``: the pressure mass matrix
weighted by the inverse of the cell-wise mean viscosity ``eta_K`` (the particle
weights' average of ``eta_eff`` in each cell, ``schur_weight="cell_mean"``). The Schur
complement is preconditioned by that block (``-pc_fieldsplit_schur_precondition
a11``); GMRES + GAMG on the velocity block with the rigid body modes as near-null space.

Why the cell mean: a particle-carried viscosity jump that cuts a cell locks the
continuous P2 velocity of the whole cell, so the cut cell behaves like the stiff
material. Weighting the mass by ``1/eta`` at the particles (``schur_weight=
"particle"``) treats it as mostly soft, and ``M_p[1/eta]^{-1} S`` has a dozen
eigenvalues of order 1/contrast: FGMRES needs 19, 45 and 135 iterations at contrasts
1, 1e2, 1e4 and does not converge at 1e6 even with exact sub-solves (inclusion of
``benchmarks/stokes.py``, 16 x 16 cells). With the cell mean: 25, 37, 51, 68 (and 230
at 1e8). A scaled BFBt approximation (``C = diag(A)``) was contrast-robust (61 to 84
iterations for 1 to 1e8) but grew with refinement (61, 93, 143 for 16, 32, 64 cells
per side: its outliers sit at the corner pressure dofs), so it is not offered.

Pressure null space: in a closed box (the normal velocity is constrained or
periodic on the whole boundary; no stress boundary condition) the constant pressure
is attached as null space and the pressure is returned with zero mean. The constant
is an exact null vector of the particle-quadrature operator only if the weights
integrate div v (degree k_u - 1) exactly: use ``swarm.set_weights("moment:1")`` or
higher for P2 velocity.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence

import numpy as np
import ufl
from mpi4py import MPI
from petsc4py import PETSc

import basix.ufl
import dolfinx
import dolfinx.fem
import dolfinx.fem.petsc

from mpic_fenicsx.quadrature.forms import form as _form
from mpic_fenicsx.solvers.bcs import BoundaryCondition, Periodic
from mpic_fenicsx.solvers.constraints import LinearConstraint, periodic_constraint

__all__ = ["ELEMENT_PAIRS", "StokesSolver", "reason_name"]

#: Named velocity/pressure element pairs: ((family, degree), (family, degree)).
ELEMENT_PAIRS = {
    "P2-P1": (("Lagrange", 2), ("Lagrange", 1)),  # Taylor-Hood (Q2-Q1 on quadrilaterals)
    "taylor-hood": (("Lagrange", 2), ("Lagrange", 1)),
    "P3-P2": (("Lagrange", 3), ("Lagrange", 2)),
    "P2-P0": (("Lagrange", 2), ("DG", 0)),
    "Q2-P1disc": (("Lagrange", 2), ("DPC", 1)),  # quadrilaterals / hexahedra only
}


def reason_name(reason: int, kind: str = "KSP") -> str:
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
        "fieldsplit_u_ksp_rtol": 1e-3,
        # at most 100 inner iterations, then the (inexact) result is used: FGMRES
        # tolerates it, and a velocity solve that GAMG cannot finish (contrast 1e6 on
        # 32 x 32 cells) no longer aborts the outer solve
        "fieldsplit_u_ksp_max_it": 100,
        "fieldsplit_u_ksp_converged_maxits": None,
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


class StokesSolver:
    """Stokes flow whose coefficients are particle fields of a swarm.

    Args:
        swarm: The swarm (integration points); must carry the field ``eta_eff``.
        bcs: Specs from :mod:`mpic_fenicsx.solvers.bcs` (a list, nested lists allowed).
        elements: A key of :data:`ELEMENT_PAIRS` (default Taylor-Hood ``"P2-P1"``) or
            ``((family, degree), (family, degree))``.
        gravity: Gravity vector g (length gdim) multiplying the particle density
            ``rho``; default ``(0, ..., -1)``. Ignored when the swarm has no ``rho``.
        body_force: Extra UFL vector f (integrated with the standard ``dx``).
        solver: ``"fieldsplit"`` (Schur complement, GAMG) or ``"direct"`` (MUMPS).
        petsc_options: Options overriding the defaults (without the prefix).
        options_prefix: PETSc options prefix of the KSP.
        pressure_nullspace: ``None`` (detect a closed box), ``True`` or ``False``.
        fields: Names of the particle fields, keys ``eta``, ``rho``, ``tau``.
        schur_weight: Viscosity of the Schur-complement preconditioner (fieldsplit
            only): ``"cell_mean"`` (weighted mean of the particles' viscosity in each
            cell) or ``"particle"`` (``1/eta`` at the particles).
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
        schur_weight: str = "cell_mean",
        true_residual_tol: float = 1e-6,
    ):
        if solver not in ("fieldsplit", "direct"):
            raise ValueError(f"solver={solver!r}: expected 'fieldsplit' or 'direct'")
        if schur_weight not in ("cell_mean", "particle"):
            raise ValueError(f"schur_weight={schur_weight!r}: expected 'cell_mean' or 'particle'")
        if not (np.isfinite(true_residual_tol) and true_residual_tol > 0):
            raise ValueError(f"true_residual_tol={true_residual_tol!r} must be a positive number")
        self.schur_weight = schur_weight
        self.true_residual_tol = float(true_residual_tol)
        names = {"eta": "eta_eff", "rho": "rho", "tau": "tau_e"}
        if fields:
            bad = set(fields) - set(names)
            if bad:
                raise ValueError(f"fields={fields!r}: unknown keys {sorted(bad)}; valid keys are {sorted(names)}")
            names.update(fields)
        if names["eta"] not in swarm.fields:
            raise ValueError(
                f"the swarm has no viscosity field {names['eta']!r} (fields: {sorted(swarm.fields)}); "
                f"add it with swarm.add_field({names['eta']!r}) and fill it (e.g. by the rheology)"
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
                raise ValueError(f"elements={elements!r}: expected one of {sorted(ELEMENT_PAIRS)} or a pair")
            (fu, ku), (fp, kp) = ELEMENT_PAIRS[elements]
        else:
            try:
                (fu, ku), (fp, kp) = elements
            except (TypeError, ValueError) as e:
                raise ValueError(f"elements={elements!r}: expected ((family, degree), (family, degree))") from e
        Ve = basix.ufl.element(fu, cell, ku, shape=(gdim,))
        Qe = basix.ufl.element(fp, cell, kp, discontinuous=fp in ("DG", "DPC"))
        self.V = dolfinx.fem.functionspace(msh, Ve)
        self.Q = dolfinx.fem.functionspace(msh, Qe)
        self.u = dolfinx.fem.Function(self.V, name="velocity")
        self.p = dolfinx.fem.Function(self.Q, name="pressure")

        # --------------------------------------------------------- forms
        dxp = swarm.dx
        u, v = ufl.TrialFunction(self.V), ufl.TestFunction(self.V)
        p, q = ufl.TrialFunction(self.Q), ufl.TestFunction(self.Q)
        eta = swarm.ufl_field(names["eta"])
        self.eta = eta
        D = lambda w: ufl.sym(ufl.grad(w))  # noqa: E731
        self._D = D
        a = [
            [2 * eta * ufl.inner(D(u), D(v)) * dxp, -p * ufl.div(v) * dxp],
            [-q * ufl.div(u) * dxp, None],
        ]
        if schur_weight == "cell_mean":
            self.eta_cell = dolfinx.fem.Function(dolfinx.fem.functionspace(msh, ("DG", 0)), name="eta_cell")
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
        self.a_pre = _form(pre) if solver == "fieldsplit" else None

        # ------------------------------------------------- constraints
        self.constraint = LinearConstraint([self.V, self.Q])
        self.bcs = _flatten(bcs)
        covered = self._apply_bcs(self.bcs)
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
            _default_fieldsplit_options() if solver == "fieldsplit" else _default_direct_options(),
            petsc_options,
        )
        self.ksp = None
        self.x_r = None
        self.last_info: dict = {}
        self._Ar = self._Pr = None
        self._Pre_r_src = None
        self._P_pre_reuse = None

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
                raise ValueError(f"bcs: {bc!r} is not a boundary condition from mpic_fenicsx.solvers.bcs")
        return covered

    def _closed(self, covered) -> bool:
        """Is the normal velocity constrained (or periodic) on every exterior facet?"""
        msh = self.mesh
        fdim = msh.topology.dim - 1
        msh.topology.create_connectivity(fdim, msh.topology.dim)
        ext = dolfinx.mesh.exterior_facet_indices(msh.topology)
        ok = np.zeros(msh.topology.index_map(fdim).size_local + msh.topology.index_map(fdim).num_ghosts, dtype=bool)
        from mpic_fenicsx.solvers.bcs import wall_facets

        for item in covered:
            if isinstance(item[0], str) and item[0] == "periodic":
                ax = item[1]
                for w in ("left", "right") if ax == 0 else (("bottom", "top") if self.gdim == 2 else ("front", "back")):
                    for f, _ in wall_facets(msh, w):
                        ok[f] = True
                continue
            facets, comps, ax = item
            if len(comps) == self.gdim or (ax is not None and ax in comps):
                ok[facets] = True
        nown = msh.topology.index_map(fdim).size_local
        ext = ext[ext < nown]
        closed = int(np.all(ok[ext])) if len(ext) else 1
        return bool(self.comm.allreduce(closed, op=MPI.MIN))

    def _nullspace(self):
        """Null space of the reduced operator: the rigid body modes admitted by the
        constraints (e.g. the x translation of a periodic free-slip box) and, in a
        closed box, the constant pressure (orthonormal reduced vectors)."""
        c = self.constraint
        vecs = []
        if self.pressure_nullspace:
            v = c.create_reduced_vector()
            v.set(0.0)
            isp = c.reduced_is(1)
            r0 = v.getOwnershipRange()[0]
            v.array[isp.getIndices() - r0] = 1.0
            v.normalize()
            vecs.append(v)
        for w in self.velocity_null_modes:
            vecs.append(self._reduced_of(w, None))
        for i, vi in enumerate(vecs):
            for vj in vecs[:i]:
                vi.axpy(-vi.dot(vj), vj)
            vi.normalize()
        return PETSc.NullSpace().create(vectors=vecs, comm=self.comm)

    def _reduced_of(self, w, pfun):
        lay = self.constraint.layout
        full = lay.create_vector()
        nV = lay.block_offsets[1]
        full.array[:nV] = w.x.array[:nV]
        if pfun is not None:
            full.array[nV:] = pfun.x.array[: lay.n_owned - nV]
        return self.constraint.restrict(full)

    def _find_velocity_null_modes(self) -> list:
        """Rigid body modes that satisfy the homogeneous constraints (P R m = m); they
        have D(m) = 0, so they are in the kernel of the velocity operator."""
        c = self.constraint
        lay = c.layout
        nV = lay.block_offsets[1]
        out = []
        for k, f in enumerate(_rigid_modes(self.gdim)):
            w = dolfinx.fem.Function(self.V)
            w.interpolate(f)
            full = lay.create_vector()
            full.array[:nV] = w.x.array[:nV]
            red = c.restrict(full)
            back = lay.create_vector()
            c.P.mult(red, back)
            back.axpy(-1.0, full)
            if back.norm() <= 1e-10 * max(full.norm(), 1.0):
                out.append(w)
        # L2-orthonormalise (used to remove the null components after a solve)
        ortho = []
        for w in out:
            for z in ortho:
                w.x.array[:] -= self._l2(w, z) * z.x.array
            nrm = np.sqrt(self._l2(w, w))
            if nrm > 1e-12:
                w.x.array[:] /= nrm
                ortho.append(w)
        return ortho

    def _pin_null_dofs(self) -> list[int]:
        """Prescribe 0 at one dof per null vector (global full indices)."""
        c = self.constraint
        lay = c.layout
        comm = self.comm
        r0 = lay.rank_offset
        nV = lay.block_offsets[1]
        slaves = c.slaves
        vecs = []
        if self.pressure_nullspace:
            a = np.zeros(lay.n_owned)
            a[nV:] = 1.0
            vecs.append(a)
        for w in self.velocity_null_modes:
            a = np.zeros(lay.n_owned)
            a[:nV] = w.x.array[:nV]
            vecs.append(a)
        is_sl = np.zeros(lay.n_owned, dtype=bool)
        own = slaves[(slaves >= r0) & (slaves < r0 + lay.n_owned)]
        is_sl[own - r0] = True
        coords = self._owned_dof_keys()
        pins: list[int] = []
        done: list[tuple[int, np.ndarray]] = []
        for a in vecs:
            a = a.copy()
            for gidx, b in done:  # make a vanish at earlier pins
                loc = gidx - r0
                val_a = comm.allreduce(a[loc] if 0 <= loc < lay.n_owned else 0.0)
                val_b = comm.allreduce(b[loc] if 0 <= loc < lay.n_owned else 0.0)
                a -= val_a / val_b * b
            cand = np.where(is_sl, 0.0, np.abs(a))
            val = comm.allreduce(float(cand.max()) if len(cand) else 0.0, op=MPI.MAX)
            if val <= 1e-12:
                continue
            gidx = self._first_by_coordinates(np.flatnonzero(cand >= val * (1.0 - 1e-8)), coords)
            pins.append(int(gidx))
            done.append((int(gidx), a))
            if 0 <= gidx - r0 < lay.n_owned:
                is_sl[gidx - r0] = True
        if pins:
            mine = [g for g in pins if r0 <= g < r0 + lay.n_owned]
            c.add_affine(mine, np.zeros(len(mine) + 1, dtype=np.int64), [], [], 0.0, priority=1)
        return pins

    def _owned_dof_keys(self) -> np.ndarray:
        """(n_owned, 4) sort keys of the owned dofs of the layout: the dof's point
        (x, y, z) and its block component (velocity component; ``gdim`` for pressure)."""
        lay = self.constraint.layout
        nV = lay.block_offsets[1]
        bs = self.V.dofmap.index_map_bs
        xv = self.V.tabulate_dof_coordinates()[: nV // bs]
        xq = self.Q.tabulate_dof_coordinates()[: lay.n_owned - nV]
        kv = np.column_stack([np.repeat(xv, bs, axis=0), np.tile(np.arange(bs), len(xv))])
        kq = np.column_stack([xq, np.full(len(xq), self.gdim)])
        return np.vstack([kv, kq]).astype(np.float64)

    def _first_by_coordinates(self, local: np.ndarray, keys: np.ndarray) -> int:
        """Global index of the candidate dof (``local``: owned indices on this rank)
        with the lexicographically smallest (x, y, z, component) over all ranks, so that
        the choice does not depend on the partition (collective)."""
        lay = self.constraint.layout
        best = None
        if len(local):
            k = keys[local]
            j = int(np.lexsort(k.T[::-1])[0])
            best = (tuple(float(v) for v in k[j]), lay.rank_offset + int(local[j]))
        found = [b for b in self.comm.allgather(best) if b is not None]
        return int(min(found)[1])

    def _l2(self, a, b) -> float:
        return float(self.comm.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(ufl.inner(a, b) * ufl.dx(domain=self.mesh)))))

    def _near_nullspace(self, is_u):
        """Rigid body modes on the free velocity dofs (orthonormalised)."""
        c = self.constraint
        gdim = self.gdim
        modes = []

        lay = c.layout
        idx = is_u.getIndices()
        full = lay.create_vector()
        red = c.create_reduced_vector()
        r0 = red.getOwnershipRange()[0]
        w = dolfinx.fem.Function(self.V)
        for f in _rigid_modes(gdim):
            w.interpolate(f)
            full.set(0.0)
            nV = lay.block_offsets[1]
            full.array[:nV] = w.x.array[:nV]
            c.restrict(full, red)
            vk = PETSc.Vec().createMPI((len(idx), PETSc.DECIDE), comm=self.comm)
            vk.array[:] = red.array[idx - r0]
            modes.append(vk)
        # Gram-Schmidt
        for i, vi in enumerate(modes):
            for vj in modes[:i]:
                vi.axpy(-vi.dot(vj), vj)
            nrm = vi.norm()
            if nrm > 0:
                vi.scale(1.0 / nrm)
        modes = [m for m in modes if m.norm() > 0.5]
        return PETSc.NullSpace().create(vectors=modes, comm=self.comm)

    # ----------------------------------------------------------- assembly
    def assemble(self):
        """Assemble A (and the preconditioner) and b with the current particle fields;
        reduce them. Returns (A_r, b_r)."""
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
        return self._Ar, self._br

    def _update_eta_cell(self, f=None, eta=None) -> None:
        """eta_K = sum_p w_p eta_p / sum_p w_p over the particles of each owned cell,
        into ``f`` (default ``self.eta_cell``) from ``eta`` (default the viscosity field)."""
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
        f.x.array[:ncell] = val
        f.x.scatter_forward()

    def _setup_ksp(self):
        c = self.constraint
        ksp = PETSc.KSP().create(self.comm)
        ksp.setOptionsPrefix(self.options_prefix)
        Pmat = self._Pr if self._Pr is not None else self._Ar
        ksp.setOperators(self._Ar, Pmat)
        opts = PETSc.Options()
        for k, val in self.petsc_options.items():
            opts[self.options_prefix + k] = val
        if self.solver_type == "fieldsplit":
            pc = ksp.getPC()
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
        if self._attach_ns:
            ns = self._nullspace()
            self._Ar.setNullSpace(ns)
            self._ns = ns
        ksp.setUp()  # creates the sub-solvers, which read their (prefixed) options now
        _clear_options(self.options_prefix, self.petsc_options)
        self.ksp = ksp
        self.x_r = c.create_reduced_vector()
        self.x_r.set(0.0)

    # -------------------------------------------------------------- solve
    def solve_linear(self):
        """One linear solve with the current particle fields; updates ``u``, ``p``."""
        t0 = time.perf_counter()
        Ar, br = self.assemble()
        ns_res = self._pressure_nullspace_residual() if self.pressure_nullspace else None
        if self.ksp is None:
            self._setup_ksp()
        else:
            self.ksp.setOperators(Ar, self._Pr if self._Pr is not None else Ar)
        if self._attach_ns:
            Ar.setNullSpace(self._ns)
            self._ns.remove(br)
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
        }
        self.last_info = info
        if reason < 0:
            raise RuntimeError(
                f"Stokes linear solve ({self.solver_type}) did not converge: {info['reason']} after "
                f"{info['ksp_iterations']} iterations (residual {info['residual_norm']:.3e})"
            )
        true = self._relative_residual(Ar, br, self.x_r)
        info["true_residual"] = true
        if not (true <= self.true_residual_tol):
            raise RuntimeError(
                f"Stokes linear solve ({self.solver_type}) reported {info['reason']}, but the true relative "
                f"residual is {true:.3e} > true_residual_tol={self.true_residual_tol:g} (an ill-conditioned "
                "system: extreme viscosity contrast?)"
            )
        self._expand()
        return info

    def _pressure_nullspace_residual(self) -> float:
        """How far the constant pressure is from a null vector of the particle operator:
        ``||P^T A 1_p|| / ||P^T A s_p||`` with ``s_p`` a pressure of alternating sign and
        the same norm (collective). It vanishes when the weights integrate ``div v``
        exactly; otherwise the pinned (direct) and projected (fieldsplit) solutions
        differ, and a RuntimeWarning says so once."""
        c = self.constraint
        lay = c.layout
        nV = lay.block_offsets[1]
        out = []
        for alt in (False, True):
            full = lay.create_vector()
            full.set(0.0)
            vals = np.ones(lay.n_owned - nV)
            if alt:
                vals[(lay.rank_offset + nV + np.arange(len(vals))) % 2 == 1] = -1.0
            full.array[nV:] = vals
            y = full.duplicate()
            self.A.mult(full, y)
            r = c.create_reduced_vector()
            c.P.multTranspose(y, r)
            out.append(r.norm())
        rel = float(out[0] / out[1]) if out[1] > 0 else 0.0
        if rel > 1e-8 and not getattr(self, "_warned_nullspace", False):
            self._warned_nullspace = True
            if self.comm.rank == 0:
                warnings.warn(
                    f"the constant pressure is not an exact null vector of the particle operator (relative "
                    f"residual {rel:.1e}): the weights do not integrate div v exactly (use moment:{self.V.element.basix_element.degree - 1} "
                    "or higher, and check weight_report for fallbacks); the direct (pinned) and fieldsplit "
                    "(projected) solutions then differ by about that much",
                    RuntimeWarning,
                    stacklevel=3,
                )
        return rel

    def _relative_residual(self, Ar, br, x) -> float:
        """||b_r - A_r x|| / ||b_r||, without the null-space component."""
        r = br.duplicate()
        Ar.mult(x, r)
        r.aypx(-1.0, br)
        if self._attach_ns and hasattr(self, "_ns"):
            self._ns.remove(r)
        nb = br.norm()
        return float(r.norm() / (nb if nb > 0 else 1.0))

    def _expand(self):
        self.constraint.expand_to_functions(self.x_r, [self.u, self.p])
        self._remove_null_components()

    def _remove_null_components(self):
        """Zero-mean pressure (closed box); no component along admitted rigid modes."""
        if self.pressure_nullspace:
            self._zero_mean_pressure()
        for w in self.velocity_null_modes:
            self.u.x.array[:] -= self._l2(self.u, w) * w.x.array

    def _zero_mean_pressure(self):
        msh = self.mesh
        if not hasattr(self, "_pmean_forms"):
            one = dolfinx.fem.Constant(msh, 1.0)
            self._pmean_forms = (
                dolfinx.fem.form(self.p * ufl.dx(domain=msh)),
                msh.comm.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(one * ufl.dx(domain=msh)))),
            )
        fp, vol = self._pmean_forms
        mean = msh.comm.allreduce(dolfinx.fem.assemble_scalar(fp)) / vol
        self.p.x.array[:] -= mean

    def residual(self) -> float:
        """Relative residual ||A_r(fields) x_r - b_r|| / ||b_r|| of the last solution with
        the current particle fields (re-assembled)."""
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
    ) -> dict:
        """Solve; with ``update_viscosity`` run Picard iterations.

        ``update_viscosity(u, p)`` refreshes the particle fields (e.g. ``eta_eff`` from
        the strain rate at the particles). After each linear solve the fields are
        updated and the residual of the current state is assembled with them; the
        iteration stops when it is below ``rtol``.

        Args:
            on_fail: ``"raise"`` (RuntimeError when Picard stops at ``max_it``) or
                ``"return"`` (the info says so: ``converged`` False, ``hit_cap`` True).

        Returns:
            ``last_info``, with ``picard_iterations``, ``residual_history``,
            ``converged`` and ``hit_cap`` added.

        Raises:
            RuntimeError: a linear solve diverged, or Picard did not converge.
        """
        if on_fail not in ("raise", "return"):
            raise ValueError(f"on_fail={on_fail!r}: expected 'raise' or 'return'")
        if update_viscosity is None:
            info = self.solve_linear()
            info.update(picard_iterations=1, residual_history=[], converged=True, hit_cap=False)
            return info
        if not callable(update_viscosity):
            raise ValueError(f"update_viscosity={update_viscosity!r} must be a callable (u, p) -> None")
        if not (max_it >= 1):
            raise ValueError(f"max_it={max_it!r} must be >= 1")
        hist = []
        ksp_its = []
        t0 = time.perf_counter()
        for k in range(1, max_it + 1):
            info = self.solve_linear()
            ksp_its.append(info["ksp_iterations"])
            update_viscosity(self.u, self.p)
            res = self.residual()
            hist.append(res)
            if res < rtol:
                break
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
                f"Picard iterations did not converge in max_it={max_it}: residual {hist[-1]:.3e} >= rtol={rtol:g}"
            )
        return info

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
        """Newton (Picard start, line search, optional SPD tangent) on the reduced system; see
        :func:`mpic_fenicsx.solvers.stokes_newton.solve_newton` for the arguments
        (``picard_it``, ``spd``, ``max_backtracks``, ``residual_reference``, ``on_fail``)."""
        from mpic_fenicsx.solvers.stokes_newton import solve_newton

        return solve_newton(self, viscosity, rtol=rtol, atol=atol, max_it=max_it, linear_solver=linear_solver,
                            petsc_options=petsc_options, stress=stress, tangent=tangent, **kwargs)


def _rigid_modes(gdim: int) -> list:
    """Rigid body velocity fields x -> (gdim, n): translations, then rotations."""

    def rbm(k):
        def f(x):
            out = np.zeros((gdim, x.shape[1]))
            if k < gdim:
                out[k] = 1.0
            elif gdim == 2:
                out[0], out[1] = -x[1], x[0]
            else:
                i, j = [(0, 1), (1, 2), (2, 0)][k - 3]
                out[i], out[j] = -x[j], x[i]
            return out

        return f

    return [rbm(k) for k in range(3 if gdim == 2 else 6)]


def _merge_options(prefix: str, defaults: dict, user: dict | None) -> dict:
    """Defaults, then what the options database already holds under ``prefix`` (the
    command line), then ``user``."""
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
