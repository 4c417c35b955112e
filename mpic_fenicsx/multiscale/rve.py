r"""Representative volume elements (RVE) on micro particles: BCs, P_macro and tangent from F_macro.

Section 4 of the seed text (Asgari & Moresi 2012, eqs. 24-46).  A square unit cell
:math:`[0, L]^2` (plane strain) or cube :math:`[0, L]^3` is discretised by a background
mesh whose *particles* carry the phases (int32 field ``"material"``); the phase layout
is a function of the particle position only, so refining the background mesh leaves it
untouched and one cell may hold several phases.  The micro problem is the quasi-static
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
  In 3D the same rule per axis k: :math:`u(X + L e_k) = u(X) + u_{C_k} - u_{C1}` with
  the corners :math:`C_k = L e_k` (b: the twelve dofs of C1 and the three C_k).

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

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from mpi4py import MPI

import dolfinx
import numpy as np
from dolfinx import mesh as dmesh

from mpic_fenicsx.multiscale.cells import (
    DP_FRACTIONS,
    TRIP_FRACTIONS,
    cell_phase_fractions,
    dp_unit_cell,
    fill_missing_phases,
    phase_fractions,
    phase_from_image,
    trip_unit_cell,
)
from mpic_fenicsx.multiscale.micro import MicroSolver
from mpic_fenicsx.quadrature.phase_volumes import clear_phase_fractions, set_phase_fractions
from mpic_fenicsx.quadrature.weights import moment_dimension
from mpic_fenicsx.solvers.constraints import LinearConstraint
from mpic_fenicsx.swarm import Swarm

__all__ = [
    "DP_FRACTIONS",
    "RVE",
    "TRIP_FRACTIONS",
    "RVEResult",
    "check_deformation_gradient",
    "dp_unit_cell",
    "embed",
    "first_pk_tangent_to_spatial",
    "phase_fractions",
    "phase_from_image",
    "trip_unit_cell",
]


# ------------------------------------------------------------ kinematics
def embed(F: np.ndarray) -> np.ndarray:
    """A 2x2 or 3x3 deformation gradient as 3x3 (plane strain: F33 = 1).

    Not collective.
    """
    F = np.asarray(F, dtype=np.float64)
    if F.shape == (2, 2):
        G = np.eye(3)
        G[:2, :2] = F
        return G
    if F.shape != (3, 3):
        raise ValueError(f"F_macro must be 2x2 or 3x3, got shape {F.shape}")
    return F.copy()


def check_deformation_gradient(F: np.ndarray, name: str = "F_macro") -> np.ndarray:
    """Validate a macroscopic deformation gradient (finite, det F > 0); returns it 3x3.

    Not collective.
    """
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

    Not collective.

    With :math:`\tau = P F^T` and :math:`a_{ijkm} = F_{jJ}A_{iJkL}F_{mL}`,
    :math:`c_{ijkm} = a_{ijkm} - \delta_{ik}\tau_{jm}` (the stiffness
    :math:`\nabla^s v : c : \nabla^s\delta u + \nabla v : (\nabla\delta u\,\tau)` of
    :mod:`mpic_fenicsx.solvers.solid`, per reference volume), minor-symmetrised.
    """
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

    Plain data: reading it never communicates.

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
        weight_fallbacks: cells whose ``moment:k`` fit fell back to Voronoi weights in
            the weights of the last solve (0 for other schemes).
        phase_misses: cells with a phase that has volume but no weighted particle
            (:mod:`~mpic_fenicsx.quadrature.phase_volumes`), in the same weights.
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
    weight_fallbacks: int = 0
    phase_misses: int = 0

    @property
    def tau(self) -> np.ndarray:
        """Kirchhoff stress P F^T (3, 3).

        Not collective.
        """
        return self.P @ self.F.T

    @property
    def cauchy(self) -> np.ndarray:
        """Cauchy stress tau / det F (3, 3).

        Not collective.
        """
        return self.tau / np.linalg.det(self.F)


# ------------------------------------------------------------ RVE
def _complete_once(swarm: Swarm, mode: str) -> int:
    """Moment completion of a fresh RVE swarm (its ids ordered as population control's).

    Not collective (the RVE's swarm lives on ``MPI.COMM_SELF``). Returns the particles
    added (``"add"``) or moved (``"move"``); 0 unless the weights are ``moment:k``.
    """
    from mpic_fenicsx.swarm.moment_completion import complete_moments
    from mpic_fenicsx.swarm.population import _ordered_ids

    with swarm._transaction():
        return int(complete_moments(swarm, _ordered_ids, mode))


class RVE:
    """A square plane-strain (or cubic 3D) unit cell of micro particles driven by F_macro.

    Not collective: the cell's mesh and solver live on ``MPI.COMM_SELF`` (a mesh on more
    processes is refused).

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
            The default ``"auto"`` is ``"moment:2"`` when a cell holds at least ``dim P_2``
            particles (6 in 2D, 10 in 3D), otherwise ``"voronoi"`` (what ``moment:2``
            fell back to in every cell of such swarms before it was refused).
        cell: ``"quadrilateral"`` or ``"triangle"`` (2D), ``"hexahedron"`` or
            ``"tetrahedron"`` (3D cube [0, L]^3).
        degree: displacement degree.
        L: side of the unit cell (C1 at the origin).
        mesh: a mesh of [0, L]^d on COMM_SELF (e.g. a body-fitted gmsh mesh,
            :func:`~mpic_fenicsx.multiscale.cells.mesh_from_geo`), instead of n/cell.
        cell_phase: with ``mesh``: per-cell phase (body-fitted FEM); overrides ``phase``.
        fractions: expected phase volume fractions; ValueError if the particles'
            weighted fractions differ by more than ``fraction_tol``.
        phase_volumes: with random or regular particles and a ``phase`` map, correct
            the weights so that every cell carries the exact volume of each phase
            (:func:`~mpic_fenicsx.multiscale.cells.cell_phase_fractions`,
            :mod:`~mpic_fenicsx.quadrature.phase_volumes`). Default True.
        complete_moments: with random or regular particles and ``moment:k`` weights,
            make every cell's fit feasible once, before the phases are assigned
            (:mod:`~mpic_fenicsx.swarm.moment_completion`): ``"add"`` (default) adds
            particles at the points of the cell's moment rule to the cells whose fit
            has no non-negative solution, ``"move"`` moves their nearest particles
            there; None keeps the fill as it is (those cells fall back to Voronoi
            weights, counted in :attr:`weight_fallbacks`). Every particle, added or
            moved, then takes its phase from ``phase`` at its position (completion
            alone would copy the nearest particle's phase), and the exact phase
            volumes are set for the completed layout.
        rtol, max_iterations, max_cutbacks: micro Newton controls.
        mode: ``"follow"`` (default): the grid moves with the micro displacement, as an
            updated-Lagrangian FEM mesh does; ``"reset"`` (particle-in-cell, random or
            regular particles only): after every converged increment the particles
            move, the grid returns to the affine image ``F_macro X`` of the reference
            grid and the particles are relocated in it (periodic BCs wrap them
            through the cell's faces; :mod:`~mpic_fenicsx.multiscale.micro`). The
            grid then never distorts beyond the macro deformation. Each particle
            carries its reference volume (field ``"volume0"``), and each cell's phase
            volumes are renewed after every relocation from the particles' current
            volumes ``volume0 det F``.

    The micro Newton iteration backtracks its step (halving until the residual norm
    decreases) in both modes: on the periodic Q2 cells of ``benchmarks/ahss_accuracy.py``
    it cuts the iterations of a curve to 5 % from 740 to 111 (DP) and from 370 to 89
    (TRIP), with the same curve; in reset mode a relocation leaves out-of-balance
    forces that no cut-back of the load removes.

    Raises:
        ValueError: unknown ``bc``/``particles``/``cell``/``mode``, a mesh not on
            COMM_SELF, a phase map that does not fit the material, fractions that do
            not match, or ``mode="reset"`` with Gauss points or per-cell phases.
    """

    def __init__(
        self,
        material: object,
        phase: Callable | int | None = None,
        n: int = 4,
        bc: str = "periodic",
        particles: str = "random",
        per_cell: int = 4,
        weights: str | None = "auto",
        cell: str = "quadrilateral",
        degree: int = 1,
        L: float = 1.0,
        seed: int = 0,
        mesh: dolfinx.mesh.Mesh | None = None,
        cell_phase: np.ndarray | None = None,
        fractions: Sequence[float] | None = None,
        fraction_tol: float = 0.05,
        phase_volumes: bool = True,
        complete_moments: str | None = "add",
        rtol: float = 1e-11,
        max_iterations: int = 25,
        max_cutbacks: int = 6,
        mode: str = "follow",
    ):
        """Mesh, particles, phases, constraint and micro solver of the cell (see above)."""
        if bc not in ("periodic", "linear"):
            raise ValueError(f"bc must be 'periodic' or 'linear', got bc={bc!r}")
        if particles not in ("random", "regular", "gauss"):
            raise ValueError(
                f"particles must be 'random', 'regular' or 'gauss', got particles={particles!r}"
            )
        if complete_moments not in (None, "add", "move"):
            raise ValueError(
                "complete_moments must be None, 'add' or 'move', got "
                f"complete_moments={complete_moments!r}"
            )
        if mode not in ("follow", "reset"):
            raise ValueError(f"mode must be 'follow' or 'reset', got mode={mode!r}")
        if mode == "reset" and (particles == "gauss" or cell_phase is not None):
            raise ValueError(
                'mode="reset" moves the particles through the grid: it needs random or '
                f"regular particles carrying their phase, got particles={particles!r}"
                + (" with cell_phase" if cell_phase is not None else "")
            )
        self.bc, self.L, self.material, self.mode = bc, float(L), material, mode
        comm = MPI.COMM_SELF
        cells2 = {
            "quadrilateral": dmesh.CellType.quadrilateral,
            "triangle": dmesh.CellType.triangle,
        }
        cells3 = {
            "hexahedron": dmesh.CellType.hexahedron,
            "tetrahedron": dmesh.CellType.tetrahedron,
        }
        if mesh is None:
            if cell in cells2:
                mesh = dmesh.create_rectangle(
                    comm, [[0.0, 0.0], [self.L, self.L]], [int(n), int(n)], cells2[cell]
                )
            elif cell in cells3:
                mesh = dmesh.create_box(comm, [[0.0] * 3, [self.L] * 3], [int(n)] * 3, cells3[cell])
            else:
                raise ValueError(
                    f"cell must be one of {sorted(cells2) + sorted(cells3)}, got cell={cell!r}"
                )
        elif mesh.comm.size != 1:
            raise ValueError("an RVE mesh must live on MPI.COMM_SELF (one RVE per rank)")
        self.mesh = mesh
        if particles == "gauss":
            sw = Swarm.gauss(mesh, int(per_cell))
        else:
            sw = Swarm.fill(mesh, int(per_cell), layout=particles, seed=int(seed))
            if weights == "auto":
                fits = int(per_cell) >= moment_dimension(sw.locator.geom.basix_cell, 2)
                weights = "moment:2" if fits else "voronoi"
            if weights:
                with warnings.catch_warnings():
                    if complete_moments is not None:  # the fallbacks are completed below
                        warnings.simplefilter("ignore", RuntimeWarning)
                    sw.set_weights(weights)
        self.swarm = sw
        self.particles_completed = 0
        if complete_moments is not None and particles != "gauss":
            self.particles_completed = _complete_once(sw, complete_moments)
        nph = self._nphases = len(getattr(material, "phases", [None]))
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
            raise ValueError(
                f"phase map uses index {int(ph.max())} but the material has {nph} phase(s)"
            )
        sw.add_field("material", dtype=np.int32, value=0)
        sw.fields["material"][:] = ph
        self.phase_misses = 0
        self.phase_particles_added = 0
        if phase_volumes and particles != "gauss" and cell_phase is None and callable(phase):
            phi = cell_phase_fractions(sw, phase, nph)
            self.phase_particles_added = fill_missing_phases(sw, phase, phi, "material")
            set_phase_fractions(sw, "material", phi)
            _ = sw.weights
            self.phase_misses = int(sw._attached.get("phase_misses", 0))
            ph = sw.fields["material"]
        self.fractions = phase_fractions(sw, nph)
        self.weight_fallbacks = int(sw._attached.get("weight_fallbacks", 0))
        if self.weight_fallbacks and complete_moments is not None:
            warnings.warn(  # pragma: no cover - completion makes every fit feasible
                f"RVE: {self.weight_fallbacks} cell(s) still fall back to Voronoi weights "
                f"after complete_moments={complete_moments!r}",
                RuntimeWarning,
                stacklevel=2,
            )
        self.count_fractions = np.bincount(ph, minlength=nph) / max(len(ph), 1)
        if fractions is not None:
            fr = np.asarray(fractions, dtype=np.float64)
            if fr.shape != (nph,) or abs(fr.sum() - 1.0) > 1e-6:
                raise ValueError(
                    f"fractions={list(fractions)} must give one fraction per phase ({nph}) "
                    "summing to 1"
                )
            err = np.abs(fr - self.fractions).max()
            if err > fraction_tol:
                raise ValueError(
                    "phase fractions do not match the particles: expected "
                    f"fractions={fr.round(4).tolist()}, realised (particle weights) "
                    f"{self.fractions.round(4).tolist()} (max error {err:.3g} > "
                    f"fraction_tol={fraction_tol})"
                )
        self._phase_volumes_set = "phase_fractions" in sw._attached
        self.complete_moments = complete_moments if particles != "gauss" else None
        if mode == "reset":
            sw.add_field("volume0")
            sw.fields["volume0"][:] = sw.weights
        self.solver = MicroSolver(
            sw,
            material,
            degree=degree,
            mode=mode,
            bcs=[],
            rtol=rtol,
            max_iterations=max_iterations,
            max_cutbacks=max_cutbacks,
            line_search=True,
        )
        self.dim = self.solver.gdim
        self.solver.V0 = self.L**self.dim
        # absolute residual floor: round-off of the nodal forces of a unit-strain state
        moduli = [max(p.E, p.K) for p in getattr(material, "phases", [])] or [1.0]
        self.solver.force_floor = 1e-13 * max(moduli) * self.L ** (self.solver.gdim - 1)
        self._build_constraints()
        self.F = np.eye(3)
        self._x0 = mesh.geometry.x.copy()
        self._fields = ("F", "be", "eps_p", "stress")
        if mode == "reset":
            self.solver.lattice = (self._x0, self.L, bc == "periodic")
            self.solver.after_reset = self._renew_phase_volumes
        self._virgin = self.get_state()

    def _renew_phase_volumes(self, complete: bool = False) -> None:
        """Reset mode: completion and each cell's phase volumes after a relocation.

        Not collective. With ``complete``, the cells whose moment fit became infeasible
        are completed (:attr:`complete_moments`; an added particle is a quadrature point
        without material volume: ``volume0`` 0). Then every owned cell gets, per phase,
        the share of ``volume0 det F`` its particles carry.
        """
        sw = self.swarm
        if complete and self.complete_moments is not None:
            first_new = int(sw._next_id)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # the fits being completed
                got = _complete_once(sw, self.complete_moments)
            self.particles_completed += got
            sw.fields["volume0"][sw.ids >= first_new] = 0.0
        if not self._phase_volumes_set:
            return
        nph = self._nphases
        nown = sw.locator.num_owned
        v = sw.fields["volume0"] * np.linalg.det(sw.fields["F"].reshape(-1, 3, 3))
        key = sw.cells.astype(np.int64) * nph + sw.fields["material"]
        S = np.bincount(key, weights=v, minlength=nown * nph).reshape(nown, nph)
        tot = S.sum(axis=1)
        phi = np.zeros_like(S)
        phi[:, 0] = 1.0  # empty cells: nothing to correct
        full = tot > 0.0
        phi[full] = S[full] / tot[full, None]
        set_phase_fractions(sw, "material", phi)

    # -------------------------------------------------------- constraints
    def _build_constraints(self):
        V = self.solver.V
        d = self.solver.gdim
        L = self.L
        C = LinearConstraint(V)
        lay = C.layout
        x = V.tabulate_dof_coordinates()[:, :d]
        tol = 1e-10 * L
        lo = np.abs(x) < tol  # (nodes, d): on the face X_k = 0
        hi = np.abs(x - L) < tol  # on the face X_k = L
        nodes = np.arange(len(x))
        if self.bc == "linear":
            bnodes = nodes[np.any(lo | hi, axis=1)]
        else:
            # corners C1 = 0 and C_k = L e_k (2D: C2 = (L, 0), C4 = (0, L))
            c1 = nodes[np.all(lo, axis=1)]
            ck = [nodes[hi[:, k] & np.all(np.delete(lo, k, axis=1), axis=1)] for k in range(d)]
            if len(c1) != 1 or any(len(c) != 1 for c in ck):
                names = "(0,0), (L,0), (0,L)" if d == 2 else "0 and L e_k"
                raise ValueError(f"periodic RVE: the mesh must have nodes at the corners {names}")
            bnodes = np.concatenate([c1, *ck])
            from scipy.spatial import cKDTree

            slaves, offs, masters, coeffs = [], [0], [], []
            done = np.zeros(len(x), dtype=bool)  # slaves of an earlier axis
            done[bnodes] = True
            for k in range(d):
                # u(X + L e_k) = u(X) + u_Ck - u_C1 on the face X_k = L (chains through
                # slave masters are resolved by LinearConstraint)
                sl = nodes[hi[:, k] & ~done]
                ms = nodes[lo[:, k]]
                other = [j for j in range(d) if j != k]
                dist, j = cKDTree(x[ms][:, other]).query(x[sl][:, other])
                if np.any(dist > 1e-8 * L):
                    raise ValueError(
                        "periodic RVE: the mesh is not periodic (unmatched boundary nodes)"
                    )
                for s_, m_ in zip(sl, ms[j]):
                    for comp in range(d):
                        slaves.append(s_ * d + comp)
                        masters.extend([m_ * d + comp, ck[k][0] * d + comp, c1[0] * d + comp])
                        coeffs.extend([1.0, 1.0, -1.0])
                        offs.append(len(masters))
                done[sl] = True

            def gl(a):
                return lay.global_indices(0, np.asarray(a, dtype=np.int64))

            C.add_affine(gl(slaves), offs, gl(masters), coeffs, 0.0)
        b_full = (bnodes[:, None] * d + np.arange(d)[None, :]).reshape(-1)
        Xb = np.repeat(x[bnodes], d, axis=0)
        cb = np.tile(np.arange(d), len(bnodes))
        self.solver.setup_constraints(C, lay.global_indices(0, b_full), Xb, cb)
        self.num_prescribed = len(b_full)

    # -------------------------------------------------------- state
    @property
    def state_size(self) -> int:
        """Length of the flat state (:meth:`get_state`).

        Not collective.
        """
        n = self.swarm.num_local
        extra = n * (self.swarm.x.shape[1] + 3) if self.mode == "reset" else 0
        return 9 + self.mesh.geometry.x.size + n * 28 + extra + len(self.solver.full.array)

    def get_state(self) -> np.ndarray:
        """Flat float64 state: F_macro, mesh geometry, micro F/be/eps_p/stress, last du.

        In reset mode also the particle positions, ids, phases and reference volumes
        (the particles move through the grid).

        Not collective.
        """
        f = self.swarm.fields
        guess = (
            self.solver.guess
            if self.solver.guess is not None
            else np.zeros(len(self.solver.full.array))
        )
        sw = self.swarm
        moving = (
            [
                sw.x.ravel(),
                sw.ids.astype(np.float64),
                f["material"].astype(np.float64),
                f["volume0"],
            ]
            if self.mode == "reset"
            else []
        )
        return np.concatenate(
            [self.F.ravel(), self.mesh.geometry.x.ravel()]
            + [f[k].ravel() for k in self._fields]
            + moving
            + [guess]
        )

    def set_state(self, s: np.ndarray) -> None:
        """Load a state written by :meth:`get_state` (of an RVE built the same way).

        Not collective.

        Raises:
            ValueError: the state has the wrong length.
        """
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
        sw = self.swarm
        f = sw.fields
        if self.mode == "reset":
            vals = {k: v.copy() for k, v in f.items()}
            for k, sz in zip(self._fields, (9, 9, 1, 9)):
                vals[k] = s[o : o + n * sz].reshape(f[k].shape).copy()
                o += n * sz
            gd = sw.x.shape[1]
            x = s[o : o + n * gd].reshape(n, gd).copy()
            o += n * gd
            ids = np.rint(s[o : o + n]).astype(np.int64)
            vals["material"] = np.rint(s[o + n : o + 2 * n]).astype(np.int32)
            vals["volume0"] = s[o + 2 * n : o + 3 * n].copy()
            o += 3 * n
            clear_phase_fractions(sw)  # they belong to the layout being replaced
            sw._set_state(x, sw.cells.copy(), sw.X.copy(), ids, vals)
            sw.locator.geometry_changed()
            sw.relocate(policy="error")
            self._renew_phase_volumes()
        else:
            for k, sz in zip(self._fields, (9, 9, 1, 9)):
                f[k][:] = s[o : o + n * sz].reshape(f[k].shape)
                o += n * sz
            sw.geometry_changed(follow=True)
        gs = s[o:]
        self.solver.guess = gs.copy() if np.any(gs) else None

    def reset(self) -> None:
        """Back to the virgin, undeformed state.

        Not collective.
        """
        self.set_state(self._virgin)

    # -------------------------------------------------------- solve
    def solve(
        self,
        F_macro: np.ndarray,
        nsteps: int = 1,
        tangent: bool | str = True,
        commit: bool = True,
        label: str | None = None,
    ) -> RVEResult:
        """Deform the RVE from its current state to ``F_macro`` in ``nsteps`` increments.

        Not collective.

        Args:
            F_macro: 2D RVE: 2x2 or plane-strain 3x3 (F33 = 1) macroscopic deformation
                gradient; 3D RVE: 3x3.
            nsteps: increments from the stored F to F_macro (halved on failure).
            tangent: also compute the consistent tangent A = dP/dF (eq. 40): True,
                False, or ``"if_yielded"`` (only if a micro particle flowed plastically
                in the last increment; ``RVEResult.A`` is None otherwise).
            commit: keep the new state (else the RVE returns to its state before the call).
            label: names the caller (e.g. the macro particle) in errors.

        Raises:
            ValueError: F_macro singular, inverting or non-finite.
            RuntimeError: the micro Newton iteration failed after all cut-backs.
        """
        import time

        if tangent not in (True, False, "if_yielded"):
            raise ValueError(
                f"tangent must be True, False or 'if_yielded', got tangent={tangent!r}"
            )
        if self.dim == 3 and np.shape(F_macro) != (3, 3):
            raise ValueError(f"a 3D RVE needs a 3x3 F_macro, got shape {np.shape(F_macro)}")
        F1 = check_deformation_gradient(F_macro)
        if self.dim == 2 and (
            abs(F1[2, 2] - 1.0) > 1e-14 or np.any(F1[:2, 2] != 0) or np.any(F1[2, :2] != 0)
        ):
            raise ValueError(
                "F_macro must be plane strain (F33 = 1, no out-of-plane shear), "
                f"got F_macro={F1.tolist()}"
            )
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
            raise RuntimeError(
                f"RVE{who} did not converge for F_macro={F1.tolist()}: {e}"
            ) from None
        finally:
            s.guess = guess
        h = s.homog
        _ = self.swarm.weights  # the weights of the converged state, for their counts
        out = RVEResult(
            F=F1,
            P=h["P"],
            P_volume=h["P_volume"],
            A=h["A"],
            iterations=recs[-1].iterations,
            increments=len(recs),
            yielded=h["yielded"],
            eps_p_max=h["eps_p_max"],
            seconds=time.perf_counter() - tic,
            tangent_seconds=h["tangent_seconds"],
            residuals=recs[-1].residuals,
            weight_fallbacks=int(self.swarm._attached.get("weight_fallbacks", 0)),
            phase_misses=int(self.swarm._attached.get("phase_misses", 0)),
        )
        if commit:
            self.F = F1.copy()
            s.guess = None
        else:
            self.set_state(saved)
        return out

    @property
    def last_increment(self) -> np.ndarray:
        """Micro displacement increment (full dof vector) of the last converged solve.

        Not collective.

        It is the initial guess that :meth:`set_state` reads from the state's tail.
        """
        return self.solver.last_du

    def von_mises(self) -> np.ndarray:
        """Von Mises Cauchy stress of every micro particle (committed state).

        Not collective.
        """
        return self.solver.von_mises()
