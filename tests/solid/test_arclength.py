"""Arc-length continuation through limit points: a softening bar in uniaxial stress
(closed form on both sides of the peak) and the pressure maximum of an inflated
cylinder (finite strain, follower pressure), against load control; bad input. Serial and MPI."""

from mpi4py import MPI

import numpy as np
import pytest
from cylinder import INNER, quarter_annulus
from dolfinx import mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials.hardening import LinearHardening
from mpic_fenicsx.materials.j2 import J2Material, J2Phase
from mpic_fenicsx.solvers.arclength import ArcLength
from mpic_fenicsx.solvers.solid import (
    DisplacementBC,
    IncrementFailed,
    Pressure,
    SolidSolver,
    Traction,
)

comm = MPI.COMM_WORLD
E, NU, SY, HS = 200.0, 0.3, 0.5, -20.0  # linear softening


def _bar(**kw):
    """Unit cube, rollers on x = 0, y = 0, z = 0, traction lambda e_x on x = 1 (small strain):
    homogeneous uniaxial stress sigma_xx = lambda."""
    msh = mesh.create_unit_cube(comm, 1, 1, 1, mesh.CellType.tetrahedron)
    right = mesh.locate_entities_boundary(msh, 2, lambda x: np.isclose(x[0], 1))
    tags = mesh.meshtags(
        msh, 2, np.sort(right).astype(np.int32), np.full(len(right), 1, dtype=np.int32)
    )
    bcs = [
        DisplacementBC(lambda x, k=k: np.isclose(x[k], 0), None, components=[k], name=f"roller{k}")
        for k in range(3)
    ]
    s = SolidSolver(
        Swarm.gauss(msh, 1),
        J2Material(J2Phase(E, NU, LinearHardening(SY, HS))),
        kinematics="small",
        bcs=bcs,
        loads=[Traction([1.0, 0.0, 0.0], where=(tags, 1))],
        rtol=1e-11,
        **kw,
    )
    return s


def _end_displacement(s) -> float:
    x = s.V.tabulate_dof_coordinates()
    u = s.u.x.array.reshape(-1, 3)
    m = np.isclose(x[:, 0], 1.0)
    val = float(u[m, 0].mean()) if m.any() else -np.inf
    return comm.allreduce(val, op=MPI.MAX)


def _closed_form_strain(lam, plastic):
    """Axial strain on the elastic (rising) or the softening branch at stress lam."""
    return lam / E + (np.where(plastic, (lam - SY) / HS, 0.0))


@pytest.mark.parametrize(
    "psi", [0.0, 1e-2], ids=["cylindrical", "spherical"]
)  # 1e-2: load term ~ 1/4 of the arc
def test_arclength_passes_the_limit_point_of_a_softening_bar(psi):
    s = _bar()
    al = ArcLength(s, length=1e-3, max_length=3e-3, psi=psi)
    path = []
    for _ in range(40):
        al.step()
        plastic = comm.allreduce(float(s.swarm.fields["eps_p"].max(initial=0.0)), op=MPI.MAX) > 0
        path.append((s.t, _end_displacement(s), plastic))
        if plastic and s.t < 0.6 * SY:
            break
    lam = np.array([p[0] for p in path])
    u = np.array([p[1] for p in path])
    plastic = np.array([p[2] for p in path])
    # it rose to the limit load, passed it and came down the softening branch
    assert lam.max() > 0.9 * SY and lam.max() <= SY * (1 + 1e-9)
    assert lam[-1] < 0.6 * SY and plastic[-1] and not plastic[0]
    assert np.all(np.diff(u) > 0)  # the displacement keeps growing through the peak
    # every converged point lies on the closed-form curve, before and after the peak
    err = np.abs(u - _closed_form_strain(lam, plastic)).max()
    assert err < 1e-9 * u.max(), err
    # the stress is the load factor (homogeneous uniaxial stress)
    sxx = s.swarm.fields["stress"][:, 0, 0]
    assert np.allclose(sxx, s.t, rtol=1e-9, atol=0)
    # the arc grew after easy steps
    assert max(r.t1 - r.t0 for r in al.history if r.converged) > 0
    assert al.length > 1e-3

    # load control matches the rising branch, and cannot pass the peak
    lc = _bar(max_cutbacks=3)
    rising = [(la, uu) for la, uu, pl in path if not pl]
    for la, uu in rising[-2:]:
        lc.step(la)
        assert abs(_end_displacement(lc) - uu) < 1e-10 * uu
    with pytest.raises(IncrementFailed) as e:
        lc.step(1.05 * SY)
    # the sub-increments below the peak stay committed, none beyond it
    assert rising[-1][0] <= lc.t < SY and e.value.t_reached == lc.t
    assert abs(_end_displacement(lc) - lc.t / E) < 1e-10 * SY / E


def test_arclength_rejects_prescribed_displacements_and_bad_input():
    msh = mesh.create_unit_square(comm, 2, 2)

    def pull(x, t0, t1):
        return np.vstack([np.full(x.shape[1], 0.01 * (t1 - t0)), np.zeros(x.shape[1])])

    bcs = [
        DisplacementBC(lambda x: np.isclose(x[0], 0)),
        DisplacementBC(lambda x: np.isclose(x[0], 1), pull),
    ]
    s = SolidSolver(Swarm.gauss(msh, 1), J2Material(J2Phase(E, NU, SY)), bcs=bcs)
    with pytest.raises(ValueError, match="nonzero increments"):
        ArcLength(s, 0.1).step()
    with pytest.raises(ValueError, match="length="):
        ArcLength(s, -1.0)
    with pytest.raises(ValueError, match="direction="):
        ArcLength(s, 1.0, direction=0)


def test_arclength_passes_the_pressure_maximum_of_an_inflated_cylinder():
    """Finite strain, follower pressure lambda on the inner wall of an elastic (Hencky)
    thick cylinder: the pressure peaks near 0.147 E. Arc-length continuation passes the
    peak; before it, its points are the load-control solutions; load control stops."""

    def solver(**kw):
        msh, tags = quarter_annulus(comm, 1.0, 2.0, 2, 3)
        bcs = [
            DisplacementBC(lambda x: np.isclose(x[0], 0), None, components=[0]),
            DisplacementBC(lambda x: np.isclose(x[1], 0), None, components=[1]),
        ]
        return SolidSolver(
            Swarm.gauss(msh, 4),
            J2Material(J2Phase(1.0, 0.3, 1e12)),
            degree=2,
            bcs=bcs,
            loads=[Pressure(1.0, where=(tags, INNER))],
            rtol=1e-11,
            **kw,
        )

    s = solver()
    al = ArcLength(s, 0.2)
    lam, u = [], []
    for _ in range(12):
        al.step()
        lam.append(s.t)
        u.append(s.u.x.array.copy())
        if len(lam) > 2 and lam[-1] < 0.9 * max(lam):
            break
    peak = int(np.argmax(lam))
    assert 0 < peak < len(lam) - 1 and lam[-1] < 0.9 * lam[peak]
    assert 0.14 < lam[peak] < 0.155
    scale = max(abs(comm.allreduce(float(np.abs(v).max(initial=0.0)), op=MPI.MAX)) for v in u)
    lc = solver(max_cutbacks=3)
    lc.step(lam[peak - 2])
    diff = comm.allreduce(float(np.abs(lc.u.x.array - u[peak - 2]).max(initial=0.0)), op=MPI.MAX)
    assert diff < 1e-8 * scale, diff
    with pytest.raises(IncrementFailed):
        lc.step(1.02 * lam[peak])
    assert lc.t < lam[peak] * 1.02


def test_failed_arclength_step_restores_the_state_bitwise():
    """A step that cannot converge (one iteration allowed) fails after its cut-backs and
    leaves particles, fields, mesh, displacement and load factor as they were."""
    s = _bar(max_iterations=1)
    ok = ArcLength(s, length=1e-3)
    s.max_iterations = 20
    ok.step()
    t_before = s.t
    before = {k: v.copy() for k, v in s.swarm.fields.items()}
    u_before = s.u.x.array.copy()
    x_before = s.mesh.geometry.x.copy()
    s.max_iterations = 1
    al = ArcLength(s, length=0.5, max_cutbacks=2)
    with pytest.raises(IncrementFailed, match="did not converge after 2 cut-back"):
        al.step()
    assert s.t == t_before and len([r for r in al.history if not r.converged]) == 3
    for k, v in before.items():
        assert np.array_equal(s.swarm.fields[k], v), k
    assert np.array_equal(s.u.x.array, u_before) and np.array_equal(s.mesh.geometry.x, x_before)
    assert np.all(s.du.x.array == 0.0)
