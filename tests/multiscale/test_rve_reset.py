"""RVE in ``mode="reset"``: the grid returns to the affine image of the reference grid
after every increment and the particles move through it. One-phase exactness against
``mode="follow"``, periodic wrapping, conservation of volume and phases, the state round
trip and bad input. RVEs live on MPI.COMM_SELF: every rank runs the same tiny problems."""

import warnings

import numpy as np
import pytest

from mpic_fenicsx.materials.j2 import J2Material, J2Phase, SwiftHardening
from mpic_fenicsx.multiscale import RVE, dp_unit_cell

E, NU = 210.0, 0.3  # GPa
FERRITE = J2Phase(E, NU, SwiftHardening(0.500, 93.0, 0.21))
MARTENSITE = J2Phase(E, NU, SwiftHardening(2.550, 800.0, 0.20))


def stretch(e):
    return np.diag([1.0 + e, 1.0 / (1.0 + e)])


def _dp(mode, bc="periodic", n=4, degree=1):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return RVE(
            J2Material([FERRITE, MARTENSITE]),
            phase=dp_unit_cell(),
            n=n,
            bc=bc,
            degree=degree,
            per_cell=9,
            seed=3,
            mode=mode,
        )


def _lattice(rve):
    """Lattice coordinates F^-1 x / L of the particles (in [0, 1] inside the cell)."""
    F = rve.F[:2, :2]
    return np.linalg.solve(F, rve.swarm.x[:, :2].T).T / rve.L


@pytest.mark.parametrize("bc", ["linear", "periodic"])
def test_one_phase_reset_equals_follow(bc):
    """One phase deforms affinely: moving the particles instead of the grid changes
    nothing, through plastic flow and a rotation of the stretch axes."""
    path = [stretch(0.1), np.array([[1.2, 0.15], [0.0, 1.0 / 1.2]])]
    out = {}
    for mode in ("follow", "reset"):
        rve = RVE(J2Material([FERRITE]), n=3, bc=bc, per_cell=9, seed=1, mode=mode)
        out[mode] = [rve.solve(F, nsteps=2, tangent=True) for F in path]
        if mode == "reset":
            F = rve.F[:2, :2]
            assert np.allclose(rve.mesh.geometry.x[:, :2], rve._x0[:, :2] @ F.T, atol=1e-14)
            assert abs(rve.swarm.weights.sum() - np.linalg.det(F)) < 1e-12
    for rf, rr in zip(out["follow"], out["reset"]):
        assert rr.yielded
        assert np.abs(rr.P - rf.P).max() < 1e-9 * np.abs(rf.P).max()
        assert np.abs(rr.A - rf.A).max() < 1e-8 * np.abs(rf.A).max()


def test_one_phase_reset_equals_follow_3d():
    F = np.diag([1.1, 1.0 / 1.1, 1.0])
    F[0, 1] = 0.05
    out = {}
    for mode in ("follow", "reset"):
        rve = RVE(J2Material([FERRITE]), n=2, cell="hexahedron", per_cell=12, seed=1, mode=mode)
        out[mode] = rve.solve(F, nsteps=2)
    rf, rr = out["follow"], out["reset"]
    assert rr.yielded
    assert np.abs(rr.P - rf.P).max() < 1e-9 * np.abs(rf.P).max()
    assert np.abs(rr.A - rf.A).max() < 1e-8 * np.abs(rf.A).max()


@pytest.mark.filterwarnings("ignore:weights of the particle layout:RuntimeWarning")
def test_reset_periodic_wraps_particles_and_keeps_volumes():
    """Periodic DP cell: particles pushed out of the parallelogram re-enter through the
    opposite face; nothing is lost, the weights carry the deformed volume and the
    martensite keeps its volume fraction."""
    rve = _dp("reset")
    sw = rve.swarm
    # pairs of particles on the faces x = 0 and x = L at the same heights: the periodic
    # fluctuation moves both by the same w_x, so one of each pair leaves the cell
    st = rve.get_state()
    n, gd = sw.num_local, sw.x.shape[1]
    o = 9 + rve.mesh.geometry.x.size + 28 * n
    x = st[o : o + n * gd].reshape(n, gd)
    y = np.linspace(0.15, 0.85, 8)
    x[:8, 0], x[:8, 1] = 0.0, y
    x[8:16, 0], x[8:16, 1] = rve.L, y
    rve.set_state(st)
    w0 = sw.weights
    frac0 = w0[sw.fields["material"] == 1].sum() / w0.sum()
    n0, c0 = sw.num_local, rve.particles_completed
    wrapped = 0
    for e in (0.05, 0.1, 0.15, 0.2):
        ids0, xi0 = sw.ids.copy(), _lattice(rve)
        rve.solve(stretch(e), tangent=False)
        order = np.argsort(sw.ids)
        pos = np.searchsorted(sw.ids[order], ids0)
        dxi = _lattice(rve)[order[pos]] - xi0
        wrapped += int(np.count_nonzero(np.abs(dxi) > 0.5))
        assert sw.num_local - n0 == rve.particles_completed - c0  # only completion adds
    xi = _lattice(rve)
    assert xi.min() >= -1e-12 and xi.max() <= 1.0 + 1e-12
    assert wrapped > 0
    w = sw.weights
    assert abs(w.sum() - np.linalg.det(rve.F)) < 1e-12
    frac = w[sw.fields["material"] == 1].sum() / w.sum()
    assert abs(frac - frac0) < 2e-3, (frac, frac0)
    assert np.all(sw.fields["volume0"] >= 0.0)


def test_reset_linear_bc_keeps_particles_inside():
    """Linear BCs: the cell's boundary is the affine image, no particle leaves it."""
    rve = _dp("reset", bc="linear")
    for e in (0.1, 0.2):
        rve.solve(stretch(e), tangent=False)
    xi = _lattice(rve)
    assert xi.min() >= -1e-12 and xi.max() <= 1.0 + 1e-12


def test_reset_state_round_trip():
    """get_state/set_state carry the moving particles: a solve from a restored state
    repeats the original one to round-off, whatever the RVE did in between."""
    rve = _dp("reset")
    rve.solve(stretch(0.1), nsteps=2, tangent=False)
    s = rve.get_state()
    assert s.shape == (rve.state_size,)
    r1 = rve.solve(stretch(0.15), tangent=True)
    rve.solve(stretch(0.25), nsteps=2, tangent=False)
    rve.set_state(s)
    r2 = rve.solve(stretch(0.15), tangent=True)
    assert np.abs(r2.P - r1.P).max() < 1e-11 * np.abs(r1.P).max()
    assert np.abs(r2.A - r1.A).max() < 1e-9 * np.abs(r1.A).max()
    rve.reset()
    assert np.array_equal(rve.mesh.geometry.x, rve._x0)
    assert np.allclose(rve.F, np.eye(3))


def test_reset_bad_input():
    mat = J2Material([FERRITE])
    with pytest.raises(ValueError, match="mode must be"):
        RVE(mat, n=2, mode="moving")
    with pytest.raises(ValueError, match="random or regular particles"):
        RVE(mat, n=2, particles="gauss", per_cell=2, mode="reset")
