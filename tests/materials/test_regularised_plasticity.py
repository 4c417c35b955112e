"""materials.plasticity: the viscoplastic (Kelvin) regularisation and the harmonic law.

Derivatives against finite differences, the overstress law, the consistent tangent,
the UFL twin in :class:`Rheology`, and the guards.
"""

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest
import ufl
from dolfinx import fem

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials import Material, Rheology, invariant_II
from mpic_fenicsx.materials import plasticity as P


def _points(n=400, seed=3):
    rng = np.random.default_rng(seed)
    eta_ve = 10 ** rng.uniform(0, 3, n)
    e = 10 ** rng.uniform(-2, 1, n)
    ty = 10 ** rng.uniform(-1, 2, n)
    return eta_ve, e, ty


@pytest.mark.parametrize("law, eta_vp", [("cap", 0.0), ("cap", 3.0), ("harmonic", 0.0)])
def test_derivatives_match_finite_differences(law, eta_vp):
    eta_ve, e, ty = _points()
    de, dty = P.yield_viscosity_derivatives(eta_ve, e, ty, eta_vp, law=law)
    h = 1e-6
    fe = (
        P.yield_viscosity(eta_ve, e * (1 + h), ty, eta_vp, law)[0]
        - P.yield_viscosity(eta_ve, e * (1 - h), ty, eta_vp, law)[0]
    ) / (2 * h * e)
    ft = (
        P.yield_viscosity(eta_ve, e, ty * (1 + h), eta_vp, law)[0]
        - P.yield_viscosity(eta_ve, e, ty * (1 - h), eta_vp, law)[0]
    ) / (2 * h * ty)
    # away from the kink of the cap (trial stress within 1e-4 of the yield stress)
    far = np.abs(2 * eta_ve * e / ty - 1) > 1e-4
    assert far.sum() > 300
    y = P.yield_viscosity(eta_ve, e, ty, eta_vp, law)[1]
    assert 50 < y.sum() < 350  # both branches are exercised
    assert np.allclose(de[far], fe[far], rtol=1e-6, atol=1e-9 * np.abs(fe).max())
    assert np.allclose(dty[far], ft[far], rtol=1e-6, atol=1e-9 * np.abs(ft).max())
    if law == "cap":
        assert np.all(de[~y] == 0) and np.all(dty[~y] == 0)


def test_overstress_and_consistent_tangent():
    """Yielding: tau_II = tau_y + 2 eta_vp edot_p_II, continuity at the yield point, and
    d tau_II / d edot_II = 2 eta_ve eta_vp/(eta_ve + eta_vp) (0 without regularisation)."""
    eta_ve, e, ty = _points()
    evp = 0.3 * eta_ve
    eta, y = P.yield_viscosity(eta_ve, e, ty, evp)
    tau = 2 * eta * e
    ep = P.plastic_strain_rate(eta, eta_ve, e)
    assert y.sum() > 50
    assert np.allclose(tau[y], ty[y] + 2 * evp[y] * ep[y], rtol=1e-12)
    assert np.all(tau[y] > ty[y]) and np.array_equal(eta[~y], eta_ve[~y])
    de, _ = P.yield_viscosity_derivatives(eta_ve, e, ty, evp)
    dtau = 2 * (eta + e * de)
    assert np.allclose(dtau[y], 2 * eta_ve[y] * evp[y] / (eta_ve[y] + evp[y]), rtol=1e-12)
    de0, _ = P.yield_viscosity_derivatives(eta_ve, e, ty)
    eta0, _ = P.yield_viscosity(eta_ve, e, ty)
    assert np.allclose(2 * (eta0 + e * de0)[y], 0.0, atol=1e-12 * ty.max())
    # continuity: at the yield point the regularised branch equals eta_ve
    e_y = ty / (2 * eta_ve) * (1 + 1e-12)
    assert np.allclose(P.yield_viscosity(eta_ve, e_y, ty, evp)[0], eta_ve, rtol=1e-10)
    # eta_vp = 0 is bit-identical to the unregularised cap
    assert np.array_equal(eta0, np.where(2 * eta_ve * e > ty, ty / (2 * e), eta_ve))
    # the harmonic law: 1/eta = 1/eta_ve + 2 e/tau_y, below both
    eh, _ = P.yield_viscosity(eta_ve, e, ty, law="harmonic")
    assert np.allclose(1 / eh, 1 / eta_ve + 2 * e / ty, rtol=1e-13)
    assert np.all(eh <= np.minimum(eta_ve, ty / (2 * e)) * (1 + 1e-15))


def test_guards():
    with pytest.raises(ValueError, match="eta_vp"):
        P.yield_viscosity([1.0], [1.0], [1.0], eta_vp=-1.0)
    with pytest.raises(ValueError, match="law='plastic'"):
        P.yield_viscosity([1.0], [1.0], [1.0], law="plastic")
    with pytest.raises(ValueError, match="eta_vp"):
        P.yield_viscosity_derivatives([1.0], [1.0], [1.0], eta_vp=1.0, law="harmonic")
    with pytest.raises(ValueError, match="eta_vp=-2"):
        Material("m", eta=1.0, cohesion=1.0, eta_vp=-2.0)
    with pytest.raises(ValueError, match="yield_law='mohr'"):
        Material("m", eta=1.0, cohesion=1.0, yield_law="mohr")
    with pytest.raises(ValueError, match="eta_vp"):
        Material("m", eta=1.0, cohesion=1.0, eta_vp=1.0, yield_law="harmonic")
    with np.errstate(all="raise"):  # no 0/0 at zero strain rate or zero yield stress
        eta, y = P.yield_viscosity(
            [2.0, 2.0, 2.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], law="harmonic"
        )
    assert np.array_equal(eta, [2.0, 2.0, 0.0]) and np.array_equal(y, [False, False, True])


MATS = [
    Material(
        "vp_reg",
        eta=5.0,
        cohesion=1.5,
        friction=0.4,
        softening=0.3,
        eps_0=0.2,
        eps_1=0.8,
        eta_vp=2.0,
    ),
    Material("vep_reg", eta=8.0, mu=5.0, cohesion=2.0, friction=0.2, eta_vp=0.5),
    Material("harmonic", eta=6.0, cohesion=1.0, friction=0.5, yield_law="harmonic", eta_min=0.05),
]


def test_rheology_ufl_matches_arrays_and_finite_differences():
    """Rheology with regularised and harmonic materials: the UFL viscosity equals the
    array one at the particles, and ufl.derivative along du (and along dp, the pressure
    dependence of the yield stress) equals a central difference of the arrays."""
    msh = dolfinx.mesh.create_unit_square(MPI.COMM_WORLD, 3, 3)
    sw = Swarm.fill(msh, 6, seed=2)
    V = fem.functionspace(msh, ("Lagrange", 2, (2,)))
    u, du = fem.Function(V), fem.Function(V)
    u.interpolate(
        lambda x: np.stack([np.sin(2 * x[1]) + x[0] ** 2, 0.5 * np.cos(3 * x[0]) - 2 * x[0] * x[1]])
    )
    du.interpolate(lambda x: np.stack([x[1] ** 2, np.sin(x[0])]))
    Q = fem.functionspace(msh, ("Lagrange", 1))
    p, dp = fem.Function(Q), fem.Function(Q)
    p.interpolate(lambda x: 4.0 * (x[0] - 0.3) + x[1])
    dp.interpolate(lambda x: 1.0 + x[0] * x[1])
    rh = Rheology(MATS)
    sw.add_field("material", (), np.int32)
    sw.fields["material"][:] = sw.ids % len(MATS)
    f = rh.allocate(sw)
    n = sw.num_local
    rng = np.random.default_rng(sw.ids)
    B = rng.standard_normal((n, 2, 2))
    f["tau_hat"][:] = B + B.transpose(0, 2, 1)
    f["plastic_strain"][:] = rng.uniform(0, 1, n)
    dt_e = 0.5
    coeffs = {k: sw.ufl_field(k) for k in ("material", "tau_hat", "plastic_strain")}
    coeffs["p"] = p
    Du = ufl.sym(ufl.grad(u))
    eta_ufl = rh.ufl_viscosity(Du, coeffs, dt_e)
    D0, dD, p0, dpp = (
        sw.evaluate(Du),
        sw.evaluate(ufl.sym(ufl.grad(du))),
        sw.evaluate(p),
        sw.evaluate(dp),
    )
    ev = rh.evaluate(f, D0, p0, dt_e)
    ny = MPI.COMM_WORLD.allreduce(int(ev["yielding"].sum()))
    nt = MPI.COMM_WORLD.allreduce(n)
    assert 0.2 * nt < ny < nt  # both branches
    assert np.allclose(sw.evaluate(eta_ufl), ev["eta_eff"], rtol=1e-12, atol=0)
    tau = ev["tau"]
    # overstress of the regularised materials at yielding particles
    mat = f["material"]
    for i in (0, 1):
        sel = ev["yielding"] & (mat == i)
        ep = P.plastic_strain_rate(ev["eta_eff"][sel], ev["eta_ve"][sel], ev["edot_II"][sel])
        assert np.allclose(
            invariant_II(tau[sel]), ev["tau_y"][sel] + 2 * MATS[i].eta_vp * ep, rtol=1e-10
        )
    h = 1e-6
    for dirn, (dDh, dph) in {"u": (dD, 0 * dpp), "p": (0 * dD, dpp)}.items():
        fd = (
            rh.evaluate(f, D0 + h * dDh, p0 + h * dph, dt_e)["eta_eff"]
            - rh.evaluate(f, D0 - h * dDh, p0 - h * dph, dt_e)["eta_eff"]
        ) / (2 * h)
        target, dir_f = (u, du) if dirn == "u" else (p, dp)
        deta = sw.evaluate(ufl.derivative(eta_ufl, target, dir_f))
        assert np.allclose(deta, fd, rtol=1e-6, atol=1e-8 * max(np.abs(fd).max(initial=0), 1.0)), (
            dirn
        )
        if dirn == "p":
            assert (
                MPI.COMM_WORLD.allreduce(int(np.count_nonzero(np.abs(fd) > 1e-3)), op=MPI.SUM)
                > 0.1 * nt
            )
