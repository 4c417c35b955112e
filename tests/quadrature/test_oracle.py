"""Oracle: particles at basix's Gauss points reproduce DOLFINx's standard assembly.

``Swarm.gauss(mesh, q)`` places particles exactly at the points of
``basix.make_quadrature(cell, q)`` with their reference weights, so every form over
``swarm.dx`` must equal the same form over ``ufl.dx(degree=q)`` to round-off.
"""

from mpi4py import MPI
from petsc4py import PETSc

import basix.ufl
import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.quadrature.forms import form as pform

TOL = 1e-12
CELLS = ["triangle", "quadrilateral", "tetrahedron", "hexahedron"]
GEOMETRY = [1, 2]
_meshes: dict = {}


def _bump(x, gdim):
    """Smooth displacement vanishing on the boundary of the unit square/cube."""
    b = np.ones(x.shape[0])
    for i in range(gdim):
        b *= np.sin(np.pi * x[:, i])
    d = np.zeros_like(x)
    d[:, 0] = 0.04 * b
    d[:, 1] = -0.03 * b
    return d


def make_mesh(cellname: str, gdeg: int, comm=MPI.COMM_WORLD):
    """Tiny unit square/cube mesh with a perturbed (non-affine) interior.

    Degree 1: the interior vertices are moved (quadrilaterals/hexahedra become
    non-affine); degree 2: a P2 coordinate element whose nodes follow a smooth map
    (curved cells).
    """
    key = (cellname, gdeg, comm.size)
    if key in _meshes:
        return _meshes[key]
    ct = mesh.CellType[cellname]
    tdim = 2 if cellname in ("triangle", "quadrilateral") else 3

    def base(c):
        if tdim == 2:
            return mesh.create_unit_square(c, 3, 3, ct)
        return mesh.create_unit_cube(c, 2, 2, 2, ct)

    if gdeg == 1:
        msh = base(comm)
        x = msh.geometry.x
        x[:, :tdim] += _bump(x[:, :tdim], tdim)
    else:
        serial = base(MPI.COMM_SELF)
        V = fem.functionspace(serial, ("Lagrange", 2))
        x = V.tabulate_dof_coordinates()[:, :tdim]
        x = x + _bump(x, tdim)
        cells = np.asarray(V.dofmap.list, dtype=np.int64)
        el = basix.ufl.element("Lagrange", cellname, 2, shape=(tdim,))
        if comm.rank != 0:
            cells = np.zeros((0, cells.shape[1]), dtype=np.int64)
            x = np.zeros((0, tdim))
        msh = mesh.create_mesh(comm, cells, el, x)
    _meshes[key] = msh
    return msh


def _q(cellname):
    return 2 if cellname == "hexahedron" else 3


def _setup(cellname, gdeg):
    msh = make_mesh(cellname, gdeg)
    q = _q(cellname)
    sw = Swarm.gauss(msh, q)
    dxq = ufl.dx(domain=msh, metadata={"quadrature_degree": q})
    return msh, sw, dxq


def _rel_mat(a_p, a_s):
    A = dolfinx.fem.petsc.assemble_matrix(a_p)
    A.assemble()
    B = dolfinx.fem.petsc.assemble_matrix(a_s)
    B.assemble()
    nb = B.norm()
    A.axpy(-1.0, B, structure=PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN)
    err = A.norm() / nb
    A.destroy()
    B.destroy()
    return err


def _rel_vec(L_p, L_s):
    b = dolfinx.fem.petsc.assemble_vector(L_p)
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    c = dolfinx.fem.petsc.assemble_vector(L_s)
    c.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    nc = c.norm()
    b.axpy(-1.0, c)
    err = b.norm() / nc
    b.destroy()
    c.destroy()
    return err


def _scalar(M, comm):
    return comm.allreduce(fem.assemble_scalar(M), op=MPI.SUM)


def _interp(V, f):
    u = fem.Function(V)
    u.interpolate(f)
    return u


def _particle_values(sw, name, shape, fn):
    """Add a particle field with values fn(x_p) (x_p: (n, gdim))."""
    sw.add_field(name, shape=shape)
    sw.fields[name][:] = fn(sw.x)


@pytest.mark.parametrize("gdeg", GEOMETRY)
@pytest.mark.parametrize("cellname", CELLS)
def test_mass_poisson_functional(cellname, gdeg):
    msh, sw, dxq = _setup(cellname, gdeg)
    dxp = sw.dx
    V = fem.functionspace(msh, ("Lagrange", 2))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    x = ufl.SpatialCoordinate(msh)
    k = fem.Constant(msh, 2.5)
    mass = lambda dx_: u * v * dx_  # noqa: E731
    poisson = lambda dx_: (1 + x[0] ** 2) * ufl.inner(ufl.grad(u), ufl.grad(v)) * dx_  # noqa: E731
    assert _rel_mat(pform(mass(dxp)), fem.form(mass(dxq))) < TOL
    assert _rel_mat(pform(poisson(dxp)), fem.form(poisson(dxq))) < TOL
    uh = _interp(V, lambda y: np.sin(2 * y[0]) + y[1] ** 2)
    rhs = lambda dx_: k * uh * v * dx_ + ufl.inner(ufl.grad(uh), ufl.grad(v)) * dx_  # noqa: E731
    assert _rel_vec(pform(rhs(dxp)), fem.form(rhs(dxq))) < TOL
    func = lambda dx_: (uh**2 + k * x[0]) * dx_  # noqa: E731
    m_p = _scalar(pform(func(dxp)), msh.comm)
    m_s = _scalar(fem.form(func(dxq)), msh.comm)
    assert abs(m_p - m_s) <= TOL * abs(m_s)


@pytest.mark.parametrize("gdeg", GEOMETRY)
@pytest.mark.parametrize("cellname", CELLS)
def test_elasticity_particle_stiffness(cellname, gdeg):
    """Vector elasticity with a 4th-order stiffness tensor stored on the particles."""
    msh, sw, dxq = _setup(cellname, gdeg)
    d = msh.geometry.dim
    V = fem.functionspace(msh, ("Lagrange", 1 if d == 3 else 2, (d,)))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    lam, mu = 1.3, 0.7
    I4 = np.einsum("ik,jl->ijkl", np.eye(d), np.eye(d))
    C0 = lam * np.einsum("ij,kl->ijkl", np.eye(d), np.eye(d)) + mu * (I4 + I4.transpose(0, 1, 3, 2))
    # slight anisotropy to make every component count
    C0 = C0 + 0.1 * np.arange(d**4).reshape((d,) * 4) / d**4

    def Cvals(xp):
        s = 1.0 + xp[:, 0] + 0.5 * xp[:, 1] ** 2
        return s[:, None, None, None, None] * C0[None]

    _particle_values(sw, "C", (d, d, d, d), Cvals)
    Cp = sw.ufl_field("C")
    x = ufl.SpatialCoordinate(msh)
    Cs = (1.0 + x[0] + 0.5 * x[1] ** 2) * ufl.as_tensor(C0)
    eps = ufl.sym(ufl.grad(u))
    i, j, k, l_ = ufl.indices(4)

    def a(C, dx_):
        return C[i, j, k, l_] * eps[k, l_] * ufl.grad(v)[i, j] * dx_

    assert _rel_mat(pform(a(Cp, sw.dx)), fem.form(a(Cs, dxq))) < TOL


@pytest.mark.parametrize("gdeg", GEOMETRY)
@pytest.mark.parametrize("cellname", CELLS)
def test_stokes_blocks(cellname, gdeg):
    """Taylor-Hood P2-P1 Stokes blocks as a nested list, viscosity on the particles."""
    msh, sw, dxq = _setup(cellname, gdeg)
    d = msh.geometry.dim
    V = fem.functionspace(msh, ("Lagrange", 2, (d,)))
    Q = fem.functionspace(msh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    p, q = ufl.TrialFunction(Q), ufl.TestFunction(Q)
    _particle_values(sw, "eta", (), lambda xp: 1.0 + xp[:, 0] ** 2)
    x = ufl.SpatialCoordinate(msh)
    f = ufl.as_vector([0.0] * (d - 1) + [-1.0])

    def blocks(eta, dx_):
        a = [
            [
                2 * eta * ufl.inner(ufl.sym(ufl.grad(u)), ufl.sym(ufl.grad(v))) * dx_,
                -ufl.div(v) * p * dx_,
            ],
            [-q * ufl.div(u) * dx_, None],
        ]
        L = [ufl.inner(eta * f, v) * dx_, ufl.inner(fem.Constant(msh, 0.0), q) * dx_]
        return a, L

    a_p, L_p = blocks(sw.ufl_field("eta"), sw.dx)
    a_s, L_s = blocks(1.0 + x[0] ** 2, dxq)
    A_p, A_s = pform(a_p), fem.form(a_s)
    for i in range(2):
        for j in range(2):
            if a_p[i][j] is not None:
                assert _rel_mat(A_p[i][j], A_s[i][j]) < TOL
    bp, bs = pform(L_p), fem.form(L_s)
    assert _rel_vec(bp[0], bs[0]) < TOL


@pytest.mark.parametrize("gdeg", GEOMETRY)
@pytest.mark.parametrize("cellname", CELLS)
def test_nonlinear_viscosity_jacobian(cellname, gdeg):
    """Power-law viscosity eta0_p (eps + |D(u)|^2)^((n-1)/2), ufl.derivative Jacobian."""
    msh, sw, dxq = _setup(cellname, gdeg)
    d = msh.geometry.dim
    V = fem.functionspace(msh, ("Lagrange", 2, (d,)))
    v, du = ufl.TestFunction(V), ufl.TrialFunction(V)
    uh = fem.Function(V)
    uh.interpolate(
        lambda y: np.vstack(
            [np.sin(y[0] + 2 * y[1]), y[0] * y[1]] + ([y[2] ** 2] if d == 3 else [])
        )
    )
    _particle_values(sw, "eta0", (), lambda xp: 2.0 + np.cos(xp[:, 1]))
    x = ufl.SpatialCoordinate(msh)
    n_exp = fem.Constant(msh, 0.5)

    def F(eta0, dx_):
        D = ufl.sym(ufl.grad(uh))
        eta = eta0 * (1e-2 + ufl.inner(D, D)) ** ((n_exp - 1) / 2)
        return 2 * eta * ufl.inner(D, ufl.sym(ufl.grad(v))) * dx_

    F_p = F(sw.ufl_field("eta0"), sw.dx)
    F_s = F(2.0 + ufl.cos(x[1]), dxq)
    assert _rel_vec(pform(F_p), fem.form(F_s)) < TOL
    J_p = ufl.derivative(F_p, uh, du)
    J_s = ufl.derivative(F_s, uh, du)
    assert _rel_mat(pform(J_p), fem.form(J_s)) < TOL


@pytest.mark.parametrize("gdeg", GEOMETRY)
@pytest.mark.parametrize("cellname", CELLS)
def test_swarm_dx_with_ds(cellname, gdeg):
    """swarm.dx and ufl.ds (and a Gauss ufl.dx term) combined in one Form."""
    msh, sw, dxq = _setup(cellname, gdeg)
    V = fem.functionspace(msh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    x = ufl.SpatialCoordinate(msh)
    ds = ufl.ds(domain=msh, metadata={"quadrature_degree": 2})
    dx2 = ufl.dx(domain=msh, metadata={"quadrature_degree": 1})

    def a(dx_):
        return ufl.inner(ufl.grad(u), ufl.grad(v)) * dx_ + 3.0 * u * v * ds + 0.5 * u * v * dx2

    def L(dx_):
        return (1 + x[0]) * v * dx_ + x[1] * v * ds

    assert _rel_mat(pform(a(sw.dx)), fem.form(a(dxq))) < TOL
    assert _rel_vec(pform(L(sw.dx)), fem.form(L(dxq))) < TOL
