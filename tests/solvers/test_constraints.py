"""LinearConstraint: u = P u_r + g by reduction (P^T A P), periodicity, affine rows."""

from mpi4py import MPI
from petsc4py import PETSc

import basix.ufl
import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh

from mpic_fenicsx.solvers.constraints import DofLayout, LinearConstraint, periodic_constraint

PI = np.pi


def _assemble(a, L):
    A = dolfinx.fem.petsc.assemble_matrix(fem.form(a))
    A.assemble()
    b = dolfinx.fem.petsc.assemble_vector(fem.form(L))
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    return A, b


def _solve(Ar, br):
    ksp = PETSc.KSP().create(Ar.comm)
    ksp.setOperators(Ar)
    ksp.setType("preonly")
    ksp.getPC().setType("lu")
    ksp.getPC().setFactorSolverType("mumps")
    x = Ar.createVecRight()
    ksp.solve(br, x)
    assert ksp.getConvergedReason() > 0
    ksp.destroy()
    return x


def _poisson(comm, n, jump=0.0):
    """-lap u = f on the unit square, u = u_e on y = 0, 1, u(1, y) = u(0, y) + jump."""
    msh = mesh.create_unit_square(comm, n, n)
    V = fem.functionspace(msh, ("Lagrange", 2))
    x = ufl.SpatialCoordinate(msh)
    if jump == 0.0:
        ue = ufl.sin(2 * PI * x[0] + 0.3) * ufl.sin(PI * x[1]) + ufl.cos(2 * PI * x[0])
        ue_np = lambda y: np.sin(2 * PI * y[0] + 0.3) * np.sin(PI * y[1]) + np.cos(2 * PI * y[0])  # noqa: E731
    else:
        ue = jump * x[0] + ufl.cos(2 * PI * x[0]) * ufl.sin(PI * x[1])
        ue_np = lambda y: jump * y[0] + np.cos(2 * PI * y[0]) * np.sin(PI * y[1])  # noqa: E731
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    f = -ufl.div(ufl.grad(ue))
    A, b = _assemble(ufl.inner(ufl.grad(u), ufl.grad(v)) * ufl.dx, f * v * ufl.dx)
    lc = LinearConstraint(V)
    facets = mesh.locate_entities_boundary(
        msh, 1, lambda y: np.isclose(y[1], 0.0) | np.isclose(y[1], 1.0)
    )
    dofs = fem.locate_dofs_topological(V, 1, facets)
    ub = fem.Function(V)
    ub.interpolate(ue_np)
    lc.add_dirichlet(0, dofs, ub.x.array[dofs])
    if jump == 0.0:
        periodic_constraint(lc, axis=0)
    else:  # u_right = u_left + jump as generic affine rows
        xs = V.tabulate_dof_coordinates()
        nown = V.dofmap.index_map.size_local
        left = np.flatnonzero(np.isclose(xs[:nown, 0], 0.0))
        right = np.flatnonzero(np.isclose(xs[:nown, 0], 1.0))
        lay = lc.layout
        gl = comm.allgather((xs[left, 1], lay.global_indices(0, left)))
        ly = np.concatenate([g[0] for g in gl])
        lg = np.concatenate([g[1] for g in gl])
        m = lg[[int(np.argmin(np.abs(ly - y))) for y in xs[right, 1]]]
        k = len(right)
        lc.add_affine(lay.global_indices(0, right), np.arange(k + 1), m, np.ones(k), jump)
    Ar, br = lc.reduce(A, b)
    ur = _solve(Ar, br)
    uh = fem.Function(V)
    lc.expand_to_functions(ur, uh)
    err = np.sqrt(
        comm.allreduce(fem.assemble_scalar(fem.form((uh - ue) ** 2 * ufl.dx)), op=MPI.SUM)
    )
    func = comm.allreduce(fem.assemble_scalar(fem.form((uh**2 + uh * x[0]) * ufl.dx)), op=MPI.SUM)
    return msh, V, uh, err, func, lc


def _face_values(V, uh, comm):
    """(y, value) of the dofs on x = 0 and x = 1, gathered on all ranks."""
    xs = V.tabulate_dof_coordinates()
    nown = V.dofmap.index_map.size_local * V.dofmap.index_map_bs
    xs = xs[:nown]
    vals = uh.x.array[:nown]
    out = []
    for x0 in (0.0, 1.0):
        sel = np.isclose(xs[:, 0], x0)
        g = comm.allgather((xs[sel, 1], vals[sel]))
        y = np.concatenate([a[0] for a in g])
        v = np.concatenate([a[1] for a in g])
        o = np.argsort(y)
        out.append((y[o], v[o]))
    return out


def test_periodic_poisson_manufactured_and_exactly_periodic():
    comm = MPI.COMM_WORLD
    errs = []
    for n in (8, 16):
        _msh, V, uh, err, _func, _lc = _poisson(comm, n)
        errs.append(err)
    (yl, vl), (yr, vr) = _face_values(V, uh, comm)
    assert np.allclose(yl, yr, atol=1e-12)
    assert np.max(np.abs(vl - vr)) < 1e-13 * max(1.0, np.max(np.abs(vl)))  # slave == master
    assert errs[1] < 1e-3
    rate = np.log2(errs[0] / errs[1])
    assert 2.6 < rate < 3.4, f"P2 L2 rate {rate}"  # O(h^3): the constraint costs no accuracy


def test_serial_equals_parallel():
    comm = MPI.COMM_WORLD
    _, _, _, err_w, func_w, _ = _poisson(comm, 8)
    _, _, _, err_s, func_s, _ = _poisson(MPI.COMM_SELF, 8)
    assert abs(func_w - func_s) <= 1e-12 * abs(func_s)
    assert abs(err_w - err_s) <= 1e-9 * err_s


def test_affine_constraint_with_offset():
    comm = MPI.COMM_WORLD
    jump = 1.0
    _msh, V, uh, err, _func, _lc = _poisson(comm, 12, jump=jump)
    (_yl, vl), (_yr, vr) = _face_values(V, uh, comm)
    assert np.max(np.abs(vr - vl - jump)) < 1e-12
    assert err < 1e-3  # matches u = x + cos(2 pi x) sin(pi y)


def _global_values(v: PETSc.Vec, comm) -> np.ndarray:
    r0, r1 = v.getOwnershipRange()
    parts = comm.allgather((r0, v.getArray(readonly=True)[: r1 - r0].copy()))
    out = np.zeros(v.getSize())
    for r0, a in parts:
        out[r0 : r0 + len(a)] = a
    return out


def test_chain_resolution_and_cycle():
    comm = MPI.COMM_WORLD
    msh = mesh.create_unit_square(comm, 3, 3)
    V = fem.functionspace(msh, ("Lagrange", 1))
    lc = LinearConstraint(V)
    if comm.rank == 0:
        # u0 = 2 u1 + 1, u1 = u2 - u3, u2 prescribed 3 (chain), u4 = 0.5 u5 + 0.5 u6
        lc.add_affine(
            [0, 1, 4], [0, 1, 3, 5], [1, 2, 3, 5, 6], [2.0, 1.0, -1.0, 0.5, 0.5], [1.0, 0.0, 0.0]
        )
        lc.add_affine([2], [0, 0], [], [], [3.0], priority=1)
    u = lc.expand(_zero(lc))
    vals = _global_values(u, comm)
    assert vals[2] == 3.0
    # u3 free (0): u1 = 3, u0 = 7
    assert vals[1] == 3.0 and vals[0] == 7.0
    P = lc.P
    assert lc.num_reduced == V.dofmap.index_map.size_global - 4
    # row 0 of P: 2 * (-1) on the reduced column of dof 3
    r0, r1 = P.getOwnershipRange()
    if r0 <= 0 < r1:
        cols, data = P.getRow(0)
        assert len(cols) == 1 and data[0] == -2.0
    lc2 = LinearConstraint(V)
    if comm.rank == 0:
        lc2.add_affine([0, 1], [0, 1, 2], [1, 0], [1.0, 1.0])
    with pytest.raises(ValueError, match="cyclic"):
        lc2.finalize()


def _zero(lc):
    z = lc.create_reduced_vector()
    z.set(0.0)
    return z


def test_dirichlet_beats_periodic_and_bad_input():
    comm = MPI.COMM_WORLD
    msh = mesh.create_unit_square(comm, 4, 4)
    V = fem.functionspace(msh, ("Lagrange", 1))
    lc = LinearConstraint(V)
    with pytest.raises(ValueError, match="offsets"):
        lc.add_affine([0], [0, 2], [1], [1.0])
    with pytest.raises(ValueError, match="masters"):
        lc.add_affine([0], [0, 1], [10**9], [1.0])
    with pytest.raises(ValueError, match="axis"):
        periodic_constraint(lc, axis=5)
    # corner (1, 1) is periodic slave of (0, 1) and prescribed to 2: prescribed wins
    periodic_constraint(lc, axis=0)
    dofs = fem.locate_dofs_geometrical(V, lambda y: np.isclose(y[0], 1.0) & np.isclose(y[1], 1.0))
    lc.add_dirichlet(0, dofs, 2.0)
    u = lc.expand(_zero(lc))
    uh = fem.Function(V)
    lc.expand_to_functions(_zero(lc), uh)
    xs = V.tabulate_dof_coordinates()
    own = np.arange(len(xs)) < V.dofmap.index_map.size_local
    corner = own & np.isclose(xs[:, 0], 1.0) & np.isclose(xs[:, 1], 1.0)
    assert np.all(uh.x.array[corner] == 2.0)
    other = own & np.isclose(xs[:, 0], 1.0) & ~np.isclose(xs[:, 1], 1.0)
    assert np.all(uh.x.array[other] == 0.0)
    del u
    # a mesh that is not periodic in the given bounds
    lc3 = LinearConstraint(V)
    with pytest.raises(ValueError, match="bounds"):
        periodic_constraint(lc3, axis=0, bounds=(1.0, 0.0))


def _check_periodic_roundtrip(lc, full_periodic, full_not):
    """P R x == x for an x-periodic field; not for a non-periodic one."""
    for full, expect in ((full_periodic, True), (full_not, False)):
        r = lc.restrict(full)
        back = lc.layout.create_vector()
        lc.P.mult(r, back)
        back.axpy(-1.0, full)
        ok = back.norm() < 1e-12 * full.norm()
        assert ok == expect


def _fill(lay, funcs):
    v = lay.create_vector()
    for i, f in enumerate(funcs):
        a, b = lay.block_offsets[i], lay.block_offsets[i + 1]
        v.array[a:b] = f.x.array[: b - a]
    return v


@pytest.mark.parametrize("cell", ["triangle", "quadrilateral"])
def test_periodic_taylor_hood_blocked(cell):
    comm = MPI.COMM_WORLD
    msh = mesh.create_unit_square(comm, 5, 4, mesh.CellType[cell])
    V = fem.functionspace(msh, ("Lagrange", 2, (2,)))
    Q = fem.functionspace(msh, ("Lagrange", 1))
    lc = LinearConstraint([V, Q])
    n = periodic_constraint(lc, axis=0)
    ntot = comm.allreduce(n)
    # right face nodes: P2 2*(2*4+1) velocity + P1 (4+1) pressure
    assert ntot == 2 * 9 + 5
    assert lc.num_reduced == lc.layout.n_global - ntot
    up, pp = fem.Function(V), fem.Function(Q)
    up.interpolate(
        lambda y: np.vstack([np.sin(2 * PI * y[0]) + y[1], np.cos(2 * PI * y[0]) * y[1]])
    )
    pp.interpolate(lambda y: np.sin(2 * PI * y[0]) * y[1])
    un, pn = fem.Function(V), fem.Function(Q)
    un.interpolate(lambda y: np.vstack([y[0], y[1]]))
    pn.interpolate(lambda y: y[0])
    _check_periodic_roundtrip(lc, _fill(lc.layout, [up, pp]), _fill(lc.layout, [un, pn]))
    isu, isp = lc.reduced_is(0), lc.reduced_is(1)
    assert isu.getSize() + isp.getSize() == lc.num_reduced


def test_periodic_mixed_space():
    comm = MPI.COMM_WORLD
    msh = mesh.create_unit_square(comm, 4, 4)
    P2 = basix.ufl.element("Lagrange", "triangle", 2, shape=(2,))
    P1 = basix.ufl.element("Lagrange", "triangle", 1)
    W = fem.functionspace(msh, basix.ufl.mixed_element([P2, P1]))
    lc = LinearConstraint(W)
    n = comm.allreduce(periodic_constraint(lc, axis=0))
    assert n == 2 * 9 + 5
    wp, wn = fem.Function(W), fem.Function(W)
    wp.sub(0).interpolate(
        lambda y: np.vstack([np.sin(2 * PI * y[0]), y[1] * np.cos(2 * PI * y[0])])
    )
    wp.sub(1).interpolate(lambda y: np.cos(2 * PI * y[0]) + y[1])
    wn.sub(0).interpolate(lambda y: np.vstack([y[0], 0 * y[0]]))
    wn.sub(1).interpolate(lambda y: y[0] ** 2)
    _check_periodic_roundtrip(lc, _fill(lc.layout, [wp]), _fill(lc.layout, [wn]))


def test_ptap_reuse():
    comm = MPI.COMM_WORLD
    msh = mesh.create_unit_square(comm, 6, 6)
    V = fem.functionspace(msh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    c = fem.Constant(msh, 1.0)
    a = fem.form(c * ufl.inner(ufl.grad(u), ufl.grad(v)) * ufl.dx + u * v * ufl.dx)
    A = dolfinx.fem.petsc.assemble_matrix(a)
    A.assemble()
    lc = LinearConstraint(DofLayout(V))
    periodic_constraint(lc, axis=0)
    Ar1 = lc.reduce_matrix(A)
    n1 = Ar1.norm()
    c.value = 3.0
    A.zeroEntries()
    dolfinx.fem.petsc.assemble_matrix(A, a)
    A.assemble()
    Ar2 = lc.reduce_matrix(A)
    assert Ar2 is Ar1  # symbolic product reused
    fresh = A.PtAP(lc.P)
    fresh.axpy(-1.0, Ar2)
    assert fresh.norm() < 1e-12 * Ar2.norm()
    assert Ar2.norm() > 1.5 * n1
