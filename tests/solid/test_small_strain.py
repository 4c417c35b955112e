"""kinematics="small": small-strain J2 (radial return, consistent tangent) against closed
forms of homogeneous paths with hardening, and against finite strain as the load goes
to zero. Serial and MPI."""

from mpi4py import MPI

import numpy as np
import pytest
from dolfinx import mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials.hardening import LinearHardening, SwiftHardening, VoceHardening
from mpic_fenicsx.materials.j2 import J2Material, J2Phase
from mpic_fenicsx.materials.j2_small import J2SmallStrain
from mpic_fenicsx.solvers.solid import DisplacementBC, SolidSolver, newton_rates

comm = MPI.COMM_WORLD
E, NU, SY, H = 200.0, 0.3, 0.5, 20.0
G, K = E / (2 * (1 + NU)), E / (3 * (1 - 2 * NU))


@pytest.mark.parametrize(
    "hardening",
    [
        LinearHardening(SY, 3.0),
        VoceHardening(SY, 0.9, 20.0, 0.5),
        SwiftHardening(SY, 20.0, 0.2),
        SY,
    ],
    ids=["linear", "voce", "swift", "perfect"],
)
def test_consistent_tangent_finite_differences(hardening):
    mat = J2SmallStrain(J2Phase(E, NU, hardening))
    rng = np.random.default_rng(4)
    n = 10
    eps_n = 0.003 * rng.standard_normal((n, 3, 3))
    eps_n = 0.5 * (eps_n + np.swapaxes(eps_n, 1, 2))
    st = mat.initial_state(n)
    r0 = mat.update(
        eps_n, st["eps"], st["eps_pl"], st["eps_p"]
    )  # plastic pre-strain on most particles
    deps = 0.002 * rng.standard_normal((n, 3, 3))
    deps = 0.5 * (deps + np.swapaxes(deps, 1, 2))
    deps[:2] *= 1e-3  # two elastic (unloading-free, inside the surface) particles
    r = mat.update(deps, r0.eps, r0.eps_pl, r0.eps_p)
    assert r.yielded.sum() >= 5 and (~r.yielded).sum() >= 1
    h = 1e-7
    for k in range(3):
        for m in range(3):
            dE = np.zeros((3, 3))
            dE[k, m] += 0.5
            dE[m, k] += 0.5
            sp = mat.update(deps + h * dE, r0.eps, r0.eps_pl, r0.eps_p, tangent=False).stress
            sm = mat.update(deps - h * dE, r0.eps, r0.eps_pl, r0.eps_p, tangent=False).stress
            fd = (sp - sm) / (2 * h)
            an = np.einsum("pijkl,kl->pij", r.tangent, dE)
            assert np.abs(fd - an).max() <= 1e-6 * E, (k, m, np.abs(fd - an).max())


def _shear_closed_form(gamma):
    """Simple shear, linear hardening: tau(gamma) (monotonic)."""
    gy = SY / (np.sqrt(3) * G)
    return np.where(gamma <= gy, G * gamma, (G * gamma * H + np.sqrt(3) * G * SY) / (H + 3 * G))


def _uniaxial_strain_closed_form(e):
    """eps = diag(e, 0, 0): (sigma_xx, sigma_yy = sigma_zz, eps_p)."""
    lam = np.maximum((2 * G * e - SY) / (3 * G + H), 0.0)
    q = 2 * G * e - 3 * G * lam
    return K * e + 2 * q / 3, K * e - q / 3, lam


def _boundary(x):
    return np.isclose(x[0], 0) | np.isclose(x[0], 1) | np.isclose(x[1], 0) | np.isclose(x[1], 1)


@pytest.mark.parametrize("path", ["shear", "uniaxial_strain"])
def test_homogeneous_paths_closed_form(path):
    """Random particles with Voronoi weights, the whole boundary displaced affinely:
    every particle follows the closed-form elastoplastic path."""
    msh = mesh.create_unit_square(comm, 2, 2)
    sw = Swarm.fill(msh, 8, seed=7)
    sw.set_weights("voronoi")
    amp = 0.02
    G_of_t = (
        np.array([[0.0, amp], [0.0, 0.0]])
        if path == "shear"
        else np.array([[amp, 0.0], [0.0, 0.0]])
    )

    def value(x, t0, t1):  # small kinematics: the grid does not move, increments (t1 - t0) G X
        return (t1 - t0) * (G_of_t @ x[:2])

    s = SolidSolver(
        sw,
        J2Material(J2Phase(E, NU, LinearHardening(SY, H))),
        kinematics="small",
        bcs=[DisplacementBC(_boundary, value)],
        rtol=1e-12,
    )
    s.solve(np.linspace(0, 1, 6)[1:])
    assert all(r.converged for r in s.history)
    st = sw.fields["stress"]
    if path == "shear":
        ref = _shear_closed_form(amp)
        assert ref < 0.7 * G * amp  # far into the plastic range
        err = np.abs(st[:, 0, 1] - ref).max(initial=0.0) / ref
    else:
        sxx, syy, ep = _uniaxial_strain_closed_form(amp)
        assert ep > 0.01
        err = max(
            np.abs(st[:, 0, 0] - sxx).max(initial=0.0) / sxx,
            np.abs(st[:, 1, 1] - syy).max(initial=0.0) / sxx,
            np.abs(st[:, 2, 2] - syy).max(initial=0.0) / sxx,
            np.abs(sw.fields["eps_p"] - ep).max(initial=0.0) / ep,
        )
    err = comm.allreduce(err, op=MPI.MAX)
    assert err < 1e-10, err
    assert "F" not in sw.fields and "eps_pl" in sw.fields
    assert comm.allreduce(float(np.abs(msh.geometry.x).max()), op=MPI.MAX) == 1.0  # nothing moved


def _block_shear(kinematics, scale):
    """Shear of a block with a stiff inclusion: yield stress and displacement scaled
    together (the small-strain solution is then exactly proportional to the scale)."""
    msh = mesh.create_rectangle(comm, [[0, 0], [1, 1]], [4, 4], mesh.CellType.triangle)
    sw = Swarm.fill(msh, 6, seed=5)
    sw.set_weights("voronoi")
    ph = [
        J2Phase(E, NU, LinearHardening(SY * scale, H)),
        J2Phase(3 * E, 0.25, LinearHardening(3 * SY * scale, H)),
    ]

    def top(x, t0, t1):
        v = np.zeros((2, x.shape[1]))
        v[0], v[1] = 0.02 * scale * (t1 - t0), 0.006 * scale * (t1 - t0)
        return v

    bcs = [
        DisplacementBC(lambda x: np.isclose(x[1], 0)),
        DisplacementBC(lambda x: np.isclose(x[1], 1), top),
    ]
    s = SolidSolver(sw, J2Material(ph), kinematics=kinematics, bcs=bcs, rtol=1e-12)
    sw.fields["material"][:] = (np.hypot(sw.x[:, 0] - 0.5, sw.x[:, 1] - 0.5) < 0.25).astype(
        np.int32
    )
    s.solve([0.25, 0.5, 0.75, 1.0])
    assert all(r.converged for r in s.history)
    return s


def test_small_strain_is_the_limit_of_finite_strain():
    """Relative stress difference finite vs small decreases linearly with the load."""
    diffs = []
    for scale in (1e-2, 1e-3):
        fin, sml = _block_shear("finite", scale), _block_shear("small", scale)
        assert (
            comm.allreduce(float(sml.swarm.fields["eps_p"].max(initial=0.0)), op=MPI.MAX)
            > 5e-3 * scale
        )
        d = np.abs(fin.swarm.fields["stress"] - sml.swarm.fields["stress"]).max(initial=0.0)
        ref = np.abs(sml.swarm.fields["stress"]).max(initial=0.0)
        diffs.append(comm.allreduce(d, op=MPI.MAX) / comm.allreduce(ref, op=MPI.MAX))
        rates = [newton_rates(r.residuals, 1e-11) for r in sml.history]
        assert all(max(q) >= 1.8 for q in rates if q), rates  # quadratic (consistent tangent)
    assert diffs[1] < 5e-5, diffs
    assert 6 < diffs[0] / diffs[1] < 14, diffs


def test_small_kinematics_bad_material():
    msh = mesh.create_unit_square(comm, 1, 1)
    with pytest.raises(TypeError, match="small-strain material"):
        SolidSolver(Swarm.gauss(msh, 1), object(), kinematics="small")
    with pytest.raises(TypeError, match="finite-strain material"):
        SolidSolver(Swarm.gauss(msh, 1), J2SmallStrain(J2Phase(E, NU, SY)))
