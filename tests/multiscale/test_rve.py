"""RVE: one-phase exactness, tangent vs central differences, BC bounds, objectivity,
phase layouts and bad input.  RVEs live on MPI.COMM_SELF, so every rank runs the same
tiny problems (serial and under mpiexec)."""

import numpy as np
import pytest

from mpic_fenicsx.materials.j2 import J2Material, J2Phase, SwiftHardening
from mpic_fenicsx.multiscale import (
    DP_FRACTIONS,
    RVE,
    TRIP_FRACTIONS,
    dp_unit_cell,
    phase_from_image,
    trip_unit_cell,
)

E, NU = 210.0, 0.3  # GPa
FERRITE = J2Phase(E, NU, SwiftHardening(0.500, 93.0, 0.21))
AUSTENITE = J2Phase(E, NU, SwiftHardening(0.780, 50.0, 0.22))
MARTENSITE = J2Phase(E, NU, SwiftHardening(2.550, 800.0, 0.20))
F_EL = np.array([[1.001, 0.0004], [0.0002, 0.9995]])
F_PL = np.array([[1.03, 0.004], [0.002, 0.985]])


def _embed(F2):
    F = np.eye(3)
    F[:2, :2] = F2
    return F


def pointwise(mat, F2):
    """Pointwise J2 first PK stress and dP/dF (in-plane) from virgin state."""
    F = _embed(F2)
    r = mat.update(F[None], np.eye(3)[None], np.zeros(1))
    tau, c = r.tau[0], r.tangent[0]
    Fi = np.linalg.inv(F)
    A = np.einsum("ijkm,Jj,Lm->iJkL", c + np.einsum("ik,jm->ijkm", np.eye(3), tau), Fi, Fi)
    return tau @ Fi.T, A[:2, :2, :2, :2], bool(r.yielded[0])


def fd_tangent(rve, F2, h=1e-6):
    A = np.zeros((2, 2, 2, 2))
    for k in range(2):
        for L in range(2):
            dF = np.zeros((2, 2))
            dF[k, L] = h
            Pp = rve.solve(F2 + dF, tangent=False, commit=False).P
            Pm = rve.solve(F2 - dF, tangent=False, commit=False).P
            A[:, :, k, L] = (Pp - Pm)[:2, :2] / (2 * h)
    return A


def rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.parametrize("bc", ["linear", "periodic"])
@pytest.mark.parametrize("F2, tol", [(F_EL, 1e-10), (F_PL, 1e-9)], ids=["elastic", "plastic"])
@pytest.mark.parametrize("particles, per_cell", [("regular", 4), ("gauss", 2)])
def test_one_phase_is_the_phase(bc, F2, tol, particles, per_cell):
    mat = J2Material([FERRITE])
    rve = RVE(mat, n=4, bc=bc, particles=particles, per_cell=per_cell)
    res = rve.solve(F2, commit=False)
    P0, A0, yielded = pointwise(mat, F2)
    assert yielded == (F2 is F_PL) and res.yielded == yielded
    assert rel(res.P, P0) < tol
    assert rel(res.P_volume, P0) < tol
    assert rel(res.A, A0) < tol


@pytest.mark.parametrize("bc", ["linear", "periodic"])
@pytest.mark.parametrize("F2", [F_EL, F_PL], ids=["elastic", "plastic"])
def test_tangent_vs_central_differences(bc, F2):
    mat = J2Material([FERRITE, MARTENSITE])
    rve = RVE(mat, phase=dp_unit_cell(), n=4, bc=bc, particles="random", per_cell=4, seed=3)
    res = rve.solve(F2, commit=False)
    assert res.yielded == (F2 is F_PL)
    A_fd = fd_tangent(rve, F2)
    assert rel(res.A, A_fd) <= 1e-6, rel(res.A, A_fd)


def test_tangent_after_prestrain_and_reuse_state():
    """Tangent at a committed plastic state (history in the micro particles)."""
    mat = J2Material([FERRITE, MARTENSITE])
    rve = RVE(mat, phase=dp_unit_cell(), n=4, bc="periodic", per_cell=4)
    rve.solve(np.diag([1.02, 0.99]), nsteps=2)
    F2 = np.array([[1.035, 0.003], [0.0, 0.985]])
    res = rve.solve(F2, commit=False)
    assert rel(res.A, fd_tangent(rve, F2)) <= 1e-6
    # a trial solve leaves the state untouched
    again = rve.solve(F2, commit=False)
    assert np.allclose(again.P, res.P, rtol=0, atol=1e-12 * np.abs(res.P).max())


def _mandel(A):
    """Quadratic forms e:A:e for unit strains e11, e22, sym e12 (in-plane)."""
    e = [np.diag([1.0, 0.0]), np.diag([0.0, 1.0]), np.array([[0, 1], [1, 0]]) / np.sqrt(2)]
    return np.array([[np.einsum("ij,ijkl,kl", a, A, b) for b in e] for a in e])


def _plane_strain(E_, nu):
    lam = E_ * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E_ / (2 * (1 + nu))
    return np.array([[lam + 2 * mu, lam, 0], [lam, lam + 2 * mu, 0], [0, 0, 2 * mu]])


def test_periodic_softer_than_linear_between_reuss_and_voigt():
    phases = [J2Phase(200.0, 0.3, 1e6), J2Phase(20.0, 0.3, 1e6)]
    mat = J2Material(phases)
    out = {}
    for bc in ("linear", "periodic"):
        rve = RVE(mat, phase=dp_unit_cell(), n=6, bc=bc, particles="regular", per_cell=4)
        out[bc] = _mandel(rve.solve(np.eye(2)).A)
        f = rve.fractions
    Cs = [_plane_strain(p.E, p.nu) for p in phases]
    voigt = f[0] * Cs[0] + f[1] * Cs[1]
    reuss = np.linalg.inv(f[0] * np.linalg.inv(Cs[0]) + f[1] * np.linalg.inv(Cs[1]))
    dl, dp = np.diag(out["linear"]), np.diag(out["periodic"])
    assert np.all(dp <= dl * (1 + 1e-12))
    assert np.all(np.diag(reuss) <= dp) and np.all(dl <= np.diag(voigt))
    # as matrices: Voigt - linear and periodic - Reuss positive semi-definite
    assert (
        np.linalg.eigvalsh(0.5 * (voigt - out["linear"]) + 0.5 * (voigt - out["linear"]).T).min()
        > -1e-9
    )
    assert np.linalg.eigvalsh(out["periodic"] - reuss).min() > -1e-9


@pytest.mark.parametrize("bc", ["linear", "periodic"])
def test_objectivity(bc):
    """Rigid rotation F = R (reached by small committed rotations) leaves P = 0; from
    there, the step to R F gives R P(F)."""
    mat = J2Material([FERRITE, MARTENSITE])
    rve = RVE(mat, phase=dp_unit_cell(), n=4, bc=bc, per_cell=4)
    P = rve.solve(F_PL, commit=False).P

    def rot(a):
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])

    for a in np.deg2rad(np.linspace(2.5, 25.0, 10)):
        res = rve.solve(rot(a), tangent=False)
    assert not res.yielded
    assert np.abs(res.P).max() < 1e-9 * E
    R = rot(np.deg2rad(25.0))
    PR = rve.solve(R @ F_PL, commit=False).P
    assert rel(PR[:2, :2], R @ P[:2, :2]) < 1e-9
    assert abs(PR[2, 2] - P[2, 2]) < 1e-9 * abs(P[2, 2])


def test_unit_cells_and_image():
    mat = J2Material([FERRITE, MARTENSITE])
    rve = RVE(
        mat, phase=dp_unit_cell(), n=5, per_cell=9, particles="regular", fractions=DP_FRACTIONS
    )
    assert np.allclose(rve.fractions, DP_FRACTIONS, atol=0.04)
    # phases follow the particles, not the cells: some cells hold two phases
    ph, cells = rve.swarm.fields["material"], rve.swarm.cells
    mixed = [c for c in np.unique(cells) if len(np.unique(ph[cells == c])) > 1]
    assert mixed
    mat3 = J2Material([FERRITE, AUSTENITE, MARTENSITE])
    rve3 = RVE(
        mat3,
        phase=trip_unit_cell(),
        n=8,
        per_cell=16,
        particles="regular",
        fractions=TRIP_FRACTIONS,
    )
    assert np.allclose(rve3.fractions, TRIP_FRACTIONS, atol=0.02), rve3.fractions
    img = np.zeros((10, 10), dtype=np.int32)
    img[:5, :] = 1  # top half
    r = RVE(mat, phase=phase_from_image(img), n=4, per_cell=4, particles="regular")
    y = r.swarm.x[:, 1]
    assert np.all(r.swarm.fields["material"] == (y > 0.5))


def test_bad_input():
    mat = J2Material([FERRITE, MARTENSITE])
    rve = RVE(mat, phase=dp_unit_cell(), n=4, per_cell=4)
    with pytest.raises(ValueError, match="F_macro"):
        rve.solve(np.array([[1.0, 0.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="F_macro"):
        rve.solve(np.diag([-1.0, 1.0]))
    with pytest.raises(ValueError, match="F_macro"):
        rve.solve(np.array([[np.nan, 0.0], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="fractions"):
        RVE(mat, phase=dp_unit_cell(), n=4, per_cell=4, fractions=(0.5, 0.5))
    with pytest.raises(ValueError, match="bc"):
        RVE(mat, bc="mixed")
    with pytest.raises(ValueError, match="phase"):
        RVE(J2Material([FERRITE]), phase=dp_unit_cell(), n=4)
    stiff = RVE(mat, phase=dp_unit_cell(), n=4, per_cell=4, max_iterations=1, max_cutbacks=0)
    with pytest.raises(RuntimeError, match=r"macro particle 7.*F_macro"):
        stiff.solve(np.diag([1.2, 0.9]), label="macro particle 7")


def test_tangent_if_yielded():
    """tangent="if_yielded": no tangent for an elastic solve, the full one for a plastic one."""
    mat = J2Material([FERRITE, MARTENSITE])
    rve = RVE(mat, phase=dp_unit_cell(), n=4, bc="periodic", per_cell=4, seed=3)
    el = rve.solve(F_EL, tangent="if_yielded", commit=False)
    assert not el.yielded and el.A is None
    pl = rve.solve(F_PL, tangent="if_yielded", commit=False)
    full = rve.solve(F_PL, tangent=True, commit=False)
    assert pl.yielded and np.array_equal(pl.A, full.A) and np.array_equal(pl.P, full.P)


def test_moment_completion_removes_every_weight_fallback():
    """9 random particles per Q1 cell: moment:2 falls back to Voronoi weights in most
    cells; completion makes every fit feasible while the exact phase volumes still hold,
    and every solve reports the fallbacks of its weights."""
    mat = J2Material([FERRITE, MARTENSITE])
    kw = dict(phase=dp_unit_cell(), n=4, per_cell=9, seed=2, particles="random")
    raw = RVE(mat, complete_moments=None, **kw)
    assert raw.weight_fallbacks > 4 and raw.particles_completed == 0
    grown = {}
    for mode in ("add", "move"):
        done = RVE(mat, complete_moments=mode, **kw)
        assert done.weight_fallbacks == 0 and done.particles_completed > 0, mode
        assert done.phase_misses == 0
        assert np.abs(done.fractions - DP_FRACTIONS).max() < 1e-12
        grown[mode] = done.swarm.num_local - raw.swarm.num_local
        F2 = np.diag([1.01, 1 / 1.01])
        assert done.solve(F2, tangent=False, commit=False).weight_fallbacks == 0
    assert grown["add"] >= RVE(mat, complete_moments="add", **kw).particles_completed
    assert 0 <= grown["move"] < grown["add"]  # moves where the cell has enough particles
    assert raw.solve(F2, tangent=False, commit=False).weight_fallbacks == raw.weight_fallbacks
    with pytest.raises(ValueError, match="complete_moments='grow'"):
        RVE(mat, complete_moments="grow", **kw)
