"""Swarm.gauss + "follow" is a plain FEM: it equals an independent total-Lagrangian
DOLFINx Gauss-point implementation of the same (Hencky) elastic law to round-off."""

from mpi4py import MPI

import dolfinx.fem.petsc
import numpy as np
import ufl
from dolfinx import fem, mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials.j2 import J2Material, J2Phase
from mpic_fenicsx.solvers.solid import DisplacementBC, SolidSolver

comm = MPI.COMM_WORLD
E, NU = 200.0, 0.3
UX, UY = 0.06, 0.04


def _mesh():
    return mesh.create_rectangle(comm, [[0, 0], [1, 1]], [2, 2], mesh.CellType.triangle)


def _hencky_psi(F, mu, lmbda):
    """Plane-strain Hencky energy mu |ln V|^2 + lambda/2 (ln J)^2 from the 2x2 C,
    without eigenvectors: sum (ln lambda_a)^2 = (ln det C)^2/8 + atanh(z)^2/2,
    z^2 = 1 - det C / (tr C / 2)^2 (series of atanh(sqrt s)^2 for small s)."""
    C = F.T * F
    detC = ufl.det(C)
    m = ufl.tr(C) / 2
    s = 1 - detC / m**2
    z = ufl.sqrt(s)
    atanh2 = (0.5 * ufl.ln((1 + z) / (1 - z))) ** 2
    series = s + 2 * s**2 / 3 + 23 * s**3 / 45 + 44 * s**4 / 105
    g = ufl.conditional(ufl.lt(s, 1e-4), series, atanh2)
    lnV2 = ufl.ln(detC) ** 2 / 8 + g / 2
    return mu * lnV2 + lmbda / 2 * (ufl.ln(detC) / 2) ** 2


def _total_lagrangian(steps):
    msh = _mesh()
    V = fem.functionspace(msh, ("Lagrange", 1, (2,)))
    u, v = fem.Function(V), ufl.TestFunction(V)
    mu, lmbda = E / (2 * (1 + NU)), E * NU / ((1 + NU) * (1 - 2 * NU))
    F = ufl.variable(ufl.Identity(2) + ufl.grad(u))
    P = ufl.diff(_hencky_psi(F, mu, lmbda), F)
    R = ufl.inner(P, ufl.grad(v)) * ufl.dx(metadata={"quadrature_degree": 2})
    bot = fem.locate_dofs_geometrical(V, lambda x: np.isclose(x[1], 0))
    top = fem.locate_dofs_geometrical(V, lambda x: np.isclose(x[1], 1))
    gtop = fem.Constant(msh, np.zeros(2))
    bcs = [fem.dirichletbc(np.zeros(2), bot, V), fem.dirichletbc(gtop, top, V)]
    opts = {
        "snes_type": "newtonls",
        "snes_linesearch_type": "none",
        "snes_rtol": 1e-14,
        "snes_atol": 1e-14,
        "snes_stol": 0.0,
        "snes_max_it": 30,
        "ksp_type": "preonly",
        "pc_type": "lu",
    }
    prob = dolfinx.fem.petsc.NonlinearProblem(
        R, u, bcs=bcs, petsc_options_prefix="solid_tl_", petsc_options=opts
    )
    for t in steps:
        gtop.value[:] = [UX * t, UY * t]
        prob.solve()
        assert prob.solver.getConvergedReason() > 0
    dl = V.dofmap.list
    return u.x.array.reshape(-1, 2)[dl]  # (cells, 3, 2)


def test_gauss_follow_equals_total_lagrangian_fem():
    steps = [0.25, 0.5, 0.75, 1.0]
    msh = _mesh()
    sw = Swarm.gauss(msh, 2)
    x0 = msh.geometry.x[:, :2].copy()

    def top(x, t0, t1):
        return np.outer([UX, UY], np.full(x.shape[1], t1 - t0))

    bcs = [
        DisplacementBC(lambda x: np.isclose(x[1], 0)),
        DisplacementBC(lambda x: np.isclose(x[1], 1), top),
    ]
    s = SolidSolver(
        sw, J2Material(J2Phase(E, NU, 1e12)), degree=1, mode="follow", bcs=bcs, rtol=1e-13
    )
    s.solve(steps)
    assert all(r.converged for r in s.history)
    gx = msh.geometry.dofmaps[0]
    d_ul = (msh.geometry.x[:, :2] - x0)[gx]  # (cells, 3, 2)
    d_tl = _total_lagrangian([1.0])  # one step: the elastic solution is path independent
    err = np.abs(d_ul - d_tl).max(initial=0.0)
    err = comm.allreduce(err, op=MPI.MAX)
    scale = comm.allreduce(np.abs(d_tl).max(initial=0.0), op=MPI.MAX)
    assert err <= 1e-11 * scale, err / scale
