"""Augmented-Lagrangian preconditioning of the particle Stokes system (``schur="al"``).

The reduced system ``K x = b``, ``K = [[A, B^T], [B, 0]]``, is replaced by the
equivalent augmented system

    ``K_g = [[A + g B^T W^{-1} B, B^T], [B, 0]]``,  ``b_g = [f + g B^T W^{-1} b_p, b_p]``,

which has exactly the same solution (add ``g B^T W^{-1}`` times the constraint row
``B u = b_p`` to the momentum rows), for any symmetric positive definite ``W``. With
a discontinuous pressure ``W`` (a pressure mass matrix) is block diagonal, one block
per cell, so ``W^{-1}`` is computed exactly cell by cell and ``B^T W^{-1} B`` is a
sparse matrix with the pattern of ``A``. The identity (Woodbury)

    ``S_g^{-1} = (-B (A + g B^T W^{-1} B)^{-1} B^T)^{-1} = S^{-1} - g W^{-1}``

makes the Schur complement of ``K_g`` easy for large ``g``: with the
viscosity-weighted mass ``S^{-1} ~ -M_p[1/eta]^{-1}``

* ``weight="viscosity"`` (default): ``W = M_p[1/eta_K]`` with ``eta_K`` the cell
  mean of the particles' viscosity, a grad-div penalty ``g eta_K`` that scales with
  the local viscosity (the variable-viscosity choice of Shih, Stadler & Wechsung
  2022), and ``S_g^{-1} ~ -(1 + g) M_p[1/eta_K]^{-1}``;
* ``weight="unit"``: ``W = M_p`` (a penalty ``g`` in viscosity units) and
  ``S_g^{-1} ~ -(M_p[1/eta_K]^{-1} + g M_p^{-1})``, for P2-P0 the cell-wise
  ``-M_p[1/(eta_K + g)]^{-1}``.

Both are applied exactly (``PCMAT`` on the block-diagonal inverse). Since
``K_g = T K`` with the row operation ``T = [[I, g B^T W^{-1}], [0, I]]``, the outer
FGMRES runs on the original ``K`` and ``b`` and the preconditioner applies ``T`` and
then the fieldsplit preconditioner of ``K_g``: the Krylov tolerance and the true
residual check then refer to the original system (solving ``K_g x = T b`` instead
stops at a residual of ``K_g`` that, mapped back by ``T^{-1}``, is up to
``g max(eta) / h`` times larger: 3e-3 instead of 1e-9 at contrast 1e8). The price is the
velocity block ``A + g B^T W^{-1} B``, whose near-kernel (the discretely
divergence-free fields, ``g`` times softer than the rest) defeats point smoothers:
``velocity="direct"`` factorises it (MUMPS), ``velocity="gamg"`` runs CG + GAMG with
the rigid body modes as near-null space; ``docs/theory_stokes.md`` has the measured
iteration counts of both.

A continuous pressure (P2-P1) has no block-diagonal mass; there ``W`` is the lumped
(row-sum) mass of the reduced pressure space, diagonal and so inverted exactly too
(Benzi & Olshanskii 2006 use the diagonal of the pressure mass for P2-P1). The identity
holds for any SPD ``W``; the lumped P1 mass is spectrally equivalent to the consistent
one, so ``-(1 + g) W^{-1}`` stays a good Schur approximation. The penalty
``g B^T W^{-1} B`` then couples the velocity dofs of a vertex patch's patch (a wider
pattern than ``A``'s, more fill-in in the Cholesky factor).
"""

from __future__ import annotations

import weakref
from typing import TYPE_CHECKING

from petsc4py import PETSc

import dolfinx
import dolfinx.fem
import dolfinx.fem.petsc
import numpy as np
import ufl

from mpic_fenicsx.parallel import agreed

if TYPE_CHECKING:
    from mpic_fenicsx.solvers.stokes import StokesSolver

__all__ = [
    "AL_VELOCITY_SOLVES",
    "AL_WEIGHTS",
    "AugmentedLagrangian",
    "al_options",
    "block_diagonal_inverse",
    "lumped_reduced_inverse",
]

#: Velocity-block solvers of the augmented-Lagrangian option.
AL_VELOCITY_SOLVES = ("direct", "gamg")
#: Weights of the grad-div penalty (see the module docstring).
AL_WEIGHTS = ("viscosity", "unit")


def al_options(velocity: str) -> dict:
    """PETSc options (without prefix) of ``schur="al"`` on top of the fieldsplit defaults.

    Not collective.

    Args:
        velocity: One of :data:`AL_VELOCITY_SOLVES`.

    Raises:
        ValueError: ``velocity`` is not one of them.
    """
    if velocity not in AL_VELOCITY_SOLVES:
        raise ValueError(f"al_velocity={velocity!r}: expected one of {AL_VELOCITY_SOLVES}")
    opts = {
        "pc_fieldsplit_schur_precondition": "user",
        "fieldsplit_p_ksp_type": "preonly",
        "fieldsplit_p_pc_type": "mat",
    }
    if velocity == "direct":
        opts.update(
            {
                "fieldsplit_u_ksp_type": "preonly",
                "fieldsplit_u_pc_type": "cholesky",
                "fieldsplit_u_pc_factor_mat_solver_type": "mumps",
            }
        )
    else:
        opts.update(
            {
                "fieldsplit_u_ksp_type": "cg",
                "fieldsplit_u_ksp_pc_side": "left",
                "fieldsplit_u_ksp_rtol": 1e-3,
                "fieldsplit_u_pc_type": "gamg",
                "fieldsplit_u_pc_gamg_threshold": 0.02,
                "fieldsplit_u_mg_levels_ksp_type": "chebyshev",
                "fieldsplit_u_mg_levels_pc_type": "jacobi",
                "fieldsplit_u_mg_levels_ksp_max_it": 3,
            }
        )
    return opts


def block_diagonal_inverse(W: PETSc.Mat) -> PETSc.Mat:
    """The exact inverse of a block-diagonal AIJ matrix whose blocks are owned by one rank.

    Such a matrix is the mass matrix of a discontinuous space: one block per cell.
    Collective. The blocks are found from the sparsity pattern: the rows of one block
    have the same (sorted) columns, which are the block's rows.

    Args:
        W: Square MPI or sequential AIJ matrix, every block symmetric positive definite.

    Returns:
        ``W^{-1}`` with the same layout and pattern.

    Raises:
        ValueError: ``W`` is not block diagonal with equal blocks of rank-local rows, or
            a block is singular (on every rank).
    """
    comm = W.getComm().tompi4py()
    r0, r1 = W.getOwnershipRange()
    n = r1 - r0
    with agreed(comm, "block_diagonal_inverse"):
        ai, aj, av = W.getValuesCSR()
        nnz = np.diff(ai)
        nb = int(nnz[0]) if n else 0
        if n and not np.all(nnz == nb):
            raise ValueError(
                f"block_diagonal_inverse: rows have {sorted(set(nnz.tolist()))} entries; "
                "expected equal blocks"
            )
        if n % max(nb, 1):
            raise ValueError(
                f"block_diagonal_inverse: {n} rows are not a whole number of blocks of {nb}"
            )
        cols = aj.reshape(n, nb)
        vals = av.reshape(n, nb)
        rows = np.arange(r0, r1)
        order = np.lexsort((rows, cols[:, 0]))
        R = rows[order].reshape(-1, nb)
        C = cols[order].reshape(-1, nb, nb)
        if not (np.all(C == R[:, None, :]) and np.all((cols >= r0) & (cols < r1))):
            raise ValueError(
                "block_diagonal_inverse: the matrix is not block diagonal with rank-local blocks "
                "(a continuous pressure space?)"
            )
        blocks = vals[order].reshape(-1, nb, nb)
        det = np.linalg.det(blocks) if len(blocks) else np.ones(0)
        scale = np.abs(blocks).max(axis=(1, 2)) ** nb if len(blocks) else np.ones(0)
        if np.any(~np.isfinite(det) | (np.abs(det) <= 1e-14 * scale)):
            i = int(np.flatnonzero(~np.isfinite(det) | (np.abs(det) <= 1e-14 * scale))[0])
            raise ValueError(
                f"block_diagonal_inverse: the block of rows {R[i].tolist()} is singular "
                f"({blocks[i].tolist()})"
            )
        inv = np.linalg.inv(blocks).reshape(-1, nb)
    out = np.empty_like(vals)
    out[order] = inv
    Winv = PETSc.Mat().createAIJ(W.getSizes(), csr=(ai, aj, out.reshape(-1)), comm=W.getComm())
    Winv.assemble()
    return Winv


def lumped_reduced_inverse(M: PETSc.Mat, constraint, is_p: PETSc.IS) -> PETSc.Mat:
    """``diag(P_p^T M P_p 1)^{-1}``: the inverse lumped mass of the reduced pressure space.

    Collective. ``M`` is a pressure mass in the numbering of the pressure space, ``P_p``
    the pressure block of the constraint's prolongation (periodic pressure dofs are
    summed onto their reduced dof).

    Args:
        M: Pressure mass matrix (square AIJ, the pressure space's owned rows).
        constraint: The :class:`~mpic_fenicsx.solvers.constraints.LinearConstraint` of
            the system, whose second block is the pressure.
        is_p: The reduced pressure dofs (``constraint.reduced_is(1)``).

    Returns:
        A diagonal matrix in the numbering of ``is_p``.

    Raises:
        ValueError: a lumped entry is not positive and finite (on every rank).
    """
    P = constraint.P
    n_v = constraint.layout.block_offsets[1]
    red = constraint.create_reduced_vector()
    red.set(0.0)
    sub = red.getSubVector(is_p)
    sub.set(1.0)
    red.restoreSubVector(is_p, sub)
    full = P.createVecLeft()
    P.mult(red, full)
    x, y = M.createVecRight(), M.createVecLeft()
    x.array[:] = full.array[n_v:]
    M.mult(x, y)
    full.set(0.0)
    full.array[n_v:] = y.array
    P.multTranspose(full, red)
    sub = red.getSubVector(is_p)
    d = sub.copy()
    red.restoreSubVector(is_p, sub)
    comm = M.getComm().tompi4py()
    with agreed(comm, "lumped_reduced_inverse"):
        bad = ~(np.isfinite(d.array) & (d.array > 0))
        if bad.any():
            raise ValueError(
                f"lumped_reduced_inverse: {int(bad.sum())} lumped pressure mass entries are "
                f"not positive, e.g. {float(d.array[bad][0])!r}"
            )
    d.reciprocal()
    sizes = (d.getLocalSize(), d.getSize())
    W = PETSc.Mat().createAIJ((sizes, sizes), nnz=(1, 0), comm=M.getComm())
    W.setUp()
    W.setDiagonal(d)
    W.assemble()
    for v in (red, full, x, y, d):
        v.destroy()
    return W


class AugmentedLagrangian:
    """The augmented operator, right-hand side and Schur preconditioner of ``schur="al"``.

    Collective.

    Args:
        solver: The Stokes solver (spaces, constraint, cell-mean viscosity).
        gamma: Penalty ``g`` > 0 (relative to the local viscosity for
            ``weight="viscosity"``).
        weight: One of :data:`AL_WEIGHTS`.
    """

    def __init__(self, solver: StokesSolver, gamma: float, weight: str = "viscosity"):
        """Augmented Lagrangian of ``solver``; arguments as in the class docstring."""
        if not (isinstance(gamma, (int, float)) and np.isfinite(gamma) and gamma > 0):
            raise ValueError(f"al_gamma={gamma!r} must be a positive number")
        if weight not in AL_WEIGHTS:
            raise ValueError(f"al_weight={weight!r}: expected one of {AL_WEIGHTS}")
        self.solver = solver
        self.gamma = float(gamma)
        self.weight = weight
        Q = solver.Q
        p, q = ufl.TrialFunction(Q), ufl.TestFunction(Q)
        kp = Q.ufl_element().embedded_superdegree
        dxq = ufl.dx(domain=solver.mesh, degree=2 * kp)
        self._m_eta = dolfinx.fem.form((1.0 / solver.eta_cell) * p * q * dxq)
        self._m_one = dolfinx.fem.form(p * q * dxq) if weight == "unit" else None
        # a continuous pressure has no block-diagonal mass: W is the lumped one
        self.lumped = not Q.ufl_element().discontinuous
        self.K: PETSc.Mat | None = None
        self.Sp: PETSc.Mat | None = None
        self._B: PETSc.Mat | None = None
        self._Winv_pen: PETSc.Mat | None = None
        self._unit_inv: PETSc.Mat | None = None
        self._is_p: PETSc.IS | None = None
        self._t: PETSc.Vec | None = None
        self._pc: PETSc.PC | None = None

    def _reduced_mass_inverse(self, form, is_p: PETSc.IS) -> PETSc.Mat:
        """Inverse of the pressure mass ``form`` in the reduced pressure numbering."""
        s = self.solver
        M = dolfinx.fem.petsc.assemble_matrix(form)
        M.assemble()
        if self.lumped:
            inv = lumped_reduced_inverse(M, s.constraint, is_p)
            M.destroy()
            return inv
        nq = s.Q.dofmap.index_map.size_local
        with agreed(s.comm, "AugmentedLagrangian: pressure numbering"):
            if is_p.getLocalSize() != nq:
                raise ValueError(
                    f"schur='al': {nq - is_p.getLocalSize()} pressure dofs are constrained on "
                    "this rank; the augmented Lagrangian needs every pressure dof free"
                )
        # the reduced pressure dofs are the owned pressure dofs in DOLFINx's order (all
        # free), so the pressure sub-space numbering of Q's matrix is that of is_p
        inv = block_diagonal_inverse(M)
        M.destroy()
        return inv

    def update(self, Ar: PETSc.Mat) -> None:
        """Form ``W^{-1}``, ``K_g`` and the Schur preconditioner from the reduced ``Ar``.

        Collective; call it after the cell-mean viscosity was updated.
        """
        s = self.solver
        is_p = s.constraint.reduced_is(1)
        s._update_eta_cell()
        Weta_inv = self._reduced_mass_inverse(self._m_eta, is_p)
        if self.weight == "unit" and self._unit_inv is None:
            self._unit_inv = self._reduced_mass_inverse(self._m_one, is_p)
        Wpen_inv = Weta_inv if self.weight == "viscosity" else self._unit_inv
        r0, r1 = Ar.getOwnershipRange()
        all_ = PETSc.IS().createStride(r1 - r0, first=r0, step=1, comm=s.comm)
        if self._B is not None:
            self._B.destroy()
        self._B = Ar.createSubMatrix(is_p, all_)  # [B, 0] in the reduced layout
        pen = Wpen_inv.PtAP(self._B)
        if self.K is not None:
            self.K.destroy()
        self.K = Ar.duplicate(copy=True)
        self.K.axpy(self.gamma, pen, structure=PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN)
        pen.destroy()
        if self.weight == "viscosity":
            Sp = Weta_inv.copy()
            Sp.scale(-(1.0 + self.gamma))
        else:
            Sp = Weta_inv.copy()
            Sp.axpy(self.gamma, Wpen_inv, structure=PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
            Sp.scale(-1.0)
        if self._Winv_pen is not None and self._Winv_pen is not self._unit_inv:
            self._Winv_pen.destroy()
        self._Winv_pen = Wpen_inv
        if self.Sp is not None:
            self.Sp.destroy()
        self.Sp = Sp
        if Weta_inv is not Wpen_inv:
            Weta_inv.destroy()
        # petsc4py does not free parallel objects when they are garbage collected
        is_p.destroy()
        all_.destroy()

    def transform(self, r: PETSc.Vec, out: PETSc.Vec) -> None:
        """``out = r + g [B^T W^{-1} r_p; 0]``, applied to a residual ``r``.

        Collective. It is the row operation that turns ``K`` into ``K_g`` (``K_g = T K``).
        """
        is_p = self.solver.constraint.reduced_is(1) if self._is_p is None else self._is_p
        rp = r.getSubVector(is_p)
        if self._t is None:
            self._t = self._Winv_pen.createVecLeft()
        self._Winv_pen.mult(rp, self._t)
        r.restoreSubVector(is_p, rp)
        self._B.multTranspose(self._t, out)
        out.aypx(self.gamma, r)

    # ------------------------------------------------------- PETSc plumbing
    def create_pc(self) -> PETSc.PC:
        """The fieldsplit PC of ``K_g`` (configured by the caller like the plain one).

        Collective.
        """
        pc = PETSc.PC().create(self.solver.comm)
        pc.setOptionsPrefix(self.solver.options_prefix)
        pc.setOperators(self.K, self.K)
        self._pc = pc
        return pc

    def attach(self, ksp: PETSc.KSP) -> None:
        """Precondition ``ksp`` (operator: the plain ``K``) by ``K_g``'s fieldsplit PC after ``T``.

        Collective. ``K_g^{-1} T = K^{-1}``, so the outer Krylov method and its
        tolerance see the original residual.
        """
        pc = self._pc
        pc.setFromOptions()
        pc.setFieldSplitSchurPreType(PETSc.PC.FieldSplitSchurPreType.USER, self.Sp)
        self._is_p = self.solver._is[1]
        outer = ksp.getPC()
        outer.setType(PETSc.PC.Type.PYTHON)
        outer.setPythonContext(_TransformedPC(self))

    def refresh(self) -> None:
        """After :meth:`update`: hand the new ``K_g`` and Schur matrix to the inner PC.

        Collective.
        """
        self._pc.setOperators(self.K, self.K)
        self._pc.setFieldSplitSchurPreType(PETSc.PC.FieldSplitSchurPreType.USER, self.Sp)


class _TransformedPC:
    """petsc4py shell context: ``y = P_g^{-1} T r``.

    It holds its augmented Lagrangian weakly: the solver holds the KSP, whose PC holds
    this context from C, where the garbage collector cannot see a cycle back to the
    solver (a strong reference leaked every solver, its mesh and its communicators).
    """

    def __init__(self, al: AugmentedLagrangian):
        self._al = weakref.ref(al)
        self._w: PETSc.Vec | None = None

    @property
    def al(self) -> AugmentedLagrangian:
        al = self._al()
        if al is None:
            raise RuntimeError("the augmented Lagrangian of this preconditioner no longer exists")
        return al

    def setUp(self, pc: PETSc.PC) -> None:
        self.al._pc.setUp()

    def apply(self, pc: PETSc.PC, x: PETSc.Vec, y: PETSc.Vec) -> None:
        al = self.al
        if self._w is None or self._w.getSizes() != x.getSizes():
            self._w = x.duplicate()
        al.transform(x, self._w)
        al._pc.apply(self._w, y)
