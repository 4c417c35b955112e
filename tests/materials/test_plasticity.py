"""materials.plasticity: yield cap (tau_II <= tau_y everywhere), softening law, guards."""

import numpy as np
import pytest

from mpic_fenicsx.materials import Material, Rheology, invariant_II
from mpic_fenicsx.materials import plasticity as P


def test_softening_curve_exact():
    eps = np.array([-1.0, 0.0, 0.1, 0.2, 0.35, 0.5, 0.6, 2.0])
    C = P.softened(50.0, 0.2, eps, 0.1, 0.6)
    s = np.clip((eps - 0.1) / 0.5, 0, 1)
    assert np.array_equal(C, 50.0 * (1 - 0.2 * s))
    assert C[0] == C[1] == C[2] == 50.0 and C[-1] == C[-2] == 40.0
    assert np.isclose(C[4], 45.0)
    # step softening (eps_0 == eps_1)
    assert np.array_equal(
        P.softened(10.0, 1.0, np.array([0.0, 0.5, 1.0]), 0.5, 0.5), [10.0, 0.0, 0.0]
    )
    assert np.array_equal(P.softening_fraction(eps, 0.1, 0.6), s)
    with pytest.raises(ValueError, match="eps_0"):
        P.softening_fraction(eps, 1.0, 0.5)


def test_yield_stress_guards():
    ty = P.yield_stress(
        [10.0, 10.0, -5.0, 10.0],
        [0.5, 0.5, 0.0, 0.5],
        [4.0, -100.0, 0.0, -100.0],
        [0.0, 0.0, 0.0, 2.0],
    )
    assert np.array_equal(ty, [12.0, 0.0, 0.0, 2.0])  # friction, tension floor, C >= 0, tau_min
    with pytest.raises(ValueError, match="pressure"):
        P.yield_stress([1.0], [0.3], None)
    c, f = P.drucker_prager_from_angle(10.0, 30.0)
    assert np.isclose(c, 10 * np.cos(np.pi / 6)) and np.isclose(f, 0.5)


def test_yield_viscosity_zero_strain_rate():
    with np.errstate(all="raise"):
        eta, y = P.yield_viscosity(
            np.array([1.0, 1.0, 1.0]), np.array([0.0, 0.0, 2.0]), np.array([1.0, 0.0, 1.0])
        )
    assert np.array_equal(eta, [1.0, 1.0, 0.25]) and np.array_equal(y, [False, False, True])
    assert np.array_equal(
        P.plastic_strain_rate(eta, [1.0, 1.0, 1.0], [0.0, 0.0, 2.0]), [0.0, 0.0, 1.5]
    )


def _random_state(rng, n, d):
    A = rng.standard_normal((n, d, d)) * np.exp(rng.uniform(-3, 3, (n, 1, 1)))
    D = 0.5 * (A + A.transpose(0, 2, 1))
    D -= np.trace(D, axis1=1, axis2=2)[:, None, None] / d * np.eye(d)  # incompressible
    B = rng.standard_normal((n, d, d)) * 20
    tau_hat = 0.5 * (B + B.transpose(0, 2, 1))
    tau_hat -= np.trace(tau_hat, axis1=1, axis2=2)[:, None, None] / d * np.eye(d)
    return D, tau_hat


MATS = [
    Material("viscous", eta=5.0, rho=1.0),
    Material("vonmises", eta=100.0, rho=2.0, cohesion=30.0),
    Material(
        "dp_soft",
        eta=100.0,
        rho=3.0,
        cohesion=50.0,
        friction=0.3,
        softening=0.2,
        eps_0=0.0,
        eps_1=0.5,
        tau_min=1.0,
    ),
    Material(
        "vep_soft",
        eta=100.0,
        rho=4.0,
        mu=1e3,
        cohesion=50.0,
        friction=0.6,
        softening=0.5,
        friction_softening=0.5,
        eps_0=0.1,
        eps_1=0.3,
    ),
    Material("ve", eta=10.0, rho=5.0, mu=100.0),
]


@pytest.mark.parametrize("d", [2, 3])
def test_stress_below_yield_everywhere(d):
    rng = np.random.default_rng(11 + d)
    n = 4000
    rh = Rheology(MATS)
    mat = rng.integers(0, len(MATS), n).astype(np.int32)
    D, tau_hat = _random_state(rng, n, d)
    D[:20] = 0.0  # zero strain rate
    eps = rng.uniform(0, 1, n)
    p = rng.uniform(-200, 200, n)
    fields = {"material": mat, "tau_hat": tau_hat, "plastic_strain": eps}
    with np.errstate(all="raise"):
        ev = rh.evaluate(fields, D, p, dt_e=0.05)
    tau = ev["tau"]
    assert np.all(np.isfinite(tau)) and np.all(np.isfinite(ev["eta_eff"]))
    tII = invariant_II(tau)
    plastic = np.isin(mat, [1, 2, 3])
    # expected yield stress from the softening law
    C0 = np.array([0, 30, 50, 50, 0.0])[mat]
    soft = np.array([0, 0, 0.2, 0.5, 0])[mat]
    e0, e1 = np.array([0, 0, 0, 0.1, 0])[mat], np.array([1, 1, 0.5, 0.3, 1.0])[mat]
    mf = np.array([0, 0, 0.3, 0.6, 0])[mat] * (
        1 - np.array([0, 0, 0, 0.5, 0])[mat] * np.clip((eps - e0) / (e1 - e0), 0, 1)
    )
    C = C0 * (1 - soft * np.clip((eps - e0) / (e1 - e0), 0, 1))
    ty = np.maximum(C + mf * p, np.array([0, 0, 1.0, 0, 0])[mat])
    assert np.allclose(ev["tau_y"][plastic], ty[plastic], rtol=1e-14, atol=0)
    assert np.all(tII[plastic] <= ty[plastic] * (1 + 1e-6) + 1e-300)
    y = ev["yielding"]
    assert y.sum() > n // 10 and not y[~plastic].any()
    assert np.allclose(tII[y], ty[y], rtol=1e-6)  # on the yield surface where yielding
    # unyielded particles keep the viscoelastic viscosity
    assert np.array_equal(ev["eta_eff"][~y], ev["eta_ve"][~y])
    # zero strain rate: finite, not yielding (tau_y > 0 there or trial ~ 0)
    assert np.all(np.isfinite(ev["eta_eff"][:20]))


def test_plastic_strain_accumulates_in_simple_shear():
    """von Mises, viscous-plastic, constant simple shear gdot: edot_II = gdot/2,
    tau_II = C, edot_p = edot_II - C/(2 eta); eps_p = t edot_p after n steps."""
    rh = Rheology([Material("vm", eta=10.0, cohesion=2.0, softening=0.5, eps_0=10.0, eps_1=20.0)])
    n = 3
    fields = {
        "material": np.zeros(n, np.int32),
        "eta_eff": np.zeros(n),
        "rho": np.zeros(n),
        "plastic_strain": np.zeros(n),
    }
    gdot = np.array([0.0, 0.1, 1.0])  # 2 eta edot_II = 0, 1, 10  vs  C = 2
    D = np.zeros((n, 2, 2))
    D[:, 0, 1] = D[:, 1, 0] = gdot / 2
    dt = 0.5
    for _ in range(4):
        st = rh.update(fields, D, None, None, dt)
        rh.advance(fields, D, None, None, dt)
    edp = np.maximum(gdot / 2 - 2.0 / (2 * 10.0), 0)
    assert np.allclose(fields["plastic_strain"], 4 * dt * edp, rtol=1e-12, atol=1e-300)
    assert st["n_yielding"] == 1 and np.isclose(st["tau_II_max"], 2.0)
    assert np.isclose(fields["eta_eff"][2], 2.0 / (2 * 0.5)) and fields["eta_eff"][0] == 10.0
