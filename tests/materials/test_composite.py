"""materials.composite: fields a scene pays for, dispatch by material index, the UFL
viscosity against the array viscosity at the particles, Rheology time stepping."""

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest
import ufl
from dolfinx import fem

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials import Material, Rheology, invariant_II, rotation_exponential

VISC = Material("mantle", eta=1e21, rho=3300.0)
VE = Material("slab", eta=1e23, rho=3350.0, mu=5e10)
VP = Material(
    "crust", eta=1e22, rho=2800.0, cohesion=2e7, friction=0.6, softening=0.5, eps_0=0.0, eps_1=1.0
)


def _swarm():
    return Swarm.fill(dolfinx.mesh.create_unit_square(MPI.COMM_WORLD, 4, 4), 4)


def _bytes(sw, names):
    return sum(sw.fields[k].nbytes for k in names)


@pytest.mark.parametrize(
    "materials, expect, bpp",
    [
        ([VISC], {"material", "eta_eff", "rho"}, 20),
        ([VISC, VE], {"material", "eta_eff", "rho", "tau_hat", "tau_e"}, 20 + 2 * 32),
        ([VISC, VP], {"material", "eta_eff", "rho", "plastic_strain"}, 28),
        ([VISC, VE, VP], {"material", "eta_eff", "rho", "tau_hat", "tau_e", "plastic_strain"}, 92),
    ],
)
def test_required_fields_and_bytes_per_particle(materials, expect, bpp):
    rh = Rheology(materials)
    req = rh.required_fields(2)
    assert set(req) == expect
    assert req["material"] == ((), np.dtype(np.int32))
    if "tau_hat" in req:
        assert req["tau_hat"][0] == (2, 2) and rh.required_fields(3)["tau_hat"][0] == (3, 3)
    sw = _swarm()
    before = set(sw.fields)
    rh.allocate(sw)
    added = set(sw.fields) - before
    assert added == expect
    n = sw.num_local
    if n:
        assert _bytes(sw, added) == bpp * n
    rh.allocate(sw)  # idempotent
    with pytest.raises(ValueError, match="shape"):
        sw2 = _swarm()
        sw2.add_field("eta_eff", (2,))
        rh.allocate(sw2)


def test_dispatch_by_material_index():
    rh = Rheology([VISC, VE, VP])
    sw = _swarm()
    sw.add_field("material", (), np.int32)
    sw.fields["material"][:] = sw.ids % 3
    f = rh.allocate(sw)
    m = sw.fields["material"]
    assert np.array_equal(f["rho"], np.array([3300.0, 3350.0, 2800.0])[m])
    n = sw.num_local
    D = np.zeros((n, 2, 2))
    D[:, 0, 1] = D[:, 1, 0] = 1e-15
    st = rh.update(f, D, None, np.full(n, 1e8), 1e10, dt_e=1e11)
    ee = f["eta_eff"]
    ve = 1e23 * 5e10 * 1e11 / (1e23 + 5e10 * 1e11)
    assert (
        np.allclose(ee[m == 0], 1e21)
        and np.allclose(ee[m == 1], ve)
        and np.allclose(ee[m == 2], 1e22)
    )
    assert np.all(f["tau_e"] == 0.0)  # no history yet
    assert st["n"] == n and st["n_yielding"] == 0
    f["material"][:1] = 7
    with pytest.raises(ValueError, match="material index out of range"):
        rh.update(f, D, None, np.full(n, 1e8), 1e10, dt_e=1e11)
    with pytest.raises(ValueError, match="dt_e"):
        Rheology([VE]).update(
            {"material": np.zeros(1, np.int32), "tau_hat": np.zeros((1, 2, 2))}, np.zeros((1, 2, 2))
        )
    with pytest.raises(ValueError, match="eta"):
        Material("bad", eta=-1.0)


def _problem(d):
    if d == 2:
        msh = dolfinx.mesh.create_unit_square(MPI.COMM_WORLD, 3, 3)
    else:
        msh = dolfinx.mesh.create_unit_cube(MPI.COMM_WORLD, 2, 2, 2)
    sw = Swarm.fill(msh, 4, seed=2)
    V = fem.functionspace(msh, ("Lagrange", 2, (d,)))
    u = fem.Function(V)
    if d == 2:
        u.interpolate(
            lambda x: np.stack(
                [np.sin(2 * x[1]) + x[0] ** 2, 0.5 * np.cos(3 * x[0]) - 2 * x[0] * x[1]]
            )
        )
    else:
        u.interpolate(
            lambda x: np.stack(
                [np.sin(2 * x[1]) + x[2] ** 2, np.cos(3 * x[0]) * x[2], x[0] * x[1] - x[2]]
            )
        )
    Q = fem.functionspace(msh, ("Lagrange", 1))
    p = fem.Function(Q)
    p.interpolate(lambda x: 4.0 * (x[0] - 0.3) + x[1])  # negative and positive
    return msh, sw, u, p


# non-dimensional: strain rates ~1, stresses ~1..10
MATS_ND = [
    Material("v", eta=1.0, rho=1.0),
    Material("ve", eta=3.0, rho=2.0, mu=2.0),
    Material(
        "vp",
        eta=5.0,
        rho=3.0,
        cohesion=1.5,
        friction=0.4,
        softening=0.3,
        eps_0=0.2,
        eps_1=0.8,
        tau_min=0.1,
    ),
    Material(
        "vep",
        eta=8.0,
        rho=4.0,
        mu=5.0,
        cohesion=2.0,
        friction=0.2,
        softening=0.5,
        friction_softening=0.5,
        eps_0=0.0,
        eps_1=0.5,
    ),
]


@pytest.mark.parametrize("integrator", ["moresi", "exponential"])
@pytest.mark.parametrize("d", [2, 3])
def test_ufl_viscosity_equals_array_viscosity(d, integrator):
    _msh, sw, u, p = _problem(d)
    rh = Rheology(MATS_ND, integrator=integrator)
    sw.add_field("material", (), np.int32)
    sw.fields["material"][:] = sw.ids % len(MATS_ND)
    f = rh.allocate(sw)
    rng = np.random.default_rng(sw.ids)
    n = sw.num_local
    B = rng.standard_normal((n, d, d))
    f["tau_hat"][:] = B + B.transpose(0, 2, 1)
    f["plastic_strain"][:] = rng.uniform(0, 1, n)
    dt_e, dt = 0.5, 0.2
    Du, Wu = ufl.sym(ufl.grad(u)), ufl.skew(ufl.grad(u))
    D, W, pp = sw.evaluate(Du), sw.evaluate(Wu), sw.evaluate(p)
    ev = rh.evaluate(f, D, pp, dt_e, W, dt)
    assert 0 < ev["yielding"].sum() < n or n == 0
    coeffs = {k: sw.ufl_field(k) for k in ("material", "tau_hat", "plastic_strain")}
    coeffs.update(p=p, W=Wu)
    eta_u = sw.evaluate(rh.ufl_viscosity(Du, coeffs, dt_e, dt))
    assert np.allclose(eta_u, ev["eta_eff"], rtol=1e-11, atol=0)
    tau_u = sw.evaluate(rh.ufl_stress(Du, coeffs, dt_e, dt))
    assert np.allclose(tau_u, ev["tau"], rtol=1e-10, atol=1e-12)


def test_ufl_derivative_matches_finite_difference():
    """ufl.derivative of eta_eff(D(u)) (the Newton tangent ingredient) agrees with a
    central difference of the array viscosity along a perturbation du."""
    d = 2
    _msh, sw, u, p = _problem(d)
    rh = Rheology([MATS_ND[2], MATS_ND[3]])
    sw.add_field("material", (), np.int32)
    sw.fields["material"][:] = sw.ids % 2
    f = rh.allocate(sw)
    n = sw.num_local
    rng = np.random.default_rng(sw.ids)
    B = rng.standard_normal((n, d, d))
    f["tau_hat"][:] = B + B.transpose(0, 2, 1)
    f["plastic_strain"][:] = rng.uniform(0, 1, n)
    du = fem.Function(u.function_space)
    du.interpolate(lambda x: np.stack([x[1] ** 2, np.sin(x[0])]))
    coeffs = {k: sw.ufl_field(k) for k in ("material", "tau_hat", "plastic_strain")}
    coeffs["p"] = p
    Du = ufl.sym(ufl.grad(u))
    deta = sw.evaluate(ufl.derivative(rh.ufl_viscosity(Du, coeffs, 0.5), u, du))
    D0, dD, pp = sw.evaluate(Du), sw.evaluate(ufl.sym(ufl.grad(du))), sw.evaluate(p)
    h = 1e-6
    fd = (
        rh.evaluate(f, D0 + h * dD, pp, 0.5)["eta_eff"]
        - rh.evaluate(f, D0 - h * dD, pp, 0.5)["eta_eff"]
    ) / (2 * h)
    assert np.all(np.isfinite(deta))
    if n:
        assert rh.evaluate(f, D0, pp, 0.5)["yielding"].sum() > n // 2
        # measured: max |difference| 4e-10 for max |d eta| 17 (serial)
        assert np.max(np.abs(deta - fd)) <= 1e-7 * max(np.max(np.abs(fd)), 1.0)


def test_rheology_maxwell_shear_matches_point_model():
    """Rheology.update/advance on swarm fields reproduce the Maxwell build-up with
    dt < dt_e (moving window), for every elastic particle, and leave the viscous ones alone."""
    sw = _swarm()
    rh = Rheology([Material("v", eta=1.0), Material("ve", eta=1.0, mu=1.0)])
    sw.add_field("material", (), np.int32)
    sw.fields["material"][:] = sw.ids % 2
    f = rh.allocate(sw)
    n = sw.num_local
    D = np.zeros((n, 2, 2))
    D[:, 0, 1] = D[:, 1, 0] = 0.5  # gdot = 1
    dt_e, dt = 0.02, 0.01
    for _ in range(500):  # t = 5
        rh.update(f, D, None, None, dt, dt_e)
        rh.advance(f, D, None, None, dt, dt_e)
    tau = 2 * f["eta_eff"] * D[:, 0, 1] + f["tau_e"][:, 0, 1]  # stress of step 500
    m = f["material"]
    a, r = 1 / (1 + dt_e), 1 - dt / (1 + dt_e)
    assert np.allclose(tau[m == 1], 1 - a * r**499, rtol=1e-12)
    assert np.allclose(tau[m == 1], 1 - np.exp(-5.0), rtol=1e-3)
    assert np.all(f["tau_hat"][m == 0] == 0) and np.allclose(tau[m == 0], 1.0)


@pytest.mark.parametrize("rotation, nsteps, tol", [("exact", 40, 1e-12), ("euler", 400, 2e-2)])
def test_rheology_prestressed_block_in_rigid_rotation(rotation, nsteps, tol):
    """D = 0, constant spin, (almost) purely elastic: after a quarter turn the history
    equals R tau0 R^T and its invariant is unchanged."""
    rh = Rheology([Material("rock", eta=1e300, mu=1.0)], rotation=rotation)
    n, omega = 3, 1.0
    tau0 = np.array([[2.0, 0.5], [0.5, -2.0]])
    f = {
        "material": np.zeros(n, np.int32),
        "eta_eff": np.zeros(n),
        "rho": np.zeros(n),
        "tau_e": np.zeros((n, 2, 2)),
    }
    f["tau_hat"] = np.broadcast_to(tau0, (n, 2, 2)).copy()
    W = np.zeros((n, 2, 2))
    W[:, 0, 1], W[:, 1, 0] = -omega, omega
    D = np.zeros((n, 2, 2))
    T_end = 0.5 * np.pi / omega
    dt = T_end / nsteps
    for _ in range(nsteps):
        rh.update(f, D, W, None, dt, dt_e=dt / 2)
        rh.advance(f, D, W, None, dt, dt_e=dt / 2)
    R = rotation_exponential(W, T_end)
    ref = R @ tau0 @ R.transpose(0, 2, 1)
    assert np.max(np.abs(f["tau_hat"] - ref)) / 2.0 < tol
    assert abs(invariant_II(f["tau_hat"])[0] / invariant_II(tau0[None])[0] - 1) < tol
