r"""Representative volume elements (RVE) on micro particles: BCs from F_macro, P_macro, tangent.

Section 4 of the seed text (Asgari & Moresi 2012, eqs. 24-46).  A square unit cell
:math:`[0, L]^2` (plane strain) is discretised by a background mesh whose *particles*
carry the phases (int32 field ``"material"``); the phase layout is a function of the
particle position only, so refining the background mesh leaves it untouched and one
cell may hold several phases.  The micro problem is the quasi-static
updated-Lagrangian solver of :mod:`mpic_fenicsx.solvers.solid` (on ``MPI.COMM_SELF``),
driven by the macroscopic deformation gradient :math:`F_M`.

Boundary conditions (both through :class:`~mpic_fenicsx.solvers.constraints.LinearConstraint`,
``u = P u_r``):

* ``"linear"`` - prescribed displacement (eq. 29) :math:`u = (F_M - I)X` on every
  boundary node.  P is the identity; the prescribed set *b* is all boundary dofs.
* ``"periodic"`` - eqs. 42-45: :math:`u_{right} = u_{left} + u_{C2} - u_{C1}`,
  :math:`u_{top} = u_{bottom} + u_{C4} - u_{C1}` (corner C3 by chain resolution),
  corners :math:`C1=(0,0)` (fixed), :math:`C2=(L,0)`, :math:`C4=(0,L)` prescribed by
  eq. 44.  The links are the rows of P; the prescribed set *b* is the six corner dofs.

The reduced stiffness :math:`K_r = P^T K P` and forces :math:`f_r = P^T f_{int}` are
partitioned into prescribed (b) and free (d) reduced dofs (eq. 46).  Newton solves
:math:`K_{r,dd}\,\delta u_d = -f_{r,d}` with the b values imposed exactly.

Homogenization, at the converged state:

* stress (eqs. 30/31/34): :math:`P_M = \frac1{V_0}\sum_{i\in b} f_{r,i}\otimes X_i`
  (reference positions :math:`X_i`; for periodic BCs the corners, whose reduced
  forces include the forces lumped from their slaves);
* tangent (eqs. 36/40): :math:`\mathbb A_{iJkL} = \frac1{V_0}\sum_{a,b} X_{aJ}\,
  \tilde K_{ab,ik}\,X_{bL}` with the Schur complement
  :math:`\tilde K = K_{bb} - K_{bd}K_{dd}^{-1}K_{db}`.  The contraction with the
  reference positions is applied before the solve: the :math:`d^2` columns
  :math:`U^{(kL)}_b = e_k X_{bL}` give :math:`\tilde K U = K_{bb}U - K_{bd}
  K_{dd}^{-1}(K_{db}U)`, one LU factorization of :math:`K_{dd}` (MUMPS) and one
  multi-right-hand-side solve (``KSP.matSolve``), never an explicit inverse.

:math:`P_{M,33}` (plane strain) is the volume average of the particle stresses; the
in-plane volume average is reported beside the boundary formula as a check.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from mpi4py import MPI
from petsc4py import PETSc

import numpy as np

import dolfinx
import dolfinx.fem.petsc
from dolfinx import mesh as dmesh

from mpic_fenicsx.solvers.constraints import LinearConstraint
from mpic_fenicsx.solvers.solid import IncrementRecord, SolidSolver, _Diverged
from mpic_fenicsx.swarm import Swarm

__all__ = [
    "DP_FRACTIONS",
    "TRIP_FRACTIONS",
    "RVE",
    "RVEResult",
    "check_deformation_gradient",
    "dp_unit_cell",
    "embed",
    "phase_fractions",
    "phase_from_image",
    "trip_unit_cell",
    "first_pk_tangent_to_spatial",
]

#: Fig. 8a: ferrite, martensite
DP_FRACTIONS = (0.7676, 0.2324)
#: Fig. 8b: ferrite, austenite, martensite
TRIP_FRACTIONS = (0.7712, 0.1475, 0.0813)


# ------------------------------------------------------------ phase layouts
def dp_unit_cell(L: float = 1.0) -> Callable[[np.ndarray], np.ndarray]:
    """Simplified DP unit cell (Fig. 8a): a centred square martensite inclusion (phase 1,
    area fraction 23.24 %) in ferrite (phase 0).  Returns ``phase(X) -> int32``."""
    a = np.sqrt(DP_FRACTIONS[1]) * L
    lo, hi = 0.5 * (L - a), 0.5 * (L + a)

    def phase(X):
        X = np.asarray(X)
        inside = (X[:, 0] >= lo) & (X[:, 0] < hi) & (X[:, 1] >= lo) & (X[:, 1] < hi)
        return inside.astype(np.int32)

    phase.boxes = [(1, lo, lo, hi, hi)]
    return phase


def trip_unit_cell(L: float = 1.0) -> Callable[[np.ndarray], np.ndarray]:
    """Simplified TRIP unit cell (Fig. 8b): ferrite matrix (0), a square austenite
    inclusion (1, 14.75 %) centred at (0.3, 0.3)L and a square martensite inclusion
    (2, 8.13 %) centred at (0.7, 0.7)L."""
    boxes = []
    for ph, frac, c in ((1, TRIP_FRACTIONS[1], 0.3), (2, TRIP_FRACTIONS[2], 0.7)):
        a = np.sqrt(frac) * L
        boxes.append((ph, c * L - a / 2, c * L - a / 2, c * L + a / 2, c * L + a / 2))

    def phase(X):
        X = np.asarray(X)
        out = np.zeros(len(X), dtype=np.int32)
        for ph, x0, y0, x1, y1 in boxes:
            m = (X[:, 0] >= x0) & (X[:, 0] < x1) & (X[:, 1] >= y0) & (X[:, 1] < y1)
            out[m] = ph
        return out

    phase.boxes = boxes
    return phase


def phase_from_image(image: np.ndarray, L: float = 1.0) -> Callable[[np.ndarray], np.ndarray]:
    """Phase map from an integer image (rows from the top, y = L, to the bottom, y = 0),
    covering [0, L]^2; nearest-pixel lookup at the particle positions."""
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0 or not np.issubdtype(img.dtype, np.integer):
        raise ValueError(f"image must be a non-empty 2D integer array, got shape {img.shape}, dtype {img.dtype}")
    if img.min() < 0:
        raise ValueError(f"image holds a negative phase index {int(img.min())}")
    ny, nx = img.shape

    def phase(X):
        X = np.asarray(X)
        col = np.clip(np.floor(X[:, 0] / L * nx).astype(np.int64), 0, nx - 1)
        row = np.clip(np.floor((1.0 - X[:, 1] / L) * ny).astype(np.int64), 0, ny - 1)
        return img[row, col].astype(np.int32)

    return phase


def phase_fractions(swarm: Swarm, nphases: int) -> np.ndarray:
    """Weighted (volume) fractions of the phases of a swarm's particles (all ranks)."""
    w = swarm.weights
    ph = swarm.fields["material"]
    loc = np.array([w[ph == k].sum() for k in range(nphases)])
    tot = swarm.comm.allreduce(loc)
    return tot / tot.sum()


# ------------------------------------------------------------ kinematics
def embed(F) -> np.ndarray:
    """A 2x2 or 3x3 deformation gradient as 3x3 (plane strain: F33 = 1)."""
    F = np.asarray(F, dtype=np.float64)
    if F.shape == (2, 2):
        G = np.eye(3)
        G[:2, :2] = F
        return G
    if F.shape != (3, 3):
        raise ValueError(f"F_macro must be 2x2 or 3x3, got shape {F.shape}")
    return F.copy()


def check_deformation_gradient(F, name: str = "F_macro") -> np.ndarray:
    """Validate a macroscopic deformation gradient (finite, det F > 0); returns it 3x3."""
    F3 = embed(F)
    if not np.all(np.isfinite(F3)):
        raise ValueError(f"{name} has non-finite entries: {name}={F3.tolist()}")
    det = float(np.linalg.det(F3))
    if not det > 1e-12:
        raise ValueError(
            f"{name} must have a positive determinant (got det {name} = {det:.6g}, "
            f"{name}={F3.tolist()}): singular or inverting deformation"
        )
    return F3


def first_pk_tangent_to_spatial(A: np.ndarray, P: np.ndarray, F: np.ndarray) -> np.ndarray:
    r"""The spatial tangent c the solid solver expects from dA = dP/dF (in-plane, d x d).

    With :math:`\tau = P F^T` and :math:`a_{ijkm} = F_{jJ}A_{iJkL}F_{mL}`,
    :math:`c_{ijkm} = a_{ijkm} - \delta_{ik}\tau_{jm}` (the stiffness
    :math:`\nabla^s v : c : \nabla^s\delta u + \nabla v : (\nabla\delta u\,\tau)` of
    :mod:`mpic_fenicsx.solvers.solid`, per reference volume), minor-symmetrised."""
    d = A.shape[0]
    Fd = F[:d, :d]
    tau = (P @ F.T)[:d, :d]
    a = np.einsum("jJ,iJkL,mL->ijkm", Fd, A, Fd)
    c = a - np.einsum("ik,jm->ijkm", np.eye(d), tau)
    c = 0.5 * (c + c.transpose(1, 0, 2, 3))
    c = 0.5 * (c + c.transpose(0, 1, 3, 2))
    return c


# ------------------------------------------------------------ result
@dataclass
class RVEResult:
    """Homogenized response of one RVE solve.

    Attributes:
        F: macroscopic deformation gradient (3, 3).
        P: first Piola-Kirchhoff stress (3, 3): in-plane from the boundary forces
            (eqs. 30/31/34), P33 from the particle volume average.
        P_volume: the volume average of the particle first PK stresses (3, 3).
        A: first elasticity tangent dP/dF (d, d, d, d) (eq. 40), or None.
        iterations: Newton iterations of the last (sub-)increment.
        increments: converged (sub-)increments.
        yielded: whether any micro particle flowed plastically in the last increment.
        eps_p_max: largest micro effective plastic strain.
        seconds: wall time of the solve; ``tangent_seconds`` of the tangent part.
    """

    F: np.ndarray
    P: np.ndarray
    P_volume: np.ndarray
    A: np.ndarray | None
    iterations: int
    increments: int
    yielded: bool
    eps_p_max: float
    seconds: float = 0.0
    tangent_seconds: float = 0.0
    residuals: list = field(default_factory=list)

    @property
    def tau(self) -> np.ndarray:
        """Kirchhoff stress P F^T (3, 3)."""
        return self.P @ self.F.T

    @property
    def cauchy(self) -> np.ndarray:
        return self.tau / np.linalg.det(self.F)


# ------------------------------------------------------------ micro solver
class _MicroSolver(SolidSolver):
    """SolidSolver whose increment imposes u = P u_r with prescribed reduced dofs b."""

    def setup_constraints(self, constraint: LinearConstraint, b_full: np.ndarray, Xb: np.ndarray, cb: np.ndarray):
        self.constraint = C = constraint
        C.finalize()
        self.P = C.P
        lay = C.layout
        idx = lay.create_vector()
        idx.array[:] = np.arange(lay.n_owned, dtype=np.float64)
        self.red_full = np.rint(C.restrict(idx).array).astype(np.int64)  # full index of reduced dofs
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
        self.want_tangent = True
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

    def _increment(self, t0: float, t1: float, rec: IncrementRecord) -> None:
        import time

        F0, F1 = self.F_of(t0), self.F_of(t1)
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
        for it in range(self.max_iterations + 1):
            tic = time.perf_counter()
            self._update_material()
            self._assemble_residual()
            fr = self._reduced_forces()
            self.timing["material"] += time.perf_counter() - tic
            rdn = float(np.linalg.norm(fr[self.rd]))
            rec.residuals.append(rdn)
            rec.iterations = it
            if not np.isfinite(rdn):
                raise _Diverged("non-finite residual")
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
                raise _Diverged(f"no convergence in {self.max_iterations} iterations")
            tic = time.perf_counter()
            Kr = self._assemble_K()
            self.timing["assemble"] += time.perf_counter() - tic
            tic = time.perf_counter()
            self._factor(Kr)
            rhs = PETSc.Vec().createWithArray(-fr[self.rd].copy(), comm=MPI.COMM_SELF)
            sol = rhs.duplicate()
            self.kspd.solve(rhs, sol)
            if self.kspd.getConvergedReason() < 0:
                raise _Diverged(f"linear solver failed (reason {self.kspd.getConvergedReason()})")
            self.timing["factor_solve"] += time.perf_counter() - tic
            self.timing["iterations"] += 1
            ura = self.ur.array
            ura[self.rd] += sol.array
            self._set_du_from_reduced()

    def _homogenize(self, fr, t1):
        import time

        d = self.gdim
        V0 = self.V0
        F = self.F_of(t1)
        P = np.zeros((3, 3))
        fb = fr[self.rb]
        for k in range(d):
            m = self.cb == k
            P[k, :d] = fb[m] @ self.Xb[m] / V0
        # particle volume average (reference volume dV0 = w_n / J_n)
        res, Fn1, sigma = self._trial
        sw = self.swarm
        w0 = sw.weights / np.linalg.det(sw.fields["F"])
        Pp = np.einsum("pij,pkj->pik", res.tau, np.linalg.inv(Fn1))
        Pv = np.einsum("p,pij->ij", w0, Pp) / V0
        P[2, 2] = Pv[2, 2]
        A = None
        tt = 0.0
        if self.want_tangent:
            tic = time.perf_counter()
            A = self._tangent()
            tt = time.perf_counter() - tic
        self.homog = dict(
            F=F, P=P, P_volume=Pv, A=A, tangent_seconds=tt,
            yielded=bool(np.any(res.yielded)), eps_p_max=float(res.eps_p.max()) if len(res.eps_p) else 0.0,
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


# ------------------------------------------------------------ RVE
class RVE:
    """A square plane-strain unit cell of micro particles driven by F_macro.

    Args:
        material: micro constitutive model (e.g. :class:`~mpic_fenicsx.materials.j2.J2Material`
            with one :class:`J2Phase` per phase index).
        phase: ``phase(X) -> int array`` on reference particle positions (n, 3)
            (:func:`dp_unit_cell`, :func:`trip_unit_cell`, :func:`phase_from_image`),
            an int (one phase), or None (phase 0).
        n: background cells per side (ignored if ``mesh`` is given).
        bc: ``"periodic"`` (eqs. 42-45) or ``"linear"`` (prescribed displacement, eq. 29).
        particles: ``"random"``/``"regular"`` (``Swarm.fill``) or ``"gauss"`` (FEM
            integration points, ``Swarm.gauss``).
        per_cell: particles per cell (fill) or the Gauss degree (``"gauss"``).
        weights: weight scheme for filled swarms (``Swarm.set_weights``), e.g. ``"moment:2"``.
        cell: ``"quadrilateral"`` or ``"triangle"``.
        degree: displacement degree.
        L: side of the unit cell (C1 at the origin).
        mesh: a mesh of [0, L]^2 on COMM_SELF (e.g. a body-fitted gmsh mesh), instead of n/cell.
        cell_phase: with ``mesh``: per-cell phase (body-fitted FEM); overrides ``phase``.
        fractions: expected phase volume fractions; ValueError if the particles'
            weighted fractions differ by more than ``fraction_tol``.
        rtol, max_iterations, max_cutbacks: micro Newton controls.
    """

    def __init__(
        self,
        material,
        phase: Callable | int | None = None,
        n: int = 4,
        bc: str = "periodic",
        particles: str = "random",
        per_cell: int = 4,
        weights: str | None = "moment:2",
        cell: str = "quadrilateral",
        degree: int = 1,
        L: float = 1.0,
        seed: int = 0,
        mesh: dolfinx.mesh.Mesh | None = None,
        cell_phase: np.ndarray | None = None,
        fractions: Sequence[float] | None = None,
        fraction_tol: float = 0.05,
        rtol: float = 1e-11,
        max_iterations: int = 25,
        max_cutbacks: int = 6,
    ):
        if bc not in ("periodic", "linear"):
            raise ValueError(f"bc must be 'periodic' or 'linear', got bc={bc!r}")
        if particles not in ("random", "regular", "gauss"):
            raise ValueError(f"particles must be 'random', 'regular' or 'gauss', got particles={particles!r}")
        self.bc, self.L, self.material = bc, float(L), material
        comm = MPI.COMM_SELF
        if mesh is None:
            ct = {"quadrilateral": dmesh.CellType.quadrilateral, "triangle": dmesh.CellType.triangle}[cell]
            mesh = dmesh.create_rectangle(comm, [[0.0, 0.0], [self.L, self.L]], [int(n), int(n)], ct)
        elif mesh.comm.size != 1:
            raise ValueError("an RVE mesh must live on MPI.COMM_SELF (one RVE per rank)")
        self.mesh = mesh
        if particles == "gauss":
            sw = Swarm.gauss(mesh, int(per_cell))
        else:
            sw = Swarm.fill(mesh, int(per_cell), layout=particles, seed=int(seed))
            if weights:
                sw.set_weights(weights)
        self.swarm = sw
        nph = len(getattr(material, "phases", [None]))
        if cell_phase is not None:
            cp = np.asarray(cell_phase, dtype=np.int32)
            ph = cp[sw.cells]
        elif phase is None or isinstance(phase, (int, np.integer)):
            ph = np.full(sw.num_local, int(phase or 0), dtype=np.int32)
        else:
            ph = np.asarray(phase(sw.x), dtype=np.int32)
        if ph.shape != (sw.num_local,):
            raise ValueError(f"phase map returned shape {ph.shape}, expected ({sw.num_local},)")
        if sw.num_local and (ph.min() < 0 or ph.max() >= nph):
            raise ValueError(f"phase map uses index {int(ph.max())} but the material has {nph} phase(s)")
        sw.add_field("material", dtype=np.int32, value=0)
        sw.fields["material"][:] = ph
        self.fractions = phase_fractions(sw, nph)
        self.count_fractions = np.bincount(ph, minlength=nph) / max(len(ph), 1)
        if fractions is not None:
            fr = np.asarray(fractions, dtype=np.float64)
            if fr.shape != (nph,) or abs(fr.sum() - 1.0) > 1e-6:
                raise ValueError(f"fractions={list(fractions)} must give one fraction per phase ({nph}) summing to 1")
            err = np.abs(fr - self.fractions).max()
            if err > fraction_tol:
                raise ValueError(
                    f"phase fractions do not match the particles: expected fractions={fr.round(4).tolist()}, "
                    f"realised (particle weights) {self.fractions.round(4).tolist()} (max error {err:.3g} > "
                    f"fraction_tol={fraction_tol})"
                )
        self.solver = _MicroSolver(
            sw, material, degree=degree, mode="follow", bcs=[], rtol=rtol,
            max_iterations=max_iterations, max_cutbacks=max_cutbacks,
        )
        self.solver.V0 = self.L**2
        # absolute residual floor: round-off of the nodal forces of a unit-strain state
        moduli = [max(p.E, p.K) for p in getattr(material, "phases", [])] or [1.0]
        self.solver.force_floor = 1e-13 * max(moduli) * self.L ** (self.solver.gdim - 1)
        self._build_constraints()
        self.F = np.eye(3)
        self._x0 = mesh.geometry.x.copy()
        self._fields = ("F", "be", "eps_p", "stress")
        self._virgin = self.get_state()

    # -------------------------------------------------------- constraints
    def _build_constraints(self):
        V = self.solver.V
        d = self.solver.gdim
        L = self.L
        C = LinearConstraint(V)
        lay = C.layout
        x = V.tabulate_dof_coordinates()[:, :d]
        tol = 1e-10 * L
        on = lambda k, v: np.abs(x[:, k] - v) < tol  # noqa: E731
        nodes = np.arange(len(x))
        if self.bc == "linear":
            bnodes = nodes[on(0, 0) | on(0, L) | on(1, 0) | on(1, L)]
        else:
            c1 = nodes[on(0, 0) & on(1, 0)]
            c2 = nodes[on(0, L) & on(1, 0)]
            c4 = nodes[on(0, 0) & on(1, L)]
            bnodes = np.concatenate([c1, c2, c4])
            if len(bnodes) != 3:
                raise ValueError("periodic RVE: the mesh must have nodes at the corners (0,0), (L,0), (0,L)")
            from scipy.spatial import cKDTree

            left = nodes[on(0, 0)]
            bottom = nodes[on(1, 0)]
            right = nodes[on(0, L) & ~on(1, 0)]  # includes C3
            top = nodes[on(1, L) & ~on(0, 0) & ~on(0, L)]
            slaves, offs, masters, coeffs = [], [0], [], []
            for sl, ms, ax, cA in ((right, left, 1, c2), (top, bottom, 0, c4)):
                dist, j = cKDTree(x[ms][:, [ax]]).query(x[sl][:, [ax]])
                if np.any(dist > 1e-8 * L):
                    raise ValueError("periodic RVE: the mesh is not periodic (unmatched boundary nodes)")
                for s, m in zip(sl, ms[j]):
                    for comp in range(d):
                        slaves.append(s * d + comp)
                        masters.extend([m * d + comp, cA[0] * d + comp, c1[0] * d + comp])
                        coeffs.extend([1.0, 1.0, -1.0])
                        offs.append(len(masters))
            gl = lambda a: lay.global_indices(0, np.asarray(a, dtype=np.int64))  # noqa: E731
            C.add_affine(gl(slaves), offs, gl(masters), coeffs, 0.0)
        b_full = (bnodes[:, None] * d + np.arange(d)[None, :]).reshape(-1)
        Xb = np.repeat(x[bnodes], d, axis=0)
        cb = np.tile(np.arange(d), len(bnodes))
        self.solver.setup_constraints(C, lay.global_indices(0, b_full), Xb, cb)
        self.num_prescribed = len(b_full)

    # -------------------------------------------------------- state
    @property
    def state_size(self) -> int:
        n = self.swarm.num_local
        return 9 + self.mesh.geometry.x.size + n * 28 + len(self.solver.full.array)

    def get_state(self) -> np.ndarray:
        """Flat float64 state: F_macro, mesh geometry, micro F/be/eps_p/stress, last du."""
        f = self.swarm.fields
        guess = self.solver.guess if self.solver.guess is not None else np.zeros(len(self.solver.full.array))
        return np.concatenate(
            [self.F.ravel(), self.mesh.geometry.x.ravel()] + [f[k].ravel() for k in self._fields] + [guess]
        )

    def set_state(self, s: np.ndarray) -> None:
        s = np.asarray(s, dtype=np.float64)
        if s.shape != (self.state_size,):
            raise ValueError(f"RVE state must have shape ({self.state_size},), got {s.shape}")
        n = self.swarm.num_local
        o = 0
        self.F = s[:9].reshape(3, 3).copy()
        o = 9
        g = self.mesh.geometry.x
        g[:] = s[o : o + g.size].reshape(g.shape)
        o += g.size
        f = self.swarm.fields
        for k, sz in zip(self._fields, (9, 9, 1, 9)):
            f[k][:] = s[o : o + n * sz].reshape(f[k].shape)
            o += n * sz
        gs = s[o:]
        self.solver.guess = gs.copy() if np.any(gs) else None
        self.swarm.geometry_changed(follow=True)

    def reset(self) -> None:
        """Back to the virgin, undeformed state."""
        self.set_state(self._virgin)

    # -------------------------------------------------------- solve
    def solve(self, F_macro, nsteps: int = 1, tangent: bool = True, commit: bool = True, label: str | None = None) -> RVEResult:
        """Deform the RVE from its current state to ``F_macro`` in ``nsteps`` increments.

        Args:
            F_macro: 2x2 or 3x3 macroscopic deformation gradient (plane strain F33 = 1).
            nsteps: increments from the stored F to F_macro (halved on failure).
            tangent: also compute the consistent tangent A = dP/dF (eq. 40).
            commit: keep the new state (else the RVE returns to its state before the call).
            label: names the caller (e.g. the macro particle) in errors.

        Raises:
            ValueError: F_macro singular, inverting or non-finite.
            RuntimeError: the micro Newton iteration failed after all cut-backs.
        """
        import time

        F1 = check_deformation_gradient(F_macro)
        if abs(F1[2, 2] - 1.0) > 1e-14 or np.any(F1[:2, 2] != 0) or np.any(F1[2, :2] != 0):
            raise ValueError(f"F_macro must be plane strain (F33 = 1, no out-of-plane shear), got F_macro={F1.tolist()}")
        saved = None if commit else self.get_state()
        F0 = self.F.copy()
        s = self.solver
        s.F_of = lambda t: F0 + min(max(t, 0.0), 1.0) * (F1 - F0)
        s.want_tangent = tangent
        s.t = 0.0
        s.homog = None
        tic = time.perf_counter()
        guess = s.guess
        if nsteps != 1:
            s.guess = None
        try:
            recs = []
            for k in range(1, int(nsteps) + 1):
                recs.extend(s.step(k / int(nsteps)))
        except RuntimeError as e:
            if saved is not None:
                self.set_state(saved)
            who = f" ({label})" if label else ""
            raise RuntimeError(f"RVE{who} did not converge for F_macro={F1.tolist()}: {e}") from None
        finally:
            s.guess = guess
        h = s.homog
        out = RVEResult(
            F=F1, P=h["P"], P_volume=h["P_volume"], A=h["A"], iterations=recs[-1].iterations,
            increments=len(recs), yielded=h["yielded"], eps_p_max=h["eps_p_max"],
            seconds=time.perf_counter() - tic, tangent_seconds=h["tangent_seconds"], residuals=recs[-1].residuals,
        )
        if commit:
            self.F = F1.copy()
            s.guess = None
        else:
            s.last_trial_du = s.last_du
            self.set_state(saved)
        return out

    def von_mises(self) -> np.ndarray:
        return self.solver.von_mises()
