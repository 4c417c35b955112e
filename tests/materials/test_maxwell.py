"""materials.maxwell: Maxwell material point under simple shear (build-up, relaxation),
the elastic time step sweep and the Gerya / ASPECT stress build-up numbers."""

import numpy as np
import pytest

from mpic_fenicsx.materials import maxwell as M

YEAR = 365.25 * 24 * 3600.0


def _simple_shear(gdot):
    """D with D_xy = D_yx = gdot/2 (velocity u = (gdot y, 0)), and its spin W."""
    D = np.zeros((1, 2, 2))
    D[0, 0, 1] = D[0, 1, 0] = 0.5 * gdot
    W = np.zeros((1, 2, 2))
    W[0, 0, 1], W[0, 1, 0] = 0.5 * gdot, -0.5 * gdot
    return D, W


def integrate(eta, mu, dt_e, dt, gdot, nsteps, tau_hat=None, W=False):
    """March the point: tau_n = 2 eta_eff D + (eta_eff/(mu dt_e)) tau_hat_{n-1};
    tau_hat_n = (1 - dt/dt_e) tau_hat_{n-1} + dt/dt_e tau_n.  Returns tau_xy per step
    (step n at t = n dt) and the final history."""
    D, Wt = _simple_shear(gdot)
    th = np.zeros((1, 2, 2)) if tau_hat is None else tau_hat
    ee = M.effective_viscosity(np.array([eta]), mu, dt_e)
    out = np.empty(nsteps)
    for k in range(nsteps):
        tau = M.maxwell_stress(ee, D, M.history_stress_term(ee, mu, dt_e, th))
        th = M.update_history(th, tau, Wt if W else None, dt, dt_e)
        out[k] = tau[0, 0, 1]
    return out, th


def discrete_buildup(eta, mu, dt_e, dt, gdot, n):
    """Closed form of the scheme for constant D: tau_n = eta gdot (1 - a r^(n-1))."""
    a = eta / (eta + mu * dt_e)
    r = 1.0 - mu * dt / (eta + mu * dt_e)
    return eta * gdot * (1.0 - a * r ** (n - 1.0))


def test_limits():
    eta, mu = 1e21, 3e10
    tM = eta / mu
    # mu dt_e / eta >> 1: viscous
    assert np.isclose(M.effective_viscosity(eta, mu, 1e8 * tM), eta, rtol=1e-7)
    assert M.history_coefficient(M.effective_viscosity(eta, mu, 1e8 * tM), mu, 1e8 * tM) < 1e-7
    # mu dt_e / eta << 1: elastic, eta_eff = mu dt_e, tau = tau_hat + 2 mu dt_e D
    dte = 1e-8 * tM
    assert np.isclose(M.effective_viscosity(eta, mu, dte), mu * dte, rtol=1e-7)
    assert np.isclose(
        M.history_coefficient(M.effective_viscosity(eta, mu, dte), mu, dte), 1.0, rtol=1e-7
    )
    # no elasticity
    assert M.effective_viscosity(eta, np.inf, 1.0) == eta
    assert M.history_coefficient(eta, np.inf, 1.0) == 0.0
    assert M.history_weight(1.0, 4.0) == 0.25 and M.history_weight(8.0, 4.0) == 1.0
    assert np.isclose(M.elastic_time_step(eta, mu, 0.01), 0.01 * tM)
    assert np.isclose(M.discrete_relaxation_time(eta, mu, 0.01 * tM), 1.01 * tM)
    with pytest.raises(ValueError, match="dt_e"):
        M.effective_viscosity(eta, mu, 0.0)
    with pytest.raises(ValueError, match="mu"):
        M.effective_viscosity(eta, -1.0, 1.0)


# s = mu dt_e / eta -> (relative error of tau_xy at t = 5 eta/mu) measured with
# dt = min(dt_e, eta/(200 mu)).  The scheme is first order in s: it relaxes with
# eta/mu + dt_e.  1 % holds for s <= 0.3 (elasticity resolved) and s >= 100 (viscous
# limit: stress ~ 2 eta D from the first step), not in between.
SWEEP = np.logspace(-4, 4, 9)


@pytest.mark.parametrize("s", SWEEP)
def test_buildup_sweep(s):
    eta, mu, gdot = 1.0, 1.0, 1.0
    tM = eta / mu
    dt_e = s * tM
    n = round(5 * tM / min(dt_e, tM / 200))
    dt = 5 * tM / n
    tau, _ = integrate(eta, mu, dt_e, dt, gdot, n)
    exact = eta * gdot * (1 - np.exp(-mu * dt * np.arange(1, n + 1) / eta))
    # the implementation is the scheme (closed form to round-off)
    assert np.allclose(
        tau, discrete_buildup(eta, mu, dt_e, dt, gdot, np.arange(1, n + 1)), rtol=1e-10, atol=0
    )
    err5 = abs(tau[-1] / exact[-1] - 1)
    if s <= 0.1 or s >= 100:
        assert err5 < 0.01, err5
    else:
        assert err5 < 0.06, err5  # measured up to 5.1 % at s = 10 (see docs/elastic_time_step.md)
    if s <= 1e-2:
        # the transient itself (at t = eta/mu) within ~1.6 s
        i1 = round(tM / dt) - 1
        assert abs(tau[i1] / exact[i1] - 1) < 1.6 * s + 1e-6
    if s >= 100:
        # viscous limit: 2 eta D (to 1/s) from the first step
        assert abs(tau[0] / (eta * gdot) - 1) < 1.0 / s


@pytest.mark.parametrize("s", [1e-3, 1e-2])
def test_relaxation(s):
    """Build up to 5 eta/mu, stop shearing, watch tau_xy decay ~ exp(-mu t/eta).

    Discrete: the first D = 0 step drops tau by a = eta/(eta + mu dt_e), then the decay
    factor is r = 1 - mu dt/(eta + mu dt_e) per step (rate mu/(eta + mu dt_e)): the
    relative error vs exp(-mu t/eta) stays below ~ s (1 + mu t/eta)."""
    eta, mu, gdot = 2.0, 4.0, 3.0
    tM = eta / mu
    dt_e = s * tM
    dt = min(dt_e, tM / 200)
    nb = round(5 * tM / dt)
    tau_b, th = integrate(eta, mu, dt_e, dt, gdot, nb)
    nr = min(round(3 * tM / dt), 3000)
    tau_r, _ = integrate(eta, mu, dt_e, dt, 0.0, nr, tau_hat=th)
    t = dt * np.arange(1, nr + 1)
    exact = tau_b[-1] * np.exp(-mu * t / eta)
    rel = np.abs(tau_r / exact - 1)
    assert np.all(rel < s * (1 + mu * t / eta) * 1.05 + 1e-9), rel.max()
    # exact discrete decay factor
    ratio = tau_r[1:] / tau_r[:-1]
    assert np.allclose(ratio, 1 - mu * dt / (eta + mu * dt_e), rtol=1e-12)
    assert np.isclose(tau_r[0] / th[0, 0, 1], eta / (eta + mu * dt_e), rtol=1e-12)


def test_gerya_aspect_buildup():
    """eta = 1e22 Pa s, mu = 1e10 Pa, edot_xy = 1e-14 1/s: tau_xy = 2 eta edot (1 - exp(-mu t/eta))
    = 199.9 MPa at 250 kyr (Maxwell time 31.7 kyr).  Here sigma_xy = tau_xy = 2 eta D_xy
    with D_xy = edot (gdot = 2 edot)."""
    eta, mu, edot = 1e22, 1e10, 1e-14
    assert np.isclose(eta / mu / (1e3 * YEAR), 31.69, atol=0.01)
    t_end = 250e3 * YEAR
    dt_e = 500 * YEAR  # s = 0.0158
    dt = 250 * YEAR
    n = round(t_end / dt)
    tau, _ = integrate(eta, mu, dt_e, dt, 2 * edot, n)
    exact = 2 * eta * edot * (1 - np.exp(-mu * t_end / eta))
    assert np.isclose(exact / 1e6, 199.925, atol=1e-3)
    assert abs(tau[-1] - exact) / 1e6 < 0.01  # within 0.01 MPa
    assert np.isclose(tau[-1] / 1e6, 199.9, atol=0.05)


def test_history_rotation_in_shear_is_small_and_objective():
    """With rotation (W of simple shear) the shear stress still builds up to eta gdot
    (Weissenberg number eta gdot/mu << 1) and the history stays symmetric and traceless."""
    eta, mu, gdot = 1.0, 1000.0, 1.0  # Wi = 1e-3
    tM = eta / mu
    dt_e = 0.01 * tM
    tau, th = integrate(eta, mu, dt_e, dt_e / 2, gdot, 2000, W=True)
    assert abs(tau[-1] / (eta * gdot) - 1) < 1e-3
    assert np.allclose(th, th.transpose(0, 2, 1)) and abs(np.trace(th[0])) < 1e-12


# ------------------------------------------------------- exponential integrator
def _rheology_point(eta, mu, dt_e, dt, gdot, nsteps, integrator, tau_hat=None):
    """One particle of a Maxwell material in simple shear through Rheology.update/advance."""
    from mpic_fenicsx.materials.composite import Material, Rheology

    rh = Rheology([Material("m", eta=eta, mu=mu)], integrator=integrator)
    fields = {
        "material": np.zeros(1, dtype=np.int32),
        "eta_eff": np.zeros(1),
        "tau_e": np.zeros((1, 2, 2)),
        "tau_hat": np.zeros((1, 2, 2)) if tau_hat is None else tau_hat.copy(),
        "tau": np.zeros((1, 2, 2)),
    }
    D = np.array([[[0.0, gdot / 2], [gdot / 2, 0.0]]])
    out = []
    for _ in range(nsteps):
        rh.update(fields, D, None, None, dt, dt_e)
        rh.advance(fields, D, None, None, dt, dt_e)
        out.append(fields["tau"][0, 0, 1])
    return np.array(out), fields["tau_hat"]


@pytest.mark.parametrize("s", [1e-4, 1e-2, 1.0, 3.0, 10.0, 1e2, 1e4])
def test_exponential_buildup_and_relaxation_within_1_percent(s):
    """integrator='exponential': build-up tau_xy = eta gdot (1 - exp(-mu t/eta)) and the
    relaxation after the shear stops match the analytic curves at every step to 1e-9 for
    mu dt_e/eta from 1e-4 to 1e4, with dt = min(dt_e, t_M/200) as in test_buildup_sweep,
    up to t = 5 eta/mu (at most 5000 steps: 0.5 eta/mu for mu dt_e/eta = 1e-4); the Moresi
    scheme is up to 5 % off there."""
    eta, mu, gdot = 1e3, 1e2, 1.0
    tM = eta / mu
    dt_e = s * tM
    dt = min(dt_e, tM / 200)
    n = min(round(5 * tM / dt), 5000)
    dt = min(5 * tM / n, dt)
    tau, th = _rheology_point(eta, mu, dt_e, dt, gdot, n, "exponential")
    exact = eta * gdot * (1 - np.exp(-mu * dt * np.arange(1, n + 1) / eta))
    assert abs(tau[-1] / exact[-1] - 1) < 1e-10
    assert np.allclose(tau, exact, rtol=1e-9, atol=0)
    moresi, _ = _rheology_point(eta, mu, dt_e, dt, gdot, n, "moresi")
    if 0.3 < s < 100:
        assert abs(moresi[-1] / exact[-1] - 1) > 0.01  # the first-order lag the option removes
    nr = round(3 * tM / dt)
    tau_r, _ = _rheology_point(eta, mu, dt_e, dt, 0.0, nr, "exponential", tau_hat=th)
    t = dt * np.arange(1, nr + 1)
    assert np.allclose(tau_r, tau[-1] * np.exp(-mu * t / eta), rtol=1e-9, atol=1e-12 * eta)


def test_exponential_limits():
    """Viscous (dt >> t_M: eta_eff = eta, no history) and elastic (dt << t_M: eta_eff ->
    mu dt) limits; bad input."""
    from mpic_fenicsx.materials.composite import Material, Rheology

    rh = Rheology([Material("m", eta=1e3, mu=1.0)], integrator="exponential")
    mat = np.zeros(1, dtype=np.int32)
    assert np.isinf(rh.elastic_step(mat, 1.0, 1e6))  # expm1 overflow -> viscous
    fields = {"material": mat, "tau_hat": np.zeros((1, 2, 2))}
    D = np.zeros((1, 2, 2))
    ev = rh.evaluate(fields, D, None, 1.0, None, 1e6)
    assert ev["eta_eff"][0] == 1e3 and np.all(ev["tau_e"] == 0)
    ev = rh.evaluate(fields, D, None, 1.0, None, 1e-6)
    assert np.isclose(ev["eta_eff"][0], 1.0 * 1e-6, rtol=1e-8)
    with pytest.raises(ValueError, match="integrator"):
        Rheology([Material("m", eta=1.0, mu=1.0)], integrator="rk4")
    with pytest.raises(ValueError, match="dt"):
        rh.evaluate(fields, D, None, 1.0, None, None)
