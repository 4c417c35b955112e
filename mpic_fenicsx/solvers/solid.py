r"""Quasi-static updated-Lagrangian Newton-Raphson for solids, integrated at particles.

The equations of section 3.1 of the seed text (eqs. 2-6).  The unknown of an
increment :math:`t_n\to t_{n+1}` is the displacement increment :math:`\Delta u` on the
grid, whose shape is the configuration at :math:`t_n` (moved mesh in ``"follow"``
mode, the original grid in ``"reset"`` mode).  With
:math:`f = I + \nabla_n\Delta u`, :math:`j=\det f`, :math:`\nabla_x(\cdot) = \nabla_n(\cdot) f^{-1}`
(gradients in the current configuration of the Newton iterate):

* internal force (eq. 3, right): :math:`F_{int}(v) = \int \sigma : \nabla_x v\; j\,dv_n`
  (:math:`B_L^T\tau` with :math:`\tau = J\sigma`), summed over the particles
  (``swarm.dx``) with the Cauchy stress :math:`\sigma` of each particle;
* external force (eq. 4): tractions :math:`\int t\cdot v\,ds` on the grid at
  :math:`t_n` and body forces :math:`\int b\cdot v\,dv` at the particles;
* residual (eq. 5) :math:`R = F_{int} - F_{ext}`;
* stiffness (eq. 2/3, left) :math:`K = K_L + K_{NL}`,
  :math:`K_L = \int \nabla^s_x v : (\mathsf c/J) : \nabla^s_x\delta u\; j\,dv_n` with
  the per-particle consistent spatial tangent :math:`\mathsf c` (a particle tensor
  field, :class:`mpic_fenicsx.materials.j2.J2Material`), and the initial-stress
  (geometric) stiffness :math:`K_{NL} = \int \nabla_x v : (\nabla_x\delta u\,\sigma)\; j\,dv_n`;
* Newton update (eq. 6) :math:`K\,dU = -R`, MUMPS LU by default.

All terms are UFL forms compiled by :func:`mpic_fenicsx.form`; the particle fields
``mpic_sigma`` (d, d) and ``mpic_ctan`` (d, d, d, d) are refreshed from the material
after every iterate (``swarm.evaluate(grad(du))`` gives :math:`f` at the particles).

Kinematics: each particle keeps ``F`` (3x3, total), updated on convergence by
:math:`F_{n+1} = f F_n`; in plane strain (gdim 2) :math:`f_{33}=1` and the material
state stays 3x3.  Mesh modes after a converged increment:

* ``"follow"`` - updated-Lagrangian FEM: mesh nodes move by :math:`\Delta u`
  (interpolated into the coordinate element), ``swarm.geometry_changed(follow=True)``;
* ``"reset"`` - PIC/MPM: particles move by :math:`\Delta u(x_p)`
  (``swarm.evaluate``), ``swarm.relocate()``; the grid keeps its shape.

Convergence: :math:`\lVert R_k\rVert \le` ``rtol`` :math:`\cdot\max(\lVert R_0\rVert,
\lVert F_{int}\rVert, \lVert F_{ext}\rVert)` and the energy norm
:math:`|dU_{k-1}\cdot R_{k-1}| \le` ``etol`` :math:`|dU_0\cdot R_0|`.  A failed increment
(iteration limit, non-finite residual, inverted particle) is halved, up to
``max_cutbacks`` times, then :class:`IncrementFailed` (a ``RuntimeError``) names the
increment, the residual and the time reached.

State is committed only after a successful (sub-)increment: every particle field
(``F``, ``be``, ``eps_p``, ``stress``, the form fields and any other), the particle
positions, cells, reference coordinates and ids, and the mesh geometry are captured
before each attempt and restored bit for bit if the Newton iterations *or* the commit
(moving the mesh or relocating the particles) fail; sub-increments that converged
before stay committed and :attr:`SolidSolver.t` is the time they reached.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from mpi4py import MPI
from petsc4py import PETSc

import basix.ufl
import numpy as np
import ufl

import dolfinx
import dolfinx.fem.petsc
from dolfinx import fem

from mpic_fenicsx.parallel import agree
from mpic_fenicsx.quadrature.forms import form as pform

__all__ = [
    "DisplacementBC",
    "IncrementDiverged",
    "IncrementFailed",
    "SolidSolver",
    "Traction",
    "affine_increment",
    "newton_rates",
]


# ------------------------------------------------------------ loading
@dataclass
class DisplacementBC:
    """Prescribed displacement increments on grid nodes.

    Args:
        marker: ``marker(x) -> bool array`` on node coordinates x (3, m) of the
            *initial* mesh (as for ``dolfinx.fem.locate_dofs_geometrical``).
        value: ``value(x, t0, t1) -> (gdim, m)`` displacement increment over
            [t0, t1] at the current node coordinates x (3, m); None = fixed.
        components: Constrained components (default: all).
        name: Key of the reaction force in ``solver.history``.
    """

    marker: Callable
    value: Callable | None = None
    components: Sequence[int] | None = None
    name: str | None = None


@dataclass
class Traction:
    """Surface traction ``t(t) . v ds`` (per unit current area of the grid at t_n).

    Args:
        value: ``value(t) -> gdim floats``; or gdim floats, scaled by the load time t.
        ds: A ``ufl.Measure("ds", ...)`` (with subdomain id) on the solver's mesh.
    """

    value: Callable | Sequence[float]
    ds: ufl.Measure

    def at(self, t: float) -> np.ndarray:
        if callable(self.value):
            return np.asarray(self.value(t), dtype=np.float64)
        return t * np.asarray(self.value, dtype=np.float64)


def affine_increment(F_of_t: Callable[[float], np.ndarray]) -> Callable:
    """BC value for a homogeneous deformation x = F(t) X: the increment at the
    current position x is (F(t1) F(t0)^{-1} - I) x (valid in both mesh modes)."""

    def value(x, t0, t1):
        F0 = np.asarray(F_of_t(t0), dtype=np.float64)
        F1 = np.asarray(F_of_t(t1), dtype=np.float64)
        d = F0.shape[0]
        A = F1 @ np.linalg.inv(F0) - np.eye(d)
        return A @ x[:d]

    return value


def newton_rates(residuals: Sequence[float], floor: float = 1e-13) -> list[float]:
    """Observed convergence orders log(r_{k+1}/r_k)/log(r_k/r_{k-1}), from residuals
    above ``floor * max(residuals)`` (round-off)."""
    r = np.asarray([x for x in residuals if x > floor * max(residuals)], dtype=np.float64)
    out = []
    for k in range(1, len(r) - 1):
        den = np.log(r[k] / r[k - 1])
        if den < 0:
            out.append(float(np.log(r[k + 1] / r[k]) / den))
    return out


def _read_only(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


# ---------------------------------------------------------- solver
@dataclass
class IncrementRecord:
    """What one (sub-)increment did."""

    index: int
    t0: float
    t1: float
    converged: bool
    iterations: int
    residuals: list = field(default_factory=list)
    energies: list = field(default_factory=list)
    reactions: dict = field(default_factory=dict)
    cutbacks: int = 0
    seconds: float = 0.0
    reason: str = ""

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


class IncrementDiverged(Exception):
    """Raised inside an increment (by :meth:`SolidSolver.increment` or the material
    update) to make :meth:`SolidSolver.step` halve the increment and retry."""


_Diverged = IncrementDiverged  # former private name


class IncrementFailed(RuntimeError):
    """:meth:`SolidSolver.step` gave up: a sub-increment failed after every cut-back.

    The sub-increments that converged before stay committed; the particle state and
    the mesh are those at :attr:`t_reached` (``== solver.t``).

    Attributes:
        index: The step (increment) number.
        t_start: Time at the start of the step.
        t_target: Time the step was asked to reach.
        t_reached: Time of the last committed state.
        committed: Records of the sub-increments of this step that were committed.
    """

    def __init__(self, message: str, index: int, t_start: float, t_target: float, t_reached: float,
                 committed: list[IncrementRecord]):
        super().__init__(message)
        self.index = index
        self.t_start = t_start
        self.t_target = t_target
        self.t_reached = t_reached
        self.committed = committed


@dataclass
class _SavedState:
    """Everything an increment may change: particles, all fields, mesh nodes, trial."""

    x: np.ndarray
    X: np.ndarray
    cells: np.ndarray
    ids: np.ndarray
    fields: dict
    defaults: dict
    next_id: int
    removed_total: int
    removed_pending: int | None
    mesh_x: np.ndarray
    trial: object


class SolidSolver:
    """Incremental-iterative updated-Lagrangian solver on a swarm (particles = integration points).

    Args:
        swarm: The particles; their fields ``F``, ``be``, ``eps_p``, ``stress``
            (Cauchy, 3x3) and ``material`` (int32 phase index) are created if absent.
        material: A constitutive model with ``update(f, be_n, eps_p_n, phase)`` and
            ``initial_state(n)`` (e.g. :class:`mpic_fenicsx.materials.j2.J2Material`).
        degree: Lagrange degree of the displacement.
        mode: ``"follow"`` (updated-Lagrangian FEM) or ``"reset"`` (PIC/MPM).
        bcs: :class:`DisplacementBC` list.
        tractions: :class:`Traction` list.
        body_force: ``b(t) -> gdim floats`` (force per current volume), or None.
        rtol, etol: Residual and energy tolerances (see module doc).
        atol: Absolute residual tolerance added to ``rtol * ref``.  Independently, a
            residual that stops decreasing (> half the previous one) below
            ``1e-6 * ref`` counts as converged (round-off floor).
        max_iterations: Newton iterations per increment before a cut-back.
        max_cutbacks: Halvings of an increment before RuntimeError.
        petsc_options: KSP/PC options (default: preonly + MUMPS LU).
        relocate_policy: Policy of ``swarm.relocate`` in reset mode.
    """

    FIELDS = ("F", "be", "eps_p", "stress", "material")

    def __init__(
        self,
        swarm,
        material,
        degree: int = 1,
        mode: str = "follow",
        bcs: Sequence[DisplacementBC] = (),
        tractions: Sequence[Traction] = (),
        body_force: Callable | None = None,
        rtol: float = 1e-10,
        etol: float = 1e-12,
        atol: float = 0.0,
        max_iterations: int = 20,
        max_cutbacks: int = 5,
        petsc_options: dict | None = None,
        relocate_policy: str = "remove",
    ):
        if mode not in ("follow", "reset"):
            raise ValueError(f"mode must be 'follow' or 'reset', got mode={mode!r}")
        self.swarm = swarm
        self.material = material
        self.mode = mode
        self.mesh = mesh = swarm.mesh
        self.gdim = d = mesh.geometry.dim
        if d not in (2, 3):
            raise ValueError(f"SolidSolver needs a 2D (plane strain) or 3D mesh, got gdim={d}")
        self.rtol, self.etol, self.atol = float(rtol), float(etol), float(atol)
        self.max_iterations, self.max_cutbacks = int(max_iterations), int(max_cutbacks)
        self.relocate_policy = relocate_policy
        self.history: list[IncrementRecord] = []
        self.t = 0.0
        self._count = 0

        n = swarm.num_local
        st = material.initial_state(n)
        if "F" not in swarm.fields:
            swarm.add_field("F", shape=(3, 3))
            swarm.fields["F"][:] = np.eye(3)
        if "be" not in swarm.fields:
            swarm.add_field("be", shape=(3, 3))
            swarm.fields["be"][:] = st["be"]
        if "eps_p" not in swarm.fields:
            swarm.add_field("eps_p", value=0.0)
        if "stress" not in swarm.fields:
            swarm.add_field("stress", shape=(3, 3))
        if "material" not in swarm.fields:
            swarm.add_field("material", dtype=np.int32, value=0)
        for name, shape in (("mpic_sigma", (d, d)), ("mpic_ctan", (d, d, d, d))):
            if name in swarm.fields:
                swarm.remove_field(name)
            swarm.add_field(name, shape=shape)

        # ----------------------------------------------------------- forms
        self.V = V = fem.functionspace(mesh, ("Lagrange", int(degree), (d,)))
        self.du = du = fem.Function(V, name="du")
        v, w = ufl.TestFunction(V), ufl.TrialFunction(V)
        f = ufl.Identity(d) + ufl.grad(du)
        finv = ufl.inv(f)
        j = ufl.det(f)

        def gx(z):
            return ufl.dot(ufl.grad(z), finv)

        sig = swarm.ufl_field("mpic_sigma")
        C = swarm.ufl_field("mpic_ctan")
        i, jj, k, l_ = ufl.indices(4)
        dxp = swarm.dx
        Cw = ufl.as_tensor(C[i, jj, k, l_] * ufl.sym(gx(w))[k, l_], (i, jj))
        self._a_L = ufl.inner(Cw, ufl.sym(gx(v))) * j * dxp
        self._a_NL = ufl.inner(ufl.dot(gx(w), sig), gx(v)) * j * dxp
        self._Fint = ufl.inner(sig, gx(v)) * j * dxp
        Fext = None
        self._tractions = []
        for tr in tractions:
            c = fem.Constant(mesh, np.zeros(d))
            self._tractions.append((tr, c))
            term = ufl.dot(c, v) * tr.ds
            Fext = term if Fext is None else Fext + term
        self._body = None
        if body_force is not None:
            c = fem.Constant(mesh, np.zeros(d))
            self._body = (body_force, c)
            term = ufl.dot(c, v) * dxp
            Fext = term if Fext is None else Fext + term
        self.a = pform(self._a_L + self._a_NL)
        self.L_int = pform(self._Fint)
        self.L_ext = None if Fext is None else pform(Fext)
        self.A = dolfinx.fem.petsc.create_matrix(self.a)
        self.b = dolfinx.fem.petsc.create_vector(V)
        self.b_ext = dolfinx.fem.petsc.create_vector(V)
        self.dU = dolfinx.fem.petsc.create_vector(V)
        self._b_lift = dolfinx.fem.petsc.create_vector(V)

        # ----------------------------------------------------------- BCs
        self._bcs = []  # (bc, comp, dofs_V, V_i, dofs_i)
        self.bcs0 = []  # homogeneous (Newton corrections)
        self.bcs_g = []  # increment values (predictor)
        for n_bc, bc in enumerate(bcs):
            comps = range(d) if bc.components is None else bc.components
            name = bc.name or f"bc{n_bc}"
            for c_ in comps:
                Vi, _ = V.sub(int(c_)).collapse()
                dofs = fem.locate_dofs_geometrical((V.sub(int(c_)), Vi), bc.marker)
                z = fem.Function(Vi)
                g = fem.Function(Vi)
                self.bcs0.append(fem.dirichletbc(z, dofs, V.sub(int(c_))))
                self.bcs_g.append(fem.dirichletbc(g, dofs, V.sub(int(c_))))
                self._bcs.append((bc, int(c_), dofs[0], Vi, dofs[1], name, g))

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
        cell = mesh.basix_cell()
        el = basix.ufl.element("Lagrange", cell, cmap.degree, lagrange_variant=cmap.variant, shape=(d,))
        self._Vx = fem.functionspace(mesh, el)
        self._ux = fem.Function(self._Vx)
        self._trial = None

    # ---------------------------------------------------------- helpers
    def _f_at_particles(self) -> np.ndarray:
        g = self.swarm.evaluate(ufl.grad(self.du))
        n = g.shape[0]
        f = np.tile(np.eye(3), (n, 1, 1))
        f[:, : self.gdim, : self.gdim] += g
        return f

    def _update_material(self) -> None:
        """Material update at the current iterate; writes the particle stress/tangent fields."""
        sw = self.swarm
        d = self.gdim
        ok = 1
        err: BaseException | None = None
        try:
            f = self._f_at_particles()
            # The committed history is read-only to the material: a model that wrote into
            # it would change the state of a step that may still fail.
            res = self.material.update(f, _read_only(sw.fields["be"]), _read_only(sw.fields["eps_p"]),
                                       _read_only(sw.fields["material"]))
            Fn1 = f @ sw.fields["F"]
            J = np.linalg.det(Fn1)
            if np.any(J <= 0) or not np.all(np.isfinite(res.tau)):
                ok = 0
        except (IncrementDiverged, FloatingPointError, RuntimeError, np.linalg.LinAlgError):
            ok = 0
        except Exception as e:  # noqa: BLE001 - raised on every rank by agree
            err = e
        # A material that raises anything else on one rank raises on every rank.
        agree(self.mesh.comm, err, "material update")
        if self.mesh.comm.allreduce(ok, op=MPI.MIN) == 0:
            raise _Diverged("material update failed (inverted or non-finite particle state)")
        sigma = res.tau / J[:, None, None]
        sw.fields["mpic_sigma"][:] = sigma[:, :d, :d]
        sw.fields["mpic_ctan"][:] = (res.tangent / J[:, None, None, None, None])[:, :d, :d, :d, :d]
        self._trial = (res, Fn1, sigma)

    # ---------------------------------------------------------- public hooks
    def update_material(self) -> None:
        """Material update at the current iterate ``du``: refreshes the particle stress
        and tangent fields of the forms and the trial state (:attr:`trial_state`).

        Raises:
            IncrementDiverged: inverted or non-finite particle state (on any rank).
        """
        self._update_material()

    def assemble_residual(self) -> tuple[float, float, dict]:
        """Assemble the residual F_int - F_ext into :attr:`b` (zero on the Dirichlet dofs
        of ``bcs``); returns (||F_int||, ||F_ext||, reactions by BC name)."""
        return self._assemble_residual()

    @property
    def trial_state(self):
        """(material result, F_{n+1} (n, 3, 3), Cauchy stress (n, 3, 3)) of the last
        :meth:`update_material`, or None before the first one."""
        return self._trial

    def increment(self, t0: float, t1: float, rec: IncrementRecord) -> None:
        """Newton iterations of one (sub-)increment t0 -> t1, filling ``rec``; the override
        point for solvers with other constraints.  Raise :class:`IncrementDiverged` to make
        :meth:`step` cut back."""
        self._increment(t0, t1, rec)

    def commit_increment(self) -> None:
        """Accept the converged iterate: particle state from :attr:`trial_state`, then move
        the mesh (``"follow"``) or the particles (``"reset"``); the override point for
        state that must be committed before particles move."""
        self._commit()

    def _set_loads(self, t: float) -> None:
        for tr, c in self._tractions:
            c.value[:] = tr.at(t)
        if self._body is not None:
            self._body[1].value[:] = np.asarray(self._body[0](t), dtype=np.float64)

    def _assemble_residual(self) -> tuple[float, float, dict]:
        b = self.b
        with b.localForm() as loc:
            loc.set(0.0)
        dolfinx.fem.petsc.assemble_vector(b, self.L_int)
        b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        fint = b.norm()
        fext = 0.0
        if self.L_ext is not None:
            be = self.b_ext
            with be.localForm() as loc:
                loc.set(0.0)
            dolfinx.fem.petsc.assemble_vector(be, self.L_ext)
            be.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
            fext = be.norm()
            b.axpy(-1.0, be)
        reactions = self._reactions(b)
        dolfinx.fem.petsc.set_bc(b, self.bcs0)
        return fint, fext, reactions

    def _reactions(self, b) -> dict:
        nown = self.V.dofmap.index_map.size_local * self.V.dofmap.index_map_bs
        arr = b.array_r
        out: dict = {}
        for _, comp, dofs, _, _, name, _ in self._bcs:
            own = dofs[dofs < nown]
            r = out.setdefault(name, np.zeros(self.gdim))
            r[comp] += float(arr[own].sum()) if len(own) else 0.0
        for name in out:
            out[name] = self.mesh.comm.allreduce(out[name], op=MPI.SUM).tolist()
        return out

    def _set_bc_values(self, t0: float, t1: float) -> bool:
        """Fill the predictor BC functions with the increments over [t0, t1];
        True if any is nonzero (on any rank)."""
        nonzero = 0
        for bc, comp, dofs, Vi, dofs_i, _, g in self._bcs:
            g.x.array[:] = 0.0
            if bc.value is not None and len(dofs):
                x = Vi.tabulate_dof_coordinates()[dofs_i].T
                vals = np.asarray(bc.value(x, t0, t1), dtype=np.float64)[comp]
                g.x.array[dofs_i] = vals
                nonzero = max(nonzero, int(np.any(vals != 0.0)))
        return bool(self.mesh.comm.allreduce(nonzero, op=MPI.MAX))

    # ---------------------------------------------------------- increment
    def _increment(self, t0: float, t1: float, rec: IncrementRecord) -> None:
        """Newton iterations of one increment.  Iteration 0 is the predictor from
        du = 0 with the prescribed increments imposed on the correction (lifting),
        so that the boundary values enter smoothly; later corrections are homogeneous."""
        du = self.du
        du.x.array[:] = 0.0
        prescribed = self._set_bc_values(t0, t1)
        self._set_loads(t1)
        r0 = e0 = None
        e_prev = None
        for it in range(self.max_iterations + 1):
            self._update_material()
            fint, fext, reactions = self._assemble_residual()
            rnorm = self.b.norm()
            rec.residuals.append(rnorm)
            rec.reactions = reactions
            rec.iterations = it
            if not np.isfinite(rnorm):
                raise _Diverged("non-finite residual")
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
                raise _Diverged(f"no convergence in {self.max_iterations} iterations")
            A = self.A
            A.zeroEntries()
            dolfinx.fem.petsc.assemble_matrix(A, self.a, bcs=self.bcs0)
            A.assemble()
            self.b.scale(-1.0)
            if it == 0 and prescribed:
                bl = self._b_lift
                with bl.localForm() as loc:
                    loc.set(0.0)
                dolfinx.fem.petsc.apply_lifting(bl, [self.a], bcs=[self.bcs_g])
                bl.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
                self.b.axpy(1.0, bl)
                dolfinx.fem.petsc.set_bc(self.b, self.bcs_g)
            self.ksp.solve(self.b, self.dU)
            if self.ksp.getConvergedReason() < 0:
                raise _Diverged(f"linear solver failed (reason {self.ksp.getConvergedReason()})")
            e_prev = abs(self.dU.dot(self.b))
            rec.energies.append(e_prev)
            if e0 is None:
                e0 = e_prev if e_prev > 0 else 1.0
            du.x.petsc_vec.axpy(1.0, self.dU)
            du.x.scatter_forward()

    def _commit(self) -> None:
        sw = self.swarm
        res, Fn1, sigma = self._trial
        sw.fields["F"][:] = Fn1
        sw.fields["be"][:] = res.be
        sw.fields["eps_p"][:] = res.eps_p
        sw.fields["stress"][:] = sigma
        if self.mode == "follow":
            self._ux.interpolate(self.du)
            self._ux.x.scatter_forward()
            d = self.gdim
            gx = self.mesh.geometry.dofmaps[0]
            dl = self._Vx.dofmap.list
            vals = self._ux.x.array.reshape(-1, d)
            x = self.mesh.geometry.x
            x0 = x[gx.ravel(), :d].copy()
            x[gx.ravel(), :d] = x0 + vals[dl.ravel()]
            sw.geometry_changed(follow=True)
        else:
            dxp = sw.evaluate(self.du)
            sw.x = sw.x + dxp
            sw.relocate(policy=self.relocate_policy)
        self.du.x.array[:] = 0.0

    # ---------------------------------------------------------- transactions
    def _save_state(self) -> _SavedState:
        """Copy of everything an increment or its commit may change (local)."""
        sw = self.swarm
        return _SavedState(
            x=sw.x.copy(), X=sw.X.copy(), cells=sw.cells.copy(), ids=sw.ids.copy(),
            fields={k: v.copy() for k, v in sw.fields.items()},
            defaults={k: np.array(v, copy=True) for k, v in sw._defaults.items()},
            next_id=int(sw._next_id), removed_total=int(sw.removed_total),
            removed_pending=getattr(sw, "_removed_pending", None),
            mesh_x=self.mesh.geometry.x.copy(), trial=self._trial,
        )

    def _restore_state(self, st: _SavedState) -> None:
        """Put back a :meth:`_save_state` copy bit for bit (local; every rank calls it
        after the same failure). Arrays are written in place where the particle set is
        unchanged, so bound forms see the values without a rebuild."""
        sw = self.swarm
        self.du.x.array[:] = 0.0
        self._trial = st.trial
        xg = self.mesh.geometry.x
        mesh_moved = not np.array_equal(xg, st.mesh_x)
        if mesh_moved:
            xg[:] = st.mesh_x
            sw.locator.geometry_changed()
        same_set = (
            sw.num_local == len(st.ids) and np.array_equal(sw.ids, st.ids) and np.array_equal(sw.cells, st.cells)
            and list(sw.fields) == list(st.fields)
            and all(sw.fields[k].shape == v.shape and sw.fields[k].dtype == v.dtype for k, v in st.fields.items())
        )
        sw._next_id = st.next_id
        sw.removed_total = st.removed_total
        if st.removed_pending is not None:
            sw._removed_pending = st.removed_pending
        if same_set:
            moved = mesh_moved or not (np.array_equal(sw.x, st.x) and np.array_equal(sw.X, st.X))
            sw.x = st.x
            sw.X[:] = st.X
            for k, v in st.fields.items():
                sw.fields[k][:] = v
            if moved:
                sw._changed()
        else:
            sw._defaults = dict(st.defaults)
            sw._set_state(st.x, st.cells, st.X, st.ids, {k: v.copy() for k, v in st.fields.items()})

    def step(self, t1: float) -> list[IncrementRecord]:
        """Advance from ``self.t`` to ``t1`` (one increment, halved on failure).

        Collective. Each sub-increment is committed (particle state, then the mesh or
        the particles move) only when its Newton iterations converged; a sub-increment
        that fails, in the iterations or in the commit, leaves the particles, their
        fields and the mesh bit for bit as they were before it.

        Returns:
            The records of the committed sub-increments.

        Raises:
            IncrementFailed: a sub-increment failed after ``max_cutbacks`` halvings; the
                message and the exception's attributes say the time reached, up to
                which the sub-increments before stay committed (``self.t``).
            Exception: any other error of an increment or a commit (e.g. agreed material
                errors), after the state of the failed sub-increment was restored; a
                note gives the time reached.
        """
        t_start, t_end = self.t, float(t1)
        index = self._count
        self._count += 1
        dt = t_end - t_start
        cuts = 0
        done: list[IncrementRecord] = []
        while self.t < t_end - 1e-14 * max(1.0, abs(t_end)):
            t0 = self.t
            te = min(t0 + dt, t_end)
            rec = IncrementRecord(index=index, t0=t0, t1=te, converged=False, iterations=0, cutbacks=cuts)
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
                cuts += 1
                if cuts > self.max_cutbacks:
                    last = rec.residuals[-1] if rec.residuals else float("nan")
                    raise IncrementFailed(
                        f"increment {index} (t = {t_start:g} -> {t_end:g}) did not converge after "
                        f"{self.max_cutbacks} cut-backs: sub-increment {t0:g} -> {te:g} failed "
                        f"({e}); last residual norm {last:.6e}; reached t = {self.t:g} with {len(done)} "
                        f"sub-increment(s) committed, the particles and the mesh are those at t = {self.t:g}",
                        index, t_start, t_end, self.t, list(done),
                    ) from None
                dt *= 0.5
                continue
            except BaseException as e:
                self._restore_state(saved)
                rec.seconds = time.perf_counter() - tic
                rec.reason = f"{type(e).__name__}: {e}"
                self.history.append(rec)
                e.add_note(
                    f"SolidSolver.step: increment {index} (t = {t_start:g} -> {t_end:g}) stopped in sub-increment "
                    f"{t0:g} -> {te:g}; reached t = {self.t:g}, whose state is kept"
                )
                raise
            rec.converged = True
            rec.seconds = time.perf_counter() - tic
            self.history.append(rec)
            done.append(rec)
            self.t = te
        return done

    def solve(self, times: Sequence[float]) -> list[IncrementRecord]:
        """Run increments to each time in ``times`` (increasing, after ``self.t``)."""
        out = []
        for t in times:
            if t <= self.t:
                continue
            out.extend(self.step(t))
        return out

    # ---------------------------------------------------------- output
    @property
    def converged_history(self) -> list[IncrementRecord]:
        return [r for r in self.history if r.converged]

    def von_mises(self) -> np.ndarray:
        """Von Mises equivalent Cauchy stress of every local particle."""
        s = self.swarm.fields["stress"]
        dev = s - np.trace(s, axis1=1, axis2=2)[:, None, None] * np.eye(3) / 3.0
        return np.sqrt(1.5 * np.einsum("pij,pij->p", dev, dev))
