"""materials.tensors: invariants, Jaumann rotation (objectivity, rigid rotation), Voigt/Mandel."""

import numpy as np
import pytest

from mpic_fenicsx.materials import tensors as T


def _rand_sym(rng, n, d):
    A = rng.standard_normal((n, d, d))
    return 0.5 * (A + A.transpose(0, 2, 1))


def _rand_rot(rng, n, d):
    Q, R = np.linalg.qr(rng.standard_normal((n, d, d)))
    Q = Q * np.sign(np.einsum("nii->ni", R))[:, None, :]
    det = np.linalg.det(Q)
    Q[det < 0, :, 0] *= -1
    return Q


@pytest.mark.parametrize("d", [2, 3])
def test_parts_deviator_invariant(d):
    rng = np.random.default_rng(1)
    A = rng.standard_normal((7, d, d))
    assert np.allclose(T.sym(A) + T.skew(A), A)
    assert np.allclose(np.trace(T.deviator(A), axis1=1, axis2=2), 0.0)
    # simple shear: only xy = yx = s  ->  II = |s|
    S = np.zeros((3, d, d))
    S[:, 0, 1] = S[:, 1, 0] = [1.5, -2.0, 0.0]
    assert np.allclose(T.invariant_II(S), [1.5, 2.0, 0.0])
    # invariant of the deviator; isotropic part ignored; rotation invariant
    eye = np.broadcast_to(np.eye(d), A.shape)
    assert np.allclose(T.invariant_II(A + 3.0 * eye), T.invariant_II(A))
    Q = _rand_rot(rng, 7, d)
    assert np.allclose(T.invariant_II(Q @ A @ Q.transpose(0, 2, 1)), T.invariant_II(A))
    assert np.all(T.invariant_II(np.zeros((2, d, d)), floor=1e-30) == 1e-30)


@pytest.mark.parametrize("d", [2, 3])
def test_rotation_exponential_is_expm(d):
    from scipy.linalg import expm

    rng = np.random.default_rng(2)
    W = T.skew(rng.standard_normal((6, d, d)))
    W[0] *= 1e-7  # small-angle series branch
    dt = np.array([0.3, 1.0, 2.0, 0.1, 5.0, 0.7])
    R = T.rotation_exponential(W, dt)
    ref = np.array([expm(dt[i] * W[i]) for i in range(6)])
    assert np.max(np.abs(R - ref)) < 1e-13
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(d), atol=1e-14)
    assert np.allclose(np.linalg.det(R), 1.0)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("method", ["exact", "euler"])
def test_jaumann_frame_indifference(d, method):
    """Q rot(tau, W) Q^T == rot(Q tau Q^T, Q W Q^T): the update does not depend on the
    observer's (fixed) basis."""
    rng = np.random.default_rng(3)
    tau = _rand_sym(rng, 5, d)
    W = T.skew(rng.standard_normal((5, d, d)))
    Q = _rand_rot(rng, 5, d)
    Qt = Q.transpose(0, 2, 1)
    a = Q @ T.jaumann_rotate(tau, W, 0.2, method) @ Qt
    b = T.jaumann_rotate(Q @ tau @ Qt, Q @ W @ Qt, 0.2, method)
    assert np.max(np.abs(a - b)) < 1e-13


def test_jaumann_objectivity_superposed_rotation_2d():
    """A superposed rigid spin Omega (commutes with W in 2D): stress integrated with
    W + Omega equals Q(t) tau(t) Q(t)^T with tau integrated with W, Q = exp(t Omega)."""
    rng = np.random.default_rng(4)
    tau0 = _rand_sym(rng, 3, 2)
    W = T.skew(rng.standard_normal((3, 2, 2)))
    Om = T.skew(rng.standard_normal((3, 2, 2)))
    t, n = 1.3, 50
    a, b = tau0.copy(), tau0.copy()
    for _ in range(n):
        a = T.jaumann_rotate(a, W, t / n)
        b = T.jaumann_rotate(b, W + Om, t / n)
    Q = T.rotation_exponential(Om, t)
    assert np.max(np.abs(Q @ a @ Q.transpose(0, 2, 1) - b)) < 1e-13


def _quarter_turn(d, method, nsteps):
    omega = 2.0
    W = np.zeros((1, d, d))
    W[0, 0, 1], W[0, 1, 0] = -omega, omega  # u = omega (-y, x): counter-clockwise
    tau0 = np.zeros((1, d, d))
    tau0[0, 0, 0], tau0[0, 1, 1], tau0[0, 0, 1], tau0[0, 1, 0] = 3.0, -1.0, 0.5, 0.5
    if d == 3:
        tau0[0, 2, 2] = -2.0
        tau0[0, 0, 2] = tau0[0, 2, 0] = 0.7
    T_end = 0.5 * np.pi / omega
    tau = tau0.copy()
    for _ in range(nsteps):
        tau = T.jaumann_rotate(tau, W, T_end / nsteps, method)
    R = T.rotation_exponential(W, T_end)  # quarter turn
    ref = R @ tau0 @ R.transpose(0, 2, 1)
    err = np.max(np.abs(tau - ref)) / np.max(np.abs(tau0))
    inv = abs(T.invariant_II(tau)[0] - T.invariant_II(tau0)[0]) / T.invariant_II(tau0)[0]
    return err, inv, tau, ref


@pytest.mark.parametrize("d", [2, 3])
def test_rigid_rotation_quarter_turn(d):
    # exact map: round-off for any step count, invariants preserved
    for n in (1, 7, 100):
        err, inv, tau, _ref = _quarter_turn(d, "exact", n)
        assert err < 1e-13 and inv < 1e-13
    if d == 2:  # a quarter turn maps xx <-> yy and flips xy
        assert np.allclose([tau[0, 0, 0], tau[0, 1, 1], tau[0, 0, 1]], [-1.0, 3.0, -0.5])
    # first-order update: error ~ 1/n
    errs = [_quarter_turn(d, "euler", n)[0] for n in (50, 100, 200, 400)]
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(errs[-1] < 0.02) and np.allclose(rates, 1.0, atol=0.1), (errs, rates)
    assert _quarter_turn(d, "euler", 400)[1] < 0.02


@pytest.mark.parametrize("d", [2, 3])
def test_voigt_mandel(d):
    rng = np.random.default_rng(5)
    A, B = _rand_sym(rng, 4, d), _rand_sym(rng, 4, d)
    m = 3 if d == 2 else 6
    for kind in ("stress", "strain", "mandel"):
        v = T.tensor_to_voigt(A, kind)
        assert v.shape == (4, m)
        assert np.allclose(T.voigt_to_tensor(v, kind), A)
    assert np.allclose(
        np.einsum("ni,ni->n", T.tensor_to_mandel(A), T.tensor_to_mandel(B)),
        T.double_contraction(A, B),
    )
    assert np.allclose(
        np.einsum("ni,ni->n", T.tensor_to_voigt(A, "stress"), T.tensor_to_voigt(B, "strain")),
        T.double_contraction(A, B),
    )
    # isotropic stiffness C = lam I x I + 2 mu I_sym
    lam, mu = 1.7, 0.6
    eye = np.eye(d)
    C = lam * np.einsum("ij,kl->ijkl", eye, eye) + mu * (
        np.einsum("ik,jl->ijkl", eye, eye) + np.einsum("il,jk->ijkl", eye, eye)
    )
    C = np.broadcast_to(C, (4, d, d, d, d))
    CA = np.einsum("nijkl,nkl->nij", C, A)
    M = T.tensor4_to_mandel(C)
    assert np.allclose(M, M.transpose(0, 2, 1))
    assert np.allclose(np.einsum("nij,nj->ni", M, T.tensor_to_mandel(A)), T.tensor_to_mandel(CA))
    assert np.allclose(T.mandel_to_tensor4(M), C)
    V = T.tensor4_to_voigt(C)
    assert np.allclose(
        np.einsum("nij,nj->ni", V, T.tensor_to_voigt(A, "strain")), T.tensor_to_voigt(CA, "stress")
    )
    assert np.allclose(T.voigt_to_tensor4(V), C)
    assert np.isclose(V[0, -1, -1], mu) and np.isclose(M[0, -1, -1], 2 * mu)


def test_bad_shapes():
    with pytest.raises(ValueError, match="shape"):
        T.deviator(np.zeros((3, 4, 4)))
    with pytest.raises(ValueError, match="method"):
        T.jaumann_rotate(np.zeros((1, 2, 2)), np.zeros((1, 2, 2)), 1.0, "rk4")
    with pytest.raises(ValueError, match="length"):
        T.voigt_to_tensor(np.zeros((1, 4)))
