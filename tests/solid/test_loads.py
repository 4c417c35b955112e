"""Loads of SolidSolver: follower pressure (Lame cylinder, Newton rate, total-Lagrangian
oracle), spatially varying tractions and body forces against Gauss FEM, tagged
boundaries, reactions without double counting, bad input. Serial and MPI."""

from mpi4py import MPI

import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl
from cylinder import INNER, lame_radial_displacement, quarter_annulus
from dolfinx import fem, mesh
from test_fem_equivalence import _hencky_psi

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials.j2 import J2Material, J2Phase
from mpic_fenicsx.solvers.solid import (
    BodyForce,
    DisplacementBC,
    Pressure,
    SolidSolver,
    Traction,
    newton_rates,
)

comm = MPI.COMM_WORLD
A, B, E, NU = 1.0, 2.0, 1.0, 0.3
ELASTIC = J2Phase(E, NU, 1e12)


def _symmetry_bcs():
    return [
        DisplacementBC(lambda x: np.isclose(x[0], 0), None, components=[0], name="left"),
        DisplacementBC(lambda x: np.isclose(x[1], 0), None, components=[1], name="bottom"),
    ]


def _cylinder(p, nr, nt, kinematics="finite", q=4, **kw):
    msh, tags = quarter_annulus(comm, A, B, nr, nt)
    sw = Swarm.gauss(msh, q)
    s = SolidSolver(
        sw,
        J2Material(ELASTIC),
        degree=2,
        bcs=_symmetry_bcs(),
        loads=[Pressure(p, where=(tags, INNER))],
        kinematics=kinematics,
        **kw,
    )
    return s, tags


def _max(a):
    return comm.allreduce(float(np.abs(a).max(initial=0.0)), op=MPI.MAX)


@pytest.mark.parametrize("kinematics", ["finite", "small"])
def test_lame_thick_cylinder(kinematics):
    """Follower (finite) or dead (small) internal pressure, small load: Lame to 1e-4."""
    p = 1e-6 * E
    s, _ = _cylinder(p, 12, 12, kinematics, rtol=1e-12)
    x0 = s.V.tabulate_dof_coordinates()[:, :2].copy()
    s.step(1.0)
    r = np.hypot(x0[:, 0], x0[:, 1])
    ur = lame_radial_displacement(r, A, B, p, E, NU)
    uex = np.stack([ur * x0[:, 0] / r, ur * x0[:, 1] / r], axis=1)
    err = _max(s.u.x.array.reshape(-1, 2) - uex) / _max(uex)
    assert err < 1e-4, err
    # the mesh moved with the displacement in finite kinematics, not in small
    moved = _max(s.V.tabulate_dof_coordinates()[:, :2] - x0)
    assert (moved > 0.5 * _max(uex)) == (kinematics == "finite")
    # equilibrium: the reactions balance the pressure resultant p a (per unit thickness)
    rx = s.history[-1].reactions["left"][0]
    ry = s.history[-1].reactions["bottom"][1]
    assert rx == pytest.approx(-p * A, rel=1e-3) and ry == pytest.approx(-p * A, rel=1e-3)


def test_follower_pressure_newton_rate_large_deformation():
    """p = 0.12 E inflates the inner radius by ~30 %: the load stiffness keeps Newton
    quadratic.  A pressure on the grid at t_n (follower=False) gives another solution."""
    s, _ = _cylinder(0.12 * E, 3, 6, rtol=1e-12)
    s.solve([0.5, 1.0])
    assert all(r.converged for r in s.history)
    rates = [newton_rates(r.residuals, 1e-12)[-1] for r in s.history]
    assert min(rates) >= 1.8, rates
    ux = s.u.x.array.reshape(-1, 2)
    x0 = s.V.tabulate_dof_coordinates()[:, :2] - ux
    inner = np.isclose(np.hypot(x0[:, 0], x0[:, 1]), A)
    growth = (
        comm.allreduce(float(np.max(np.hypot(*(x0 + ux)[inner].T), initial=0.0)), op=MPI.MAX) - A
    )
    assert growth > 0.25
    msh, tags = quarter_annulus(comm, A, B, 3, 6)
    dead = SolidSolver(
        Swarm.gauss(msh, 4),
        J2Material(ELASTIC),
        degree=2,
        bcs=_symmetry_bcs(),
        loads=[Pressure(0.12 * E, where=(tags, INNER), follower=False)],
        rtol=1e-12,
    )
    dead.solve([0.5, 1.0])
    assert _max(dead.u.x.array - s.u.x.array) > 1e-2 * _max(s.u.x.array)


def test_line_search_backtracks_near_the_limit_pressure():
    """p = 0.13 E in one increment (the elastic cylinder's limit pressure is ~0.148 E):
    the first full Newton step raises the residual, the line search halves it; the
    solution is the one of plain Newton."""
    out = []
    for ls in (False, True):
        s, _ = _cylinder(0.13 * E, 2, 3, rtol=1e-12, line_search=ls, max_cutbacks=0)
        s.step(1.0)
        out.append(s)
    rec = out[1].history[-1]
    assert rec.converged and min(rec.line_search) < 1.0 and rec.line_search[-1] == 1.0
    assert _max(out[0].u.x.array - out[1].u.x.array) < 1e-9 * _max(out[0].u.x.array)
    assert max(newton_rates(rec.residuals, 1e-12)) >= 1.8


def _tl_cylinder(p, nr, nt, q):
    """Independent total-Lagrangian Hencky FEM with the follower pressure
    -p J F^-T N . v dA on the reference configuration (plain DOLFINx forms)."""
    msh, tags = quarter_annulus(comm, A, B, nr, nt)
    V = fem.functionspace(msh, ("Lagrange", 2, (2,)))
    u, v = fem.Function(V), ufl.TestFunction(V)
    mu, lmbda = E / (2 * (1 + NU)), E * NU / ((1 + NU) * (1 - 2 * NU))
    F = ufl.variable(ufl.Identity(2) + ufl.grad(u))
    P = ufl.diff(_hencky_psi(F, mu, lmbda), F)
    N = ufl.FacetNormal(msh)
    ds = ufl.Measure("ds", domain=msh, subdomain_data=tags)
    R = ufl.inner(P, ufl.grad(v)) * ufl.dx(metadata={"quadrature_degree": q}) + p * ufl.det(
        F
    ) * ufl.dot(ufl.dot(ufl.inv(F).T, N), v) * ds(INNER)
    fdim = msh.topology.dim - 1
    left = fem.locate_dofs_topological(V.sub(0), fdim, tags.find(3))
    bottom = fem.locate_dofs_topological(V.sub(1), fdim, tags.find(4))
    bcs = [fem.dirichletbc(0.0, left, V.sub(0)), fem.dirichletbc(0.0, bottom, V.sub(1))]
    opts = {
        "snes_type": "newtonls",
        "snes_linesearch_type": "none",
        "snes_rtol": 1e-14,
        "snes_atol": 1e-15,
        "snes_stol": 0.0,
        "snes_max_it": 30,
        "ksp_type": "preonly",
        "pc_type": "lu",
    }
    prob = dolfinx.fem.petsc.NonlinearProblem(
        R, u, bcs=bcs, petsc_options_prefix="solid_tlp_", petsc_options=opts
    )
    prob.solve()
    assert prob.solver.getConvergedReason() > 0
    return V.tabulate_dof_coordinates()[:, :2], u.x.array.reshape(-1, 2)


def test_follower_pressure_equals_total_lagrangian_fem():
    """One increment of the UL solver from the reference state is the TL solution: the
    Nanson term and its load stiffness agree with a plain DOLFINx TL form to round-off."""
    p = 0.08 * E
    s, _ = _cylinder(p, 2, 3, q=2, rtol=1e-13)
    s.step(1.0)
    x_tl, u_tl = _tl_cylinder(p, 2, 3, q=2)
    x_ul = s.V.tabulate_dof_coordinates()[:, :2] - s.u.x.array.reshape(-1, 2)
    assert np.allclose(x_ul, x_tl, rtol=0, atol=1e-14)  # same dof layout
    err = _max(s.u.x.array.reshape(-1, 2) - u_tl) / _max(u_tl)
    assert err < 1e-10, err
    assert _max(u_tl) > 0.1


def _square():
    return mesh.create_rectangle(comm, [[0, 0], [1, 1]], [3, 3], mesh.CellType.triangle)


def _tl_square(traction, body, q=2):
    msh = _square()
    V = fem.functionspace(msh, ("Lagrange", 1, (2,)))
    u, v = fem.Function(V), ufl.TestFunction(V)
    mu, lmbda = E / (2 * (1 + NU)), E * NU / ((1 + NU) * (1 - 2 * NU))
    F = ufl.variable(ufl.Identity(2) + ufl.grad(u))
    P = ufl.diff(_hencky_psi(F, mu, lmbda), F)
    x = ufl.SpatialCoordinate(msh)
    one = fem.Constant(msh, 1.0)
    top = mesh.locate_entities_boundary(msh, 1, lambda y: np.isclose(y[1], 1))
    tags = mesh.meshtags(
        msh, 1, np.sort(top).astype(np.int32), np.full(len(top), 7, dtype=np.int32)
    )
    ds = ufl.Measure("ds", domain=msh, subdomain_data=tags)
    dxq = ufl.dx(metadata={"quadrature_degree": q})
    R = (
        ufl.inner(P, ufl.grad(v)) * dxq
        - ufl.dot(traction(x, one), v) * ds(7)
        - ufl.dot(body(x, one), v) * dxq
    )
    bot = fem.locate_dofs_geometrical(V, lambda y: np.isclose(y[1], 0))
    opts = {
        "snes_type": "newtonls",
        "snes_linesearch_type": "none",
        "snes_rtol": 1e-14,
        "snes_atol": 1e-15,
        "snes_stol": 0.0,
        "snes_max_it": 30,
        "ksp_type": "preonly",
        "pc_type": "lu",
    }
    prob = dolfinx.fem.petsc.NonlinearProblem(
        R,
        u,
        bcs=[fem.dirichletbc(np.zeros(2), bot, V)],
        petsc_options_prefix="solid_tlt_",
        petsc_options=opts,
    )
    prob.solve()
    assert prob.solver.getConvergedReason() > 0
    return u.x.array.reshape(-1, 2)


def _traction(x, t):
    return t * ufl.as_vector((0.04 * (1 + x[0]) ** 2, -0.03 * ufl.sin(np.pi * x[0])))


def _body(x, t):
    return t * ufl.as_vector((0.02 * x[1], -0.05 * (1 + x[0] * x[1])))


def test_spatially_varying_traction_and_body_force_equal_gauss_fem():
    """Traction(x, t) on a tagged edge and BodyForce(x, t) at the particles (Gauss swarm),
    one increment: equal to a plain DOLFINx TL form with the same loads at Gauss points."""
    msh = _square()
    top = mesh.locate_entities_boundary(msh, 1, lambda y: np.isclose(y[1], 1))
    tags = mesh.meshtags(
        msh, 1, np.sort(top).astype(np.int32), np.full(len(top), 7, dtype=np.int32)
    )
    sw = Swarm.gauss(msh, 2)
    s = SolidSolver(
        sw,
        J2Material(ELASTIC),
        bcs=[DisplacementBC(lambda y: np.isclose(y[1], 0))],
        loads=[Traction(_traction, where=(tags, 7)), BodyForce(_body)],
        rtol=1e-13,
    )
    s.step(1.0)
    u_tl = _tl_square(_traction, _body)
    err = _max(s.u.x.array.reshape(-1, 2) - u_tl) / _max(u_tl)
    assert _max(u_tl) > 0.01
    assert err < 1e-10, err
    # the loads scale with the load time: half the load is another solution
    s2 = SolidSolver(
        Swarm.gauss(_square(), 2),
        J2Material(ELASTIC),
        bcs=[DisplacementBC(lambda y: np.isclose(y[1], 0))],
        loads=[Traction(_traction, where=(tags, 7))],
        rtol=1e-13,
    )
    s2.step(0.5)
    assert _max(s2.u.x.array) < 0.7 * _max(u_tl)


@pytest.mark.parametrize("first", ["bottom", "left"])
def test_reactions_assign_shared_dofs_to_the_first_bc(first):
    """The bottom-left corner is in both BCs: its x force counts once, in the first BC
    of the list; the reactions sum to minus the applied load in either order."""
    bottom = DisplacementBC(lambda x: np.isclose(x[1], 0), None, name="bottom")
    left = DisplacementBC(lambda x: np.isclose(x[0], 0), None, components=[0], name="left")
    bcs = [bottom, left] if first == "bottom" else [left, bottom]
    load = np.array([0.03, -0.02])

    def solve(order):
        msh = _square()
        s = SolidSolver(
            Swarm.gauss(msh, 1),
            J2Material(ELASTIC),
            bcs=order,
            loads=[Traction(load, ds=ufl.Measure("ds", domain=msh))],
            rtol=1e-12,
        )
        s.step(1.0)
        return s.history[-1].reactions

    R = solve(bcs)
    total = np.array(R["bottom"]) + np.array(R["left"])
    perimeter = 4.0  # traction on the whole boundary, also where it is held
    assert np.allclose(total, -load * perimeter, rtol=1e-9, atol=0)
    # the left reaction when the corner belongs to the other BC
    other = solve(bcs[::-1])
    assert np.allclose(
        np.array(other["bottom"]) + np.array(other["left"]), -load * perimeter, rtol=1e-9, atol=0
    )
    corner = abs(R["left"][0] - other["left"][0])
    assert corner > 1e-3 * np.abs(load).max()  # the shared corner really carries force


def test_bad_loads():
    msh = _square()
    sw = Swarm.gauss(msh, 1)
    mat = J2Material(ELASTIC)
    bc = [DisplacementBC(lambda x: np.isclose(x[1], 0))]
    with pytest.raises(ValueError, match=r"shape \(\)"):
        SolidSolver(sw, mat, bcs=bc, loads=[Pressure([1.0, 2.0])])
    with pytest.raises(ValueError, match=r"value=\[1.0, nan\]"):
        SolidSolver(sw, mat, bcs=bc, loads=[Traction([1.0, np.nan])])
    cells = mesh.meshtags(msh, 2, np.arange(2, dtype=np.int32), np.ones(2, dtype=np.int32))
    with pytest.raises(ValueError, match="dimension 2"):
        SolidSolver(sw, mat, bcs=bc, loads=[Pressure(1.0, where=(cells, 1))])
    with pytest.raises(TypeError, match="UFL expression"):
        SolidSolver(sw, mat, bcs=bc, loads=[Traction(lambda x, t: np.sin(x[0]) * np.ones(2))])
    with pytest.raises(TypeError, match="Traction, Pressure or BodyForce"):
        SolidSolver(sw, mat, bcs=bc, loads=[3.0])
    with pytest.raises(ValueError, match="kinematics="):
        SolidSolver(sw, mat, bcs=bc, kinematics="large")
