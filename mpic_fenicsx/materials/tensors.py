"""Second- and fourth-order tensor utilities on particle arrays.

Every function takes arrays with a leading particle axis: a second-order tensor field is
``(n, d, d)`` with ``d = gdim`` in {2, 3}; a fourth-order one is ``(n, d, d, d, d)``.
All operations are vectorised over particles (no Python loop per particle) and are
pure: inputs are never modified.

Conventions (used throughout :mod:`mpic_fenicsx.materials`):

* velocity gradient ``L_ij = du_i/dx_j`` (``ufl.grad(u)``),
  strain rate ``D = sym(L) = (L + L^T)/2`` (seed eq. 13),
  spin ``W = skew(L) = (L - L^T)/2`` (seed eq. 19, ``W_ij = (du_i/dx_j - du_j/dx_i)/2``).
* deviator over the tensor's own dimension: ``dev(A) = A - tr(A)/d I`` (as ``ufl.dev``);
  for 2D tensors this is the in-plane deviator.
* second invariant of a deviatoric quantity: ``A_II = sqrt(1/2 A':A')`` (for simple
  shear with only ``A_xy = A_yx = s`` non-zero, ``A_II = |s|``).
* Jaumann co-rotational rate (seed eq. 18 with ``a = 0``):
  ``tau^J = dtau/dt - W tau + tau W``.  A stress with zero Jaumann rate is carried by
  the spin: ``dtau/dt = W tau - tau W``, whose exact solution over a step with constant
  ``W`` is ``tau(t + dt) = R tau(t) R^T`` with ``R = exp(dt W)``.  For the rigid rotation
  ``u = omega (-y, x)``, ``W = [[0, -omega], [omega, 0]]`` and ``R`` is the
  counter-clockwise rotation by ``omega dt``: the tensor turns with the body.
* Mandel and Voigt vectors of a symmetric tensor order the components
  ``(xx, yy, xy)`` in 2D and ``(xx, yy, zz, yz, xz, xy)`` in 3D.

Nothing here communicates: every function works on the particle arrays it is given.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = [
    "deviator",
    "double_contraction",
    "invariant_II",
    "jaumann_rotate",
    "mandel_to_tensor",
    "mandel_to_tensor4",
    "rotation_exponential",
    "skew",
    "sym",
    "tensor4_to_mandel",
    "tensor4_to_voigt",
    "tensor_to_mandel",
    "tensor_to_voigt",
    "voigt_to_tensor",
    "voigt_to_tensor4",
]


def _as_tensor2(A: npt.ArrayLike, name: str = "A") -> np.ndarray:
    A = np.asarray(A, dtype=np.float64)
    if A.ndim != 3 or A.shape[1] != A.shape[2] or A.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (n, d, d) with d in (2, 3), got {A.shape}")
    return A


def sym(A: npt.ArrayLike) -> np.ndarray:
    """Symmetric part ``(A + A^T)/2`` of ``A`` (n, d, d)."""
    A = _as_tensor2(A)
    return 0.5 * (A + np.swapaxes(A, 1, 2))


def skew(A: npt.ArrayLike) -> np.ndarray:
    """Skew-symmetric part ``(A - A^T)/2`` of ``A`` (n, d, d)."""
    A = _as_tensor2(A)
    return 0.5 * (A - np.swapaxes(A, 1, 2))


def deviator(A: npt.ArrayLike) -> np.ndarray:
    """Deviator ``A - tr(A)/d I`` of ``A`` (n, d, d), ``d`` the tensor dimension."""
    A = _as_tensor2(A)
    d = A.shape[1]
    tr = np.trace(A, axis1=1, axis2=2)
    out = A.copy()
    idx = np.arange(d)
    out[:, idx, idx] -= (tr / d)[:, None]
    return out


def double_contraction(A: npt.ArrayLike, B: npt.ArrayLike) -> np.ndarray:
    """``A:B = A_ij B_ij`` per particle, shape (n,)."""
    return np.einsum("nij,nij->n", np.asarray(A, dtype=np.float64), np.asarray(B, dtype=np.float64))


def invariant_II(A: npt.ArrayLike, floor: float = 0.0) -> np.ndarray:
    """Second invariant ``A_II = sqrt(1/2 A':A' + floor^2)`` of the deviator ``A'``.

    Used for the deviatoric stress ``tau_II`` [Pa] and the strain rate
    ``edot_II`` [1/s].

    Args:
        A: Tensors (n, d, d); the deviator is taken first (a deviatoric input is
            unchanged by it).
        floor: Regularisation [units of A]: ``floor > 0`` makes the result
            ``>= floor`` and smooth at ``A = 0`` (the same formula is used by the UFL
            viscosity in :mod:`.composite`, so that both agree to round-off).

    Returns:
        (n,) array of ``A_II``.
    """
    Ad = deviator(A)
    return np.sqrt(0.5 * np.einsum("nij,nij->n", Ad, Ad) + float(floor) ** 2)


def rotation_exponential(W: npt.ArrayLike, dt: float | npt.ArrayLike) -> np.ndarray:
    """Exact rotation ``R = exp(dt W)`` for skew ``W`` (n, d, d), vectorised.

    2D: ``R`` is the rotation by ``theta = dt W_10``.  3D: Rodrigues' formula
    ``R = I + sin(th)/th K + (1 - cos(th))/th^2 K^2`` with ``K = dt W`` and
    ``th = |dt w|``, ``w = (W_21, W_02, W_10)`` the axial vector (series for small
    ``th``).  Only the skew part of ``W`` is used.

    Args:
        W: Spin tensors [1/s], (n, d, d).
        dt: Time step [s], scalar or (n,).

    Returns:
        (n, d, d) proper orthogonal matrices.
    """
    W = skew(W)
    n, d = W.shape[0], W.shape[1]
    dt = np.broadcast_to(np.asarray(dt, dtype=np.float64), (n,))
    if d == 2:
        th = dt * W[:, 1, 0]
        c, s = np.cos(th), np.sin(th)
        R = np.empty((n, 2, 2))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1] = c, -s, s, c
        return R
    K = W * dt[:, None, None]
    w = np.stack([K[:, 2, 1], K[:, 0, 2], K[:, 1, 0]], axis=1)
    th2 = np.einsum("ni,ni->n", w, w)
    th = np.sqrt(th2)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0 + th2**2 / 120.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24.0 + th2**2 / 720.0, (1.0 - np.cos(ths)) / ths**2)
    K2 = K @ K
    return np.eye(3)[None] + a[:, None, None] * K + b[:, None, None] * K2


def jaumann_rotate(
    tau: npt.ArrayLike, W: npt.ArrayLike, dt: float | npt.ArrayLike, method: str = "exact"
) -> np.ndarray:
    """Carry a stress (history) tensor with the material spin over one step.

    Sign convention: ``W = (L - L^T)/2`` with ``L_ij = du_i/dx_j``; the stress is
    advanced with zero Jaumann rate, ``dtau/dt = W tau - tau W``.

    Args:
        tau: Stress tensors [Pa], (n, d, d).
        W: Spin [1/s] over the step, (n, d, d) (assumed constant in the step).
        dt: Time step [s], scalar or (n,).
        method: ``"exact"``: ``R tau R^T`` with ``R = exp(dt W)`` (exact for constant
            ``W``, preserves all invariants, any rotation angle); ``"euler"``: the
            first-order update ``tau + dt (W tau - tau W)`` (invariants drift by
            O((omega dt)^2) per step).

    Returns:
        Rotated stress (n, d, d).
    """
    tau = _as_tensor2(tau, "tau")
    W = skew(W)
    if W.shape != tau.shape:
        raise ValueError(f"W must have the shape of tau {tau.shape}, got {W.shape}")
    if method == "exact":
        R = rotation_exponential(W, dt)
        return R @ tau @ np.swapaxes(R, 1, 2)
    if method == "euler":
        dt = np.broadcast_to(np.asarray(dt, dtype=np.float64), (tau.shape[0],))[:, None, None]
        return tau + dt * (W @ tau - tau @ W)
    raise ValueError(f"method must be 'exact' or 'euler', got method={method!r}")


# ----------------------------------------------------------------- Voigt / Mandel
def _pairs(d: int) -> list[tuple[int, int]]:
    if d == 2:
        return [(0, 0), (1, 1), (0, 1)]
    if d == 3:
        return [(0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1)]
    raise ValueError(f"dimension must be 2 or 3, got {d}")


def _dim_of(m: int) -> int:
    if m == 3:
        return 2
    if m == 6:
        return 3
    raise ValueError(f"Voigt/Mandel length must be 3 (2D) or 6 (3D), got {m}")


def _factors(d: int, kind: str) -> np.ndarray:
    nd = d
    nsh = len(_pairs(d)) - nd
    if kind == "mandel":
        s = np.sqrt(2.0)
    elif kind == "stress":
        s = 1.0
    elif kind == "strain":
        s = 2.0
    else:
        raise ValueError(f"kind must be 'mandel', 'stress' or 'strain', got kind={kind!r}")
    return np.concatenate([np.ones(nd), np.full(nsh, s)])


def tensor_to_mandel(A: npt.ArrayLike) -> np.ndarray:
    """Mandel vector (n, 3|6) of symmetric ``A`` (n, d, d): shear entries times sqrt(2).

    ``A:B == tensor_to_mandel(A) . tensor_to_mandel(B)`` for symmetric A, B.
    """
    return tensor_to_voigt(A, kind="mandel")


def mandel_to_tensor(a: npt.ArrayLike) -> np.ndarray:
    """Inverse of :func:`tensor_to_mandel`."""
    return voigt_to_tensor(a, kind="mandel")


def tensor_to_voigt(A: npt.ArrayLike, kind: str = "stress") -> np.ndarray:
    """Voigt vector (n, 3|6) of symmetric ``A`` (n, d, d).

    Args:
        A: Symmetric tensors.
        kind: ``"stress"`` (shear entries as is), ``"strain"`` (engineering shear,
            times 2) or ``"mandel"`` (times sqrt 2).
    """
    A = _as_tensor2(A)
    d = A.shape[1]
    P = _pairs(d)
    i, j = np.array([p[0] for p in P]), np.array([p[1] for p in P])
    return 0.5 * (A[:, i, j] + A[:, j, i]) * _factors(d, kind)[None]


def voigt_to_tensor(a: npt.ArrayLike, kind: str = "stress") -> np.ndarray:
    """Inverse of :func:`tensor_to_voigt` (symmetric (n, d, d))."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"a must have shape (n, 3|6), got {a.shape}")
    d = _dim_of(a.shape[1])
    v = a / _factors(d, kind)[None]
    out = np.zeros((a.shape[0], d, d))
    for k, (i, j) in enumerate(_pairs(d)):
        out[:, i, j] = v[:, k]
        out[:, j, i] = v[:, k]
    return out


def tensor4_to_mandel(C: npt.ArrayLike) -> np.ndarray:
    """Mandel matrix (n, 3|6, 3|6) of a fourth-order tensor with minor symmetries.

    ``M_KL = f_K f_L C_ijkl`` with ``f = 1`` (normal) or ``sqrt 2`` (shear), so that
    ``mandel(C:A) = M mandel(A)`` and the matrix is symmetric iff C has the major
    symmetry.
    """
    return _t4_to_matrix(C, "mandel", "mandel")


def mandel_to_tensor4(M: npt.ArrayLike) -> np.ndarray:
    """Inverse of :func:`tensor4_to_mandel` (n, d, d, d, d) with minor symmetries."""
    return _matrix_to_t4(M, "mandel", "mandel")


def tensor4_to_voigt(C: npt.ArrayLike) -> np.ndarray:
    """Voigt stiffness matrix ``C_KL = C_ijkl``.

    No factors: ``s_voigt = C e_voigt`` with the engineering-strain Voigt vector.
    """
    return _t4_to_matrix(C, "stress", "stress")


def voigt_to_tensor4(M: npt.ArrayLike) -> np.ndarray:
    """Inverse of :func:`tensor4_to_voigt`."""
    return _matrix_to_t4(M, "stress", "stress")


def _t4_to_matrix(C, k1: str, k2: str) -> np.ndarray:
    C = np.asarray(C, dtype=np.float64)
    if C.ndim != 5 or len(set(C.shape[1:])) != 1 or C.shape[1] not in (2, 3):
        raise ValueError(f"C must have shape (n, d, d, d, d) with d in (2, 3), got {C.shape}")
    d = C.shape[1]
    P = _pairs(d)
    i, j = np.array([p[0] for p in P]), np.array([p[1] for p in P])
    Csym = 0.25 * (
        C + C.transpose(0, 2, 1, 3, 4) + C.transpose(0, 1, 2, 4, 3) + C.transpose(0, 2, 1, 4, 3)
    )
    M = Csym[:, i[:, None], j[:, None], i[None, :], j[None, :]]
    return M * np.outer(_factors(d, k1), _factors(d, k2))[None]


def _matrix_to_t4(M, k1: str, k2: str) -> np.ndarray:
    M = np.asarray(M, dtype=np.float64)
    if M.ndim != 3 or M.shape[1] != M.shape[2]:
        raise ValueError(f"M must have shape (n, m, m) with m in (3, 6), got {M.shape}")
    d = _dim_of(M.shape[1])
    M = M / np.outer(_factors(d, k1), _factors(d, k2))[None]
    P = _pairs(d)
    C = np.zeros((M.shape[0], d, d, d, d))
    for K, (i, j) in enumerate(P):
        for L, (k, m) in enumerate(P):
            v = M[:, K, L]
            C[:, i, j, k, m] = v
            C[:, j, i, k, m] = v
            C[:, i, j, m, k] = v
            C[:, j, i, m, k] = v
    return C
