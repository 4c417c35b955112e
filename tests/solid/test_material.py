"""Finite-strain J2 material: tangent, objectivity, elastic limit, bad input."""

import itertools

import numpy as np
import pytest
from j2_reference import integrate

from mpic_fenicsx.materials.hardening import LinearHardening, SwiftHardening, VoceHardening
from mpic_fenicsx.materials.j2 import J2Material, J2Phase, elastic_tangent, von_mises

E, NU = 200.0, 0.3


def _rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    W = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * W + (1 - np.cos(angle)) * W @ W


def _path(n=8, seed=0):
    rng = np.random.default_rng(seed)
    Fs = [np.eye(3)]
    for _ in range(n):
        Fs.append((np.eye(3) + 0.02 * rng.standard_normal((3, 3))) @ Fs[-1])
    return Fs


def _run(mat, Fs, phase=None, n=1):
    st = mat.initial_state(n)
    be, ep = st["be"], st["eps_p"]
    out = []
    for Fa, Fb in itertools.pairwise(Fs):
        f = np.tile(Fb @ np.linalg.inv(Fa), (n, 1, 1))
        r = mat.update(f, be, ep, phase)
        be, ep = r.be, r.eps_p
        out.append(r)
    return out


@pytest.mark.parametrize(
    "hardening",
    [
        LinearHardening(0.5, 3.0),
        VoceHardening(0.5, 0.9, 20.0, 0.5),
        SwiftHardening(0.5, 20.0, 0.2),
        0.5,
    ],
    ids=["linear", "voce", "swift", "perfect"],
)
def test_tangent_finite_differences(hardening):
    """c : l = L_v tau by central differences, plastic and elastic particles."""
    mat = J2Material(J2Phase(E, NU, hardening))
    rng = np.random.default_rng(1)
    n = 12
    f = np.eye(3) + 0.01 * rng.standard_normal((n, 3, 3))
    f[:3] = np.eye(3) + 1e-4 * rng.standard_normal((3, 3, 3))  # elastic
    f[3] = np.diag([1.02, 0.99, 0.99])  # repeated eigenvalues
    st = mat.initial_state(n)
    be_n = st["be"].copy()
    be_n[6:] = np.diag([1.01, 0.98, 1.0])  # a pre-stretched state
    ep_n = np.full(n, 0.01)
    r = mat.update(f, be_n, ep_n)
    assert r.yielded[3:].any() and not r.yielded[:3].any()
    h = 1e-6
    err = 0.0
    for _ in range(3):
        vel_grad = rng.standard_normal((n, 3, 3))
        rp = mat.update((np.eye(3) + h * vel_grad) @ f, be_n, ep_n, tangent=False)
        rm = mat.update((np.eye(3) - h * vel_grad) @ f, be_n, ep_n, tangent=False)
        lie = (rp.tau - rm.tau) / (2 * h) - vel_grad @ r.tau - r.tau @ np.swapaxes(vel_grad, 1, 2)
        pred = np.einsum("pijkl,pkl->pij", r.tangent, vel_grad)
        err = max(err, np.abs(lie - pred).max() / np.abs(pred).max())
    assert err < 1e-6
    # minor symmetries (the skew part of l does not load)
    c = r.tangent
    assert np.abs(c - c.transpose(0, 2, 1, 3, 4)).max() < 1e-9 * np.abs(c).max()
    assert np.abs(c - c.transpose(0, 1, 2, 4, 3)).max() < 1e-9 * np.abs(c).max()


def test_against_pointwise_reference():
    mat = J2Material(J2Phase(E, NU, LinearHardening(0.4, 2.0)))
    Fs = _path(10)
    ref = integrate(Fs, E, NU, 0.4, 2.0)
    res = _run(mat, Fs)
    for k, (r, (sig, ep)) in enumerate(zip(res, ref)):
        J = np.linalg.det(Fs[k + 1])
        assert np.abs(r.tau[0] / J - sig).max() <= 1e-10 * np.abs(sig).max()
        assert abs(r.eps_p[0] - ep) <= 1e-10 * max(ep, 1e-3)
    assert ref[-1][1] > 0.02


def test_objectivity():
    """F* = Q(t) F: tau* = Q tau Q^T, equal plastic strain and invariants."""
    mat = J2Material(J2Phase(E, NU, VoceHardening(0.5, 0.8, 10.0)))
    Fs = _path(8, seed=3)
    Qs = [_rot([1, 2, 0.5], 0.4 * k) for k in range(len(Fs))]
    Fs_r = [Q @ F for Q, F in zip(Qs, Fs)]
    a = _run(mat, Fs)
    b = _run(mat, Fs_r)
    for k, (ra, rb) in enumerate(zip(a, b)):
        Q = Qs[k + 1]
        s = np.abs(ra.tau).max()
        assert np.abs(Q @ ra.tau[0] @ Q.T - rb.tau[0]).max() < 1e-12 * s
        assert abs(ra.eps_p[0] - rb.eps_p[0]) < 1e-13
        assert abs(np.trace(ra.tau[0]) - np.trace(rb.tau[0])) < 1e-12 * s
        assert abs(von_mises(ra.tau)[0] - von_mises(rb.tau)[0]) < 1e-12 * s
    assert a[-1].eps_p[0] > 0


def test_elastic_limit():
    """Huge yield stress: small strain -> linear elasticity; tangent = elastic."""
    ph = J2Phase(E, NU, 1e12)
    mat = J2Material(ph)
    st = mat.initial_state(1)
    r0 = mat.update(np.eye(3)[None], st["be"], st["eps_p"])
    C = elastic_tangent(ph.K, ph.G)
    assert np.abs(r0.tangent[0] - C).max() < 1e-12 * E
    H = np.random.default_rng(4).standard_normal((3, 3)) * 1e-7
    r = mat.update((np.eye(3) + H)[None], st["be"], st["eps_p"])
    lin = np.einsum("ijkl,kl->ij", C, 0.5 * (H + H.T))
    assert np.abs(r.tau[0] - lin).max() < 1e-5 * np.abs(lin).max()
    assert not r.yielded.any()


def test_phases():
    """Two phases in one call equal two single-phase calls."""
    p0 = J2Phase(E, NU, LinearHardening(0.3, 1.0))
    p1 = J2Phase(3 * E, 0.2, SwiftHardening(0.9, 10.0, 0.3))
    mat = J2Material([p0, p1])
    rng = np.random.default_rng(5)
    f = np.eye(3) + 0.02 * rng.standard_normal((6, 3, 3))
    phase = np.array([0, 1, 1, 0, 1, 0], dtype=np.int32)
    st = mat.initial_state(6)
    r = mat.update(f, st["be"], st["eps_p"], phase)
    for k, p in enumerate((p0, p1)):
        m = phase == k
        rk = J2Material(p).update(f[m], st["be"][m], st["eps_p"][m])
        assert np.allclose(r.tau[m], rk.tau, rtol=0, atol=1e-14 * 3 * E)
        assert np.allclose(r.tangent[m], rk.tangent, rtol=0, atol=1e-12 * 3 * E)
    with pytest.raises(ValueError, match="material index 2"):
        mat.update(f, st["be"], st["eps_p"], np.full(6, 2))


def test_hardening_laws():
    e = np.linspace(0, 0.5, 7)
    for h in (
        LinearHardening(0.5, 3.0),
        VoceHardening(0.5, 0.9, 20.0, 0.5),
        SwiftHardening(0.5, 93.0, 0.21),
    ):
        d_fd = (h.value(e + 1e-7) - h.value(e - 1e-7)) / 2e-7
        assert np.allclose(h.derivative(e + 0 * 1e-7), d_fd, rtol=1e-6)
        assert h.value(0.0) == pytest.approx(0.5)
    sw = SwiftHardening(500.0, 93.0, 0.21)
    assert sw.value(0.1) == pytest.approx(500.0 * (1 + 9.3) ** 0.21)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: J2Phase(E, NU, LinearHardening(0.0, 1.0)), "sigma_y0=0.0"),
        (lambda: J2Phase(E, NU, -2.0), "sigma_y0=-2.0"),
        (lambda: J2Phase(E, 0.5, 1.0), "nu=0.5"),
        (lambda: J2Phase(E, -1.0, 1.0), "nu=-1.0"),
        (lambda: J2Phase(E, 0.7, 1.0), "nu=0.7"),
        (lambda: J2Phase(-1.0, NU, 1.0), "E=-1.0"),
        (lambda: J2Phase(E, NU, LinearHardening(1.0, -3 * E)), "-600"),
        (lambda: J2Phase(E, NU, VoceHardening(1.0, 0.5, 1e4)), "-5000"),
        (lambda: SwiftHardening(1.0, -2.0, 0.2), "H=-2.0"),
        (lambda: VoceHardening(1.0, -0.5, 2.0), "sigma_inf=-0.5"),
    ],
)
def test_bad_input(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_softening_above_limit_is_accepted():
    ph = J2Phase(E, NU, LinearHardening(1.0, -0.5 * E))
    assert ph.hardening.H == -0.5 * E


def test_compiled_kernel_equals_numpy_path():
    """Linear hardening (two phases, one perfect) takes the compiled kernel: equal to
    the numpy path to round-off along a random plastic path, repeated eigenvalues
    (virgin state, uniaxial stretch) included; a singular f raises in both."""
    phases = [J2Phase(E, NU, LinearHardening(0.5, 3.0)), J2Phase(2 * E, 0.25, 0.8)]
    fast, slow = J2Material(phases), J2Material(phases, compiled=False)
    assert fast.compiled and not slow.compiled
    assert not J2Material(J2Phase(E, NU, VoceHardening(0.5, 0.9, 20.0))).compiled
    rng = np.random.default_rng(11)
    n = 40
    phase = (rng.random(n) < 0.5).astype(np.int32)
    st = fast.initial_state(n)
    be, ep = st["be"], st["eps_p"]
    for step in range(6):
        f = np.eye(3) + 0.01 * rng.standard_normal((n, 3, 3))
        f[:3] = np.eye(3)
        f[3:6] = np.diag([1.01, 0.995, 0.995])
        a, b = fast.update(f, be, ep, phase), slow.update(f, be, ep, phase)
        for k in ("tau", "be", "eps_p", "dgamma"):
            assert np.allclose(
                getattr(a, k),
                getattr(b, k),
                rtol=0,
                atol=1e-13 * max(1.0, np.abs(getattr(b, k)).max()),
            ), k
        assert np.array_equal(a.yielded, b.yielded)
        assert np.abs(a.tangent - b.tangent).max() <= 1e-12 * 3 * E
        be, ep = b.be, b.eps_p
    assert b.yielded.sum() > n // 2
    inv = np.zeros((n, 3, 3))
    for m in (fast, slow):
        with pytest.raises(FloatingPointError, match="positive definite"):
            m.update(inv, be, ep, phase)


@pytest.mark.parametrize("d", [2, 3])
def test_in_plane_tangent_and_incremental_update_are_the_full_path(d):
    """The in-plane tangent block (tangent_dim=2, compiled and numpy) is the slice of the
    full tangent, bit for bit (compiled); update_incremental is f = I + g, update, then
    F_n+1 = f F_n, sigma = tau/J and c/J (to round-off of the determinant and product),
    on a plastic path of two phases, also into the arrays of an earlier result; an
    inverted particle gives None, a bad tangent_dim or mismatched out arrays a ValueError,
    a non-compiled material a RuntimeError."""
    phases = [J2Phase(E, NU, LinearHardening(0.5, 3.0)), J2Phase(2 * E, 0.25, 0.8)]
    fast, slow = J2Material(phases), J2Material(phases, compiled=False)
    assert fast.incremental and not slow.incremental
    rng = np.random.default_rng(5)
    n = 30
    phase = (rng.random(n) < 0.5).astype(np.int32)
    g = 0.01 * rng.standard_normal((n, d, d))
    Fn = np.eye(3) + 0.05 * rng.standard_normal((n, 3, 3))
    if d == 2:
        Fn[:, 2, :2] = Fn[:, :2, 2] = 0.0
        Fn[:, 2, 2] = 1.0
    f = np.tile(np.eye(3), (n, 1, 1))
    f[:, :d, :d] += g
    st = fast.initial_state(n)
    be, ep = st["be"], np.abs(0.002 * rng.standard_normal(n))
    full = fast.update(f, be, ep, phase)
    assert full.yielded.sum() > n // 3
    if d == 2:
        blk = fast.update(f, be, ep, phase, tangent_dim=2)
        assert blk.tangent.shape == (n, 2, 2, 2, 2)
        assert np.array_equal(blk.tangent, full.tangent[:, :2, :2, :2, :2])
        ref = slow.update(f, be, ep, phase, tangent_dim=2).tangent
        assert np.abs(blk.tangent - ref).max() <= 1e-12 * 3 * E
    res, Fn1, sigma, cd = fast.update_incremental(g, Fn, be, ep, phase)
    for k in ("tau", "be", "eps_p", "dgamma", "yielded"):
        assert np.array_equal(getattr(res, k), getattr(full, k)), k
    assert np.array_equal(res.tangent, full.tangent[:, :d, :d, :d, :d])
    F1 = f @ Fn
    J = np.linalg.det(F1)
    assert np.allclose(Fn1, F1, rtol=0, atol=1e-15)
    assert np.allclose(sigma, full.tau / J[:, None, None], rtol=1e-14, atol=0)
    c_ref = full.tangent[:, :d, :d, :d, :d] / J[:, None, None, None, None]
    assert np.allclose(cd, c_ref, rtol=1e-14, atol=1e-14 * E)
    again = fast.update_incremental(2 * g, Fn, be, ep, phase, out=(res, Fn1, sigma, cd))
    assert again[2] is sigma  # written into the arrays of the first result
    fresh = fast.update_incremental(2 * g, Fn, be, ep, phase)
    for x, y in zip(again[0].__dict__.values(), fresh[0].__dict__.values(), strict=True):
        assert np.array_equal(x, y)
    assert all(np.array_equal(x, y) for x, y in zip(again[1:], fresh[1:], strict=True))
    with pytest.raises(ValueError, match="incremental_buffers"):
        fast.update_incremental(g[:5], Fn[:5], be[:5], ep[:5], phase[:5], out=fresh)
    flip = Fn.copy()
    flip[3, 0] *= -1.0  # det F_n < 0: J <= 0 at that particle
    assert fast.update_incremental(g, flip, be, ep, phase) is None
    with pytest.raises(ValueError, match="tangent_dim"):
        fast.update(f, be, ep, phase, tangent_dim=4)
    with pytest.raises(RuntimeError, match="compiled"):
        slow.update_incremental(g, Fn, be, ep, phase)
