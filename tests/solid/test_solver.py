"""SolidSolver: homogeneous paths vs pointwise integration, Newton rate, objectivity,
elastic limit, Gauss-FEM equivalence, cut-back failure. Tiny meshes (serial and MPI)."""

from mpi4py import MPI

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh
from j2_reference import integrate

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials.j2 import J2Material, J2Phase, LinearHardening, VoceHardening
from mpic_fenicsx.solvers.solid import DisplacementBC, SolidSolver, affine_increment, newton_rates

comm = MPI.COMM_WORLD
E, NU, SY, H = 200.0, 0.3, 0.5, 2.0


def _boundary(x):
    return np.isclose(x[0], 0) | np.isclose(x[0], 1) | np.isclose(x[1], 0) | np.isclose(x[1], 1)


def _interp(keys, t):
    """Piecewise-linear F(t) through keyframes at t = 0, 1, 2, ..."""
    k = min(int(np.floor(t)), len(keys) - 2)
    s = t - k
    return (1 - s) * keys[k] + s * keys[k + 1]


PATHS = {
    "tension": [np.eye(2), np.diag([1.06, 0.98])],
    "shear": [np.eye(2), np.array([[1.0, 0.08], [0.0, 1.0]])],
    "nonproportional": [np.eye(2), np.diag([1.04, 0.99]), np.array([[1.04, 0.06], [0.0, 0.99]])],
    "compression": [np.eye(2), np.diag([0.95, 0.97])],
}


def _embed(F2):
    F = np.eye(3)
    F[:2, :2] = F2
    return F


def _homogeneous(path, mode, nsteps=6, rotation=None):
    msh = mesh.create_unit_square(comm, 2, 2)
    sw = Swarm.fill(msh, 8, seed=7)
    sw.set_weights("moment:2")
    keys = PATHS[path]
    T = len(keys) - 1

    def F_of_t(t):
        F = _interp(keys, t)
        if rotation is not None:
            a = rotation * t
            F = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) @ F
        return F

    mat = J2Material(J2Phase(E, NU, LinearHardening(SY, H)))
    s = SolidSolver(sw, mat, mode=mode, bcs=[DisplacementBC(_boundary, affine_increment(F_of_t))])
    times = np.linspace(0, T, T * nsteps + 1)
    s.solve(times[1:])
    assert all(r.converged for r in s.history), "no cut-back expected"
    ref = integrate([_embed(F_of_t(t)) for t in times], E, NU, SY, H)
    return s, sw, ref, F_of_t(T)


@pytest.mark.parametrize(
    "path, mode",
    [
        ("tension", "follow"),
        ("shear", "follow"),
        ("nonproportional", "follow"),
        ("compression", "reset"),
    ],
)
def test_homogeneous_paths(path, mode):
    _s, sw, ref, _ = _homogeneous(path, mode)
    sig_ref, ep_ref = ref[-1]
    assert ep_ref > 0.01  # the path is plastic
    err_s = np.abs(sw.fields["stress"] - sig_ref).max(initial=0.0) / np.abs(sig_ref).max()
    err_e = np.abs(sw.fields["eps_p"] - ep_ref).max(initial=0.0) / ep_ref
    err_s, err_e = comm.allreduce(err_s, op=MPI.MAX), comm.allreduce(err_e, op=MPI.MAX)
    assert err_s <= 1e-8 and err_e <= 1e-8, (err_s, err_e)
    assert sw.num_global == 8 * 8


def test_objectivity_superposed_rotation():
    _s0, sw0, _, F0 = _homogeneous("nonproportional", "follow")
    _s1, sw1, _, F1 = _homogeneous("nonproportional", "follow", rotation=0.35)
    R = _embed(F1 @ np.linalg.inv(F0))
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    sig0 = comm.allgather(sw0.fields["stress"][:1])
    sig1 = comm.allgather(sw1.fields["stress"][:1])
    a = next(x for x in sig0 if len(x))[0]
    b = next(x for x in sig1 if len(x))[0]
    sc = np.abs(a).max()
    assert np.abs(R @ a @ R.T - b).max() < 1e-9 * sc
    assert abs(np.trace(a) - np.trace(b)) < 1e-9 * sc
    assert abs(np.linalg.det(a) - np.linalg.det(b)) < 1e-9 * sc**3


def _block(n=3):
    return mesh.create_rectangle(comm, [[0, 0], [1, 1]], [n, n], mesh.CellType.triangle)


def _shear_bcs(ux, uy):
    bottom = DisplacementBC(lambda x: np.isclose(x[1], 0), None, name="bottom")

    def top_value(x, t0, t1):
        v = np.zeros((2, x.shape[1]))
        v[0] = ux * (t1 - t0)
        v[1] = uy * (t1 - t0)
        return v

    top = DisplacementBC(lambda x: np.isclose(x[1], 1), top_value, name="top")
    return [bottom, top]


def test_newton_quadratic_two_phases():
    msh = _block(3)
    sw = Swarm.fill(msh, 12, seed=3)
    sw.set_weights("moment:1")
    ph = [
        J2Phase(E, NU, LinearHardening(SY, H)),
        J2Phase(2 * E, 0.25, VoceHardening(0.8, 1.2, 30.0)),
    ]
    s = SolidSolver(sw, J2Material(ph), degree=1, bcs=_shear_bcs(0.06, 0.03))
    sw.fields["material"][:] = (sw.x[:, 0] > 0.4 + 0.2 * sw.x[:, 1]).astype(
        np.int32
    )  # phases cut cells
    s.solve([0.25, 0.5, 0.75, 1.0])
    assert all(r.converged for r in s.history)
    assert comm.allreduce(float(sw.fields["eps_p"].max(initial=0.0)), op=MPI.MAX) > 0.01
    rates = [newton_rates(r.residuals, floor=1e-12)[-1] for r in s.history]
    assert all(1.7 <= q <= 2.3 for q in rates), rates
    assert s.history[-1].reactions["top"][0] > 0


def test_elastic_limit_matches_linear_elasticity():
    msh = _block(2)
    sw = Swarm.gauss(msh, 2)
    eps = 1e-6
    s = SolidSolver(sw, J2Material(J2Phase(E, NU, 1e12)), degree=2, bcs=_shear_bcs(eps, 0.5 * eps))
    x0 = msh.geometry.x.copy()
    s.solve([1.0])
    assert s.history[-1].iterations <= 3
    # linear elasticity on the original geometry, plane strain
    msh2 = _block(2)
    V = fem.functionspace(msh2, ("Lagrange", 2, (2,)))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    mu, lm = E / (2 * (1 + NU)), E * NU / ((1 + NU) * (1 - 2 * NU))
    e = ufl.sym(ufl.grad(u))
    a = ufl.inner(2 * mu * e + lm * ufl.tr(e) * ufl.Identity(2), ufl.sym(ufl.grad(v))) * ufl.dx
    L = ufl.dot(fem.Constant(msh2, np.zeros(2)), v) * ufl.dx
    bots = fem.locate_dofs_geometrical(V, lambda x: np.isclose(x[1], 0))
    tops = fem.locate_dofs_geometrical(V, lambda x: np.isclose(x[1], 1))
    bcs = [
        fem.dirichletbc(np.zeros(2), bots, V),
        fem.dirichletbc(np.array([eps, 0.5 * eps]), tops, V),
    ]
    prob = dolfinx.fem.petsc.LinearProblem(
        a,
        L,
        bcs=bcs,
        petsc_options_prefix="solid_lin_",
        petsc_options={"ksp_type": "preonly", "pc_type": "lu"},
    )
    uh = prob.solve()
    # nodal displacement of the UL solution vs the linear one at the geometry nodes
    d_ul = msh.geometry.x[:, :2] - x0[:, :2]
    pts = x0
    bb = dolfinx.geometry.bb_tree(msh2, 2)
    cand = dolfinx.geometry.compute_collisions_points(bb, pts)
    cells = dolfinx.geometry.compute_colliding_cells(msh2, cand, pts)
    ok = np.array([len(cells.links(i)) > 0 for i in range(len(pts))])
    c = np.array([cells.links(i)[0] for i in np.flatnonzero(ok)], dtype=np.int32)
    d_lin = uh.eval(pts[ok], c)
    err = np.abs(d_ul[ok] - d_lin).max(initial=0.0)
    err = comm.allreduce(err, op=MPI.MAX)
    assert err < 1e-5 * eps, err  # geometric nonlinearity is O(eps^2)


def test_cutback_failure_names_increment():
    msh = _block(2)
    sw = Swarm.fill(msh, 6, seed=1)
    s = SolidSolver(
        sw,
        J2Material(J2Phase(E, NU, LinearHardening(SY, H))),
        bcs=_shear_bcs(0.3, 0.0),
        max_iterations=1,
        max_cutbacks=2,
    )
    with pytest.raises(RuntimeError, match=r"increment 0 .*2 cut-backs.*residual norm"):
        s.step(1.0)
    failed = [r for r in s.history if not r.converged]
    assert len(failed) == 3 and failed[-1].t1 == pytest.approx(0.25)
    with pytest.raises(ValueError, match="mode="):
        SolidSolver(sw, J2Material(J2Phase(E, NU, SY)), mode="eulerian")


def test_homogeneous_3d_tension_shear():
    msh = mesh.create_unit_cube(comm, 2, 2, 2, mesh.CellType.tetrahedron)
    sw = Swarm.fill(msh, 5, seed=2)
    sw.set_weights("moment:1")
    keys = [
        np.eye(3),
        np.diag([1.05, 0.985, 0.99]),
        np.array([[1.05, 0.04, 0.0], [0.0, 0.985, 0.02], [0.0, 0.0, 0.99]]),
    ]

    def bnd(x):
        return np.any([np.isclose(x[i], 0) | np.isclose(x[i], 1) for i in range(3)], axis=0)

    mat = J2Material(J2Phase(E, NU, LinearHardening(SY, H)))
    s = SolidSolver(
        sw, mat, bcs=[DisplacementBC(bnd, affine_increment(lambda t: _interp(keys, t)))]
    )
    times = np.linspace(0, 2, 9)
    s.solve(times[1:])
    assert all(r.converged for r in s.history)
    sig_ref, ep_ref = integrate([_interp(keys, t) for t in times], E, NU, SY, H)[-1]
    assert ep_ref > 0.01
    err = (
        comm.allreduce(np.abs(sw.fields["stress"] - sig_ref).max(initial=0.0), op=MPI.MAX)
        / np.abs(sig_ref).max()
    )
    assert err <= 1e-8, err
